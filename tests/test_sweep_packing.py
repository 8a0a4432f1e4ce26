"""Sweeps pack seeds: the runs of a deep sweep that differ only in their seed train as one seed
batch, each in its own run folder, with the numbers separate runs give; a killed packed sweep
resumed equals the uninterrupted one bit for bit; a resumed sweep trains only what is left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from safeoc.cli import main
from safeoc.experiments.sweeps import BatchSpec, RunSpec, load_sweep, planned_tasks, run_sweep

SWEEP = """
trainer = "deep"
seeds = {seeds}
{extra}
[base]
env = "Pendulum-v1"
compile = false
n_steps = 64
num_envs = 2
n_minibatches = 4
n_epochs = 2
total_steps = {steps}
[grid]
psi = [0.0, 0.1]
"""
TIMING = ["steps_per_second", "rollout_seconds", "update_seconds", "seeds_in_batch"]


def sweep_file(
    tmp_path: Path,
    extra: str = "",
    steps: int = 640,
    name: str = "s.toml",
    seeds: str = "[0, 1, 2]",
) -> Path:
    path = tmp_path / name
    path.write_text(SWEEP.format(extra=extra, steps=steps, seeds=seeds))
    return path


def progress(folder: Path) -> pd.DataFrame:
    frame = pd.read_csv(folder / "progress.csv")
    return frame.drop(columns=[c for c in TIMING if c in frame.columns])


def test_runs_that_differ_only_in_their_seed_are_packed(tmp_path: Path) -> None:
    sweep = load_sweep(sweep_file(tmp_path), tmp_path / "out")
    assert sweep.pack_seeds > 3  # on by default
    tasks = planned_tasks(list(sweep.runs), sweep.pack_seeds)
    assert [type(t) for t in tasks] == [BatchSpec, BatchSpec]
    for task in tasks:
        assert isinstance(task, BatchSpec)
        assert [r.settings["seed"] for r in task.runs] == [0, 1, 2]
        assert len({r.settings["psi"] for r in task.runs}) == 1
    # At most 2 seeds a batch: a batch of 2 and a run on its own per setting.
    tasks = planned_tasks(list(sweep.runs), 2)
    assert sorted(len(t.runs) if isinstance(t, BatchSpec) else 1 for t in tasks) == [1, 1, 2, 2]
    assert sum(isinstance(t, RunSpec) for t in tasks) == 2
    off = load_sweep(sweep_file(tmp_path, "pack_seeds = false", name="off.toml"), tmp_path / "o")
    assert all(isinstance(t, RunSpec) for t in planned_tasks(list(off.runs), off.pack_seeds))


def test_runs_with_a_compiled_update_are_packed_only_when_the_file_asks(tmp_path: Path) -> None:
    # A compiled batch is slower than compiled separate runs (benchmarks/RESULTS.md): by
    # default only eager runs are packed.
    for extra, packed in (("", False), ("pack_seeds = true", True), ("pack_seeds = 3", True)):
        path = sweep_file(tmp_path, extra, name=f"c{packed}{len(extra)}.toml")
        path.write_text(path.read_text().replace("compile = false", "compile = true"))
        sweep = load_sweep(path, tmp_path / "out")
        tasks = planned_tasks(list(sweep.runs), sweep.pack_seeds, sweep.pack_compiled)
        assert all(isinstance(t, BatchSpec if packed else RunSpec) for t in tasks), extra


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("pack_seeds = 0", "pack_seeds must be true, false, an int >= 1 or 'auto', got 0"),
        ('pack_seeds = "yes"', "pack_seeds must be true, false, an int >= 1 or 'auto', got 'yes'"),
    ],
)
def test_a_bad_pack_seeds_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: str, message: str
) -> None:
    assert main(["sweep", str(sweep_file(tmp_path, extra)), "--out", str(tmp_path / "x")]) != 0
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x").exists()


def test_pack_seeds_is_for_the_deep_trainer(tmp_path: Path) -> None:
    path = tmp_path / "t.toml"
    path.write_text('trainer = "tabular"\npack_seeds = true\n')
    assert main(["sweep", str(path), "--out", str(tmp_path / "x")]) != 0


def test_a_packed_sweep_gives_the_numbers_of_separate_runs(tmp_path: Path) -> None:
    # Each seed's run folder: its own config, progress.csv (the separate run's numbers; the
    # batched products may round differently, hence the tolerance), evaluation and result row.
    extra = "eval_episodes = 2"
    packed = run_sweep(sweep_file(tmp_path, extra), tmp_path / "packed", workers=2)
    alone = run_sweep(
        sweep_file(tmp_path, extra + "\npack_seeds = false", name="a.toml"), tmp_path / "alone"
    )
    assert not packed.failures and len(packed.rows) == len(alone.rows) == 6
    assert len(list((tmp_path / "packed" / "batches").iterdir())) == 2
    assert not (tmp_path / "alone" / "batches").exists()
    for spec in load_sweep(sweep_file(tmp_path, extra), tmp_path / "packed").runs:
        folder = Path(spec.folder)
        twin = tmp_path / "alone" / folder.name
        assert json.loads((folder / "config.json").read_text()) == json.loads(
            (twin / "config.json").read_text()
        )
        assert json.loads((folder / "batch.json").read_text())["seeds"] == [0, 1, 2]
        pd.testing.assert_frame_equal(
            progress(folder), progress(twin), check_exact=False, rtol=1e-5, atol=1e-7
        )
        assert (folder / "eval" / "evaluation.json").is_file()
        row = json.loads((folder / "result.json").read_text())
        assert row["seeds_in_batch"] == 3 and row["steps"] == 640
    a = pd.read_parquet(tmp_path / "packed" / "results.parquet").sort_values("folder")
    b = pd.read_parquet(tmp_path / "alone" / "results.parquet").sort_values("folder")
    assert list(a["folder"]) == list(b["folder"])
    pd.testing.assert_series_equal(
        a["final_return"].reset_index(drop=True),
        b["final_return"].reset_index(drop=True),
        rtol=1e-5,
    )


def test_a_killed_packed_sweep_resumed_equals_the_uninterrupted_one(tmp_path: Path) -> None:
    path = sweep_file(tmp_path, "pack_seeds = true", steps=2560, seeds="[3, 4]")
    text = path.read_text().replace("total_steps", "checkpoint_every = 2\ntotal_steps")
    path.write_text(text)

    killed = tmp_path / "killed"
    code = "import sys; from safeoc.cli import main; sys.exit(main(sys.argv[1:]))"
    args = [sys.executable, "-c", code, "sweep", str(path), "--out", str(killed)]
    proc = subprocess.Popen(args, start_new_session=True)  # its pool worker in its group
    logs = lambda: list(killed.glob("*/progress.csv")) if killed.exists() else []  # noqa: E731
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if any(len(p.read_text().splitlines()) >= 6 for p in logs()):
                break
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert logs() and not list(killed.glob("*/result.json")), "killed part-way"
    # Resumed, not restarted: the rows up to a checkpoint (every 2 updates) keep their timings.
    before = {p: p.read_text().splitlines()[:3] for p in logs()}
    assert main(["sweep", str(path), "--out", str(killed)]) == 0
    assert {p: p.read_text().splitlines()[:3] for p in before} == before
    assert main(["sweep", str(path), "--out", str(tmp_path / "whole")]) == 0
    for folder in sorted(killed.glob("*/progress.csv")):
        twin = tmp_path / "whole" / folder.parent.name
        pd.testing.assert_frame_equal(progress(folder.parent), progress(twin), check_exact=True)
        assert len(progress(twin)) == 20


def test_a_resumed_sweep_trains_only_the_seeds_not_finished(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    first = sweep_file(tmp_path, name="first.toml", seeds="[0, 1]")
    assert main(["sweep", str(first), "--out", str(out)]) == 0
    kept = {p: p.read_bytes() for p in out.glob("*/result.json")}
    assert len(kept) == 4
    more = sweep_file(tmp_path, name="more.toml", seeds="[0, 1, 2, 3]")
    capsys.readouterr()
    assert main(["sweep", str(more), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "8 runs, 4 already finished, 4 to run" in said and "(2 seed batches" in said, said
    assert {p: p.read_bytes() for p in kept} == kept  # the finished runs untouched
    for spec in load_sweep(more, out).runs:
        batch = json.loads((Path(spec.folder) / "batch.json").read_text())
        assert batch["seeds"] == ([0, 1] if spec.settings["seed"] < 2 else [2, 3])
    assert len(pd.read_parquet(out / "results.parquet")) == 8
