"""Sweeps: the sweep file, the local backend, a real local Ray cluster, a killed worker."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from safeoc.cli import main
from safeoc.experiments.sweeps import (
    RunSpec,
    SweepError,
    Tally,
    load_sweep,
    progress_clock,
    run_sweep,
    work_left,
)

TINY = """
trainer = "tabular"
seeds = [0, 1]
[base]
trials = 2
episodes = 40
[grid]
psi = [0.0, 0.1]
"""


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('trainer = "tabular"\n[grid]\npsy = [0.1]', "unknown field 'psy' for the tabular"),
        ('trainer = "tabular"\n[grid]\npsi = []', "psi must be a non-empty list"),
        ('trainer = "tabular"\n[grid]\npsi = ["high"]', "psi must be float, got 'high'"),
        ('trainer = "tabular"\n[base]\ntrials = 2.5', "trials must be int, got 2.5"),
        ('trainer = "tabular"\n[base]\nkappa_at_start = 1', "kappa_at_start must be bool"),
        ('trainer = "forest"', "trainer must be one of ['tabular', 'deep'], got 'forest'"),
        ('trainer = "tabular"\nseeds = []', "seeds must be a non-empty list"),
        ('trainer = "tabular"\n[grid]\nseed = [1, 2]', "set seeds with the top-level"),
        ('trainer = "tabular"\ncolour = "red"', "unknown keys ['colour']"),
        ('trainer = "tabular"\n[base]\ntrials = 0', "is invalid: trials must be an int >= 1"),
        ('trainer = "deep"\n[grid]\nn_options = [0]', "n_options must be an int >= 1"),
        ('trainer = "deep"\n[base]\ncompile = "yes"', "compile must be true, false or null"),
        ('trainer = "deep"\n[base]\ncompiler = "jit"', "compiler must be one of torch, aot"),
        ('trainer = "tabular"\n[grid\npsi = 1', "is not valid TOML"),
        ('trainer = "tabular"\n[[runs]]\nseeds = [1, 1]', "[[runs]] #1: seeds must be"),
        ('trainer = "tabular"\n[[runs]]\nseeds = -1', "seeds must be a non-empty list"),
        ('trainer = "tabular"\n[base]\nseeds = [1]', "unknown field 'seeds'"),
        ('trainer = "deep"\neval_episodes = -1', "eval_episodes must be an integer in [0, 100000]"),
        ('trainer = "deep"\neval_episodes = 2.5', "eval_episodes must be an integer in"),
        ('trainer = "tabular"\neval_episodes = 5', "eval_episodes is for the deep trainer"),
        (
            'trainer = "tabular"\n[[runs]]\npsi = 0.1\n[[runs]]\npsi = 0.1',
            "the run {'psi': 0.1, 'seed': 0} is listed more than once",
        ),
    ],
)
def test_bad_sweep_files_are_rejected_before_any_run(
    tmp_path: Path, text: str, message: str
) -> None:
    path = write(tmp_path, text)
    out = tmp_path / "out"
    with pytest.raises(SweepError) as info:
        run_sweep(path, out)
    assert message in str(info.value)
    assert not out.exists()


def test_cli_rejects_a_bad_file_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write(tmp_path, 'trainer = "tabular"\n[grid]\npsy = [0.1]')
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "unknown field 'psy'" in err and err.count("\n") == 1
    assert main(["sweep", str(path), "--backend", "ray"]) == 2


def test_run_names_are_deterministic(tmp_path: Path) -> None:
    a = load_sweep(write(tmp_path, TINY), tmp_path / "x")
    b = load_sweep(write(tmp_path, TINY, "again.toml"), tmp_path / "x")
    assert [r.folder for r in a.runs] == [r.folder for r in b.runs]
    assert len({r.folder for r in a.runs}) == 4
    assert Path(a.runs[0].folder).name.startswith("psi=0.0_seed=0_")
    changed = load_sweep(
        write(tmp_path, TINY.replace("episodes = 40", "episodes = 41")), tmp_path / "x"
    )
    assert {r.folder for r in changed.runs}.isdisjoint({r.folder for r in a.runs})


def test_a_deep_runs_name_ignores_its_operational_settings(tmp_path: Path) -> None:
    # Pinning which compiler, how many threads or how often to checkpoint in a sweep file
    # (settings that do not change what a run computes) keeps every finished run's folder,
    # while a setting that does change it renames the run.
    deep = 'trainer = "deep"\nseeds = [0, 1]\n[base]\nenv = "CartPole-v1"\nn_steps = 128\n'

    def folders(extra: str) -> list[str]:
        return [r.folder for r in load_sweep(write(tmp_path, deep + extra), tmp_path / "x").runs]

    plain = folders("")
    assert folders('compiler = "torch"\nthreads = 2\ncheckpoint_every = 3\n') == plain
    assert folders('compiler = "aot"\n') == plain
    assert set(folders("psi = 0.5\n")).isdisjoint(plain)


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("local")
    out = tmp / "sweep"
    assert main(["sweep", str(write(tmp, TINY)), "--out", str(out), "--workers", "2"]) == 0
    return out


def test_local_sweep_results_and_skip(
    local_sweep: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frame = pd.read_parquet(local_sweep / "results.parquet")
    assert len(frame) == 4 and set(frame["psi"]) == {0.0, 0.1} and set(frame["seed"]) == {0, 1}
    assert {"final_return", "exact_variance", "frozen_share"} <= set(frame.columns)
    assert np.isfinite(frame["exact_variance"]).all()
    before = {p: p.stat().st_mtime for p in local_sweep.glob("*/result.json")}
    assert main(["sweep", str(local_sweep / "sweep.toml"), "--out", str(local_sweep)]) == 0
    assert "4 already finished, 0 to run" in capsys.readouterr().out
    assert before == {p: p.stat().st_mtime for p in local_sweep.glob("*/result.json")}


def test_each_finished_run_says_the_time_so_far_and_the_time_left(tmp_path: Path) -> None:
    # The time left is the mean pace so far times the runs left: elapsed / n x (total - n).
    assert progress_clock(1, 4, 30.0) == "(30 s so far, about 1.5 min left)"
    assert progress_clock(2, 6, 5400.0) == "(1.5 h so far, about 3.0 h left)"
    assert progress_clock(3, 3, 150.0) == "(2.5 min so far)"
    assert progress_clock(0.0, 2, 10.0) == "(10 s so far)"
    lines: list[str] = []
    run_sweep(write(tmp_path, TINY), tmp_path / "out", echo=lines.append)
    done = [x for x in lines if "] done " in x]
    assert [x.split()[0] for x in done] == ["[1/4]", "[2/4]", "[3/4]", "[4/4]"]
    assert all(" so far, about " in x for x in done[:3]) and done[3].endswith(" so far)")


def test_the_time_left_counts_a_resumed_run_by_the_work_it_had_left(tmp_path: Path) -> None:
    # A run resumed at step 3,072 of 4,096 has a quarter of its work left: finishing it after a
    # minute says 60 / 0.25 x 2 = 8 min for the two runs not started, not 60 / 1 x 2; the
    # next, after 9 min, 540 / 1.25 x 1 = 7.2 min.
    def spec(name: str, step: int | None) -> RunSpec:
        folder = tmp_path / name
        folder.mkdir()
        if step is not None:
            (folder / "progress.csv").write_text(f"global_step,update\n{step // 2},1\n{step},2\n")
        return RunSpec("deep", {}, {"total_steps": 4096}, str(folder))

    resumed, fresh = spec("resumed", 3072), [spec("a", None), spec("b", None)]
    assert [work_left(s) for s in (resumed, *fresh, spec("c", 1024))] == [0.25, 1.0, 1.0, 0.75]
    lines: list[str] = []
    tally = Tally([resumed, *fresh], lines.append)
    tally.done(resumed, 60.0)
    tally.done(fresh[0], 540.0)
    tally.done(fresh[1], 780.0)
    assert lines == [
        "[1/3] done resumed (1.0 min so far, about 8.0 min left)",
        "[2/3] done a (9.0 min so far, about 7.2 min left)",
        "[3/3] done b (13.0 min so far)",
    ]


def test_aggregate_and_plots(local_sweep: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["aggregate", str(local_sweep)]) == 0
    table = pd.read_parquet(local_sweep / "aggregate.parquet")
    assert list(table["psi"]) == [0.0, 0.1] and list(table["seeds"]) == [2, 2]
    frame = pd.read_parquet(local_sweep / "results.parquet")
    for psi, row in table.set_index("psi").iterrows():
        values = frame[frame["psi"] == psi]["final_return"]
        assert row["final_return_mean"] == pytest.approx(values.mean())
        assert row["final_return_ci_low"] <= row["final_return_mean"] <= row["final_return_ci_high"]
    assert "final_return mean [95% CI] (IQM)" in capsys.readouterr().out
    assert main(["plot", "curves", str(local_sweep)]) == 0
    assert (local_sweep / "curves.png").is_file() and (local_sweep / "risk_return.png").is_file()
    assert main(["aggregate", str(local_sweep.parent)]) == 2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[str]:
    """A real Ray cluster on 127.0.0.1: a head node and one worker node, one CPU each."""
    if shutil.which("ray") is None:
        pytest.skip("ray is not installed (pip install -e '.[ray]')")
    os.environ["RAY_AUTH_MODE"] = "disabled"  # a loopback test cluster; see docs/sweeps.md
    # A short folder: Ray's socket paths under it (session_<date>_<pid>/sockets/...) must stay
    # within AF_UNIX's 107 bytes, which pytest-xdist's basetemp (.../popen-gw0/) can exceed.
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))
    port = free_port()
    address = f"127.0.0.1:{port}"
    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    common = ["--num-cpus=1", "--disable-usage-stats"]
    subprocess.run(
        [
            "ray",
            "start",
            "--head",
            "--node-ip-address=127.0.0.1",
            f"--port={port}",
            "--include-dashboard=false",
            f"--temp-dir={temp}",
            *common,
        ],
        check=True,
        env=env,
        capture_output=True,
    )
    subprocess.run(
        ["ray", "start", f"--address={address}", *common], check=True, env=env, capture_output=True
    )
    try:
        yield address
    finally:
        subprocess.run(["ray", "stop", "--force"], env=env, capture_output=True)
        shutil.rmtree(temp, ignore_errors=True)


def numeric(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.sort_values("folder").drop(columns=["seconds"]).reset_index(drop=True)


@pytest.mark.xdist_group("ray")  # one Ray user at a time (pyproject: loadgroup)
def test_same_sweep_on_ray(ray_cluster: str, local_sweep: Path, tmp_path: Path) -> None:
    out = tmp_path / "ray"
    assert (
        main(
            [
                "sweep",
                str(local_sweep / "sweep.toml"),
                "--out",
                str(out),
                "--backend",
                "ray",
                "--address",
                ray_cluster,
            ]
        )
        == 0
    )
    a = numeric(pd.read_parquet(local_sweep / "results.parquet"))
    b = numeric(pd.read_parquet(out / "results.parquet"))
    assert list(a["folder"]) == list(b["folder"])
    pd.testing.assert_frame_equal(a, b, rtol=1e-9)  # training is bit-identical; BLAS may round


@pytest.mark.xdist_group("ray")  # one Ray user at a time (pyproject: loadgroup)
def test_killed_worker_does_not_lose_runs(ray_cluster: str, tmp_path: Path) -> None:
    text = TINY.replace("episodes = 40", "episodes = 4000").replace("trials = 2", "trials = 3")
    text = text.replace("seeds = [0, 1]", "seeds = [0]")
    path = write(tmp_path, text + "\n[[runs]]\ncheckpoint_every = 100\n")
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [
            "safeoc",
            "sweep",
            str(path),
            "--out",
            str(out),
            "--backend",
            "ray",
            "--address",
            ray_cluster,
        ],
        env={**os.environ, "RAY_AUTH_MODE": "disabled"},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    killed = False
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None and not killed:
        started = [p for p in out.glob("*/checkpoint.npz")] if out.exists() else []
        pids = subprocess.run(
            ["pgrep", "-f", "ray::run_task"], capture_output=True, text=True
        ).stdout.split()
        if started and pids:
            time.sleep(0.5)
            os.kill(int(pids[0]), signal.SIGKILL)
            killed = True
        time.sleep(0.1)
    output, _ = proc.communicate(timeout=300)
    assert killed, "no worker was running a task to kill"
    assert proc.returncode == 0, output
    assert "0 failed" in output
    frame = pd.read_parquet(out / "results.parquet")
    assert len(frame) == 2 and np.isfinite(frame["final_return"]).all()
    # The retried run resumed from its checkpoint: same result as a run never interrupted.
    reference = tmp_path / "reference"
    assert main(["sweep", str(path), "--out", str(reference)]) == 0
    pd.testing.assert_frame_equal(
        numeric(frame), numeric(pd.read_parquet(reference / "results.parquet")), rtol=1e-9
    )


@pytest.mark.xdist_group("ray")
def test_a_packed_deep_sweep_on_ray_equals_it_locally(ray_cluster: str, tmp_path: Path) -> None:
    # The two seeds train as one seed batch, a Ray task, into their own run folders.
    text = TINY_DEEP_SWEEP.replace("seeds = [0]", "seeds = [0, 1]") + "compile = false\n"
    path, local, out = write(tmp_path, text), tmp_path / "local", tmp_path / "ray"
    assert main(["sweep", str(path), "--out", str(local)]) == 0
    ray_args = ["--backend", "ray", "--address", ray_cluster]
    assert main(["sweep", str(path), "--out", str(out), *ray_args]) == 0
    assert len(list((out / "batches").iterdir())) == 1
    a = numeric(pd.read_parquet(local / "results.parquet"))
    b = numeric(pd.read_parquet(out / "results.parquet"))
    assert list(b["seeds_in_batch"]) == [2, 2]
    pd.testing.assert_frame_equal(a, b, rtol=1e-9)


TINY_DEEP_SWEEP = """
trainer = "deep"
seeds = [0]
[base]
env = "CartPole-v1"
total_steps = 256
n_steps = 128
n_minibatches = 4
"""


def test_deep_trainer_sweep(tmp_path: Path) -> None:
    text = TINY_DEEP_SWEEP + "[grid]\nn_options = [1, 2]\n"
    out = tmp_path / "deep"
    outcome = run_sweep(write(tmp_path, text), out, workers=2)
    assert not outcome.failures and len(outcome.rows) == 2
    frame = pd.read_parquet(out / "results.parquet")
    assert set(frame["n_options"]) == {1, 2} and (frame["steps"] == 256).all()


def test_status_says_which_runs_are_finished_under_way_or_not_started(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = TINY_DEEP_SWEEP + "[grid]\nn_options = [1, 2, 3, 4]\n"
    path, out = write(tmp_path, text), tmp_path / "deep"
    finished, halfway, no_log, _ = (Path(r.folder) for r in load_sweep(path, out).runs)
    for folder in (finished, halfway, no_log):
        folder.mkdir(parents=True)
    (finished / "result.json").write_text("{}")
    (halfway / "progress.csv").write_text("update,global_step\n1,64\n2,128\n")
    (no_log / "checkpoint.pt").write_text("")  # stopped before its first log line
    assert main(["sweep", str(path), "--out", str(out), "--status"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        "sweep sweep: 4 runs: 1 finished, 2 under way, 1 not started",
        f"  under way {halfway.name}: step 128 of 256 (50%)",
        f"  under way {no_log.name}",
    ]
    assert not (out / "sweep.toml").exists()  # nothing written, nothing trained


def test_a_sweep_evaluates_each_finished_run_once(tmp_path: Path) -> None:
    text = "eval_episodes = 3\n" + TINY_DEEP_SWEEP
    out = tmp_path / "deep"
    outcome = run_sweep(write(tmp_path, text), out)
    assert not outcome.failures
    (folder,) = [p for p in out.iterdir() if p.is_dir()]
    evaluation = json.loads((folder / "eval" / "evaluation.json").read_text())
    assert evaluation["episodes"] == 3 and len(evaluation["stochastic"]["returns"]) == 3
    # Launched again, the finished run is neither retrained nor evaluated again.
    stamp = (folder / "eval" / "evaluation.json").stat().st_mtime_ns
    run_sweep(write(tmp_path, text), out)
    assert (folder / "eval" / "evaluation.json").stat().st_mtime_ns == stamp
    # Stopped after training but before its evaluation (no result yet): launched again, the run
    # resumes from its final checkpoint without training more, and is evaluated.
    rows = (folder / "progress.csv").read_text()
    (folder / "result.json").unlink()
    shutil.rmtree(folder / "eval")
    run_sweep(write(tmp_path, text), out)
    assert (folder / "eval" / "evaluation.json").is_file() and (folder / "result.json").is_file()
    assert (folder / "progress.csv").read_text() == rows
    # Without the key nothing is evaluated.
    plain = tmp_path / "plain"
    run_sweep(write(tmp_path, TINY_DEEP_SWEEP, "plain.toml"), plain)
    assert not list(plain.glob("*/eval"))


def test_a_deep_final_return_is_the_mean_of_the_last_50_logged_returns() -> None:
    from safeoc.runs import deep_final_return

    logged = [float(k) for k in range(70)]
    assert deep_final_return(logged) == pytest.approx(sum(range(20, 70)) / 50)
    logged[65] = float("nan")  # an update that ended no episode
    assert deep_final_return(logged) == pytest.approx((sum(range(20, 70)) - 65) / 49)
    assert deep_final_return([3.0, 5.0]) == 4.0


def test_a_finished_run_with_other_settings_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "deep"
    sweep_file = write(tmp_path, TINY_DEEP_SWEEP)
    assert len(run_sweep(sweep_file, out).rows) == 1
    (run,) = [p for p in out.iterdir() if (p / "result.json").is_file()]
    config = json.loads((run / "config.json").read_text())
    config["psi"] = 0.3
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(SweepError, match=r"psi 0.3 \(requested 0.0\)"):
        run_sweep(sweep_file, out)


def test_a_listed_run_may_have_its_own_seeds(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        'trainer = "tabular"\nseeds = [0, 1]\n[[runs]]\npsi = 0.0\n'
        "[[runs]]\npsi = 0.1\nseeds = [3, 4, 5]\n",
    )
    sweep = load_sweep(path, tmp_path / "out")
    assert [(r.settings["psi"], r.settings["seed"]) for r in sweep.runs] == [
        (0.0, 0),
        (0.0, 1),
        (0.1, 3),
        (0.1, 4),
        (0.1, 5),
    ]
    assert sweep.setting_names == ("psi", "seed")
    assert all("seeds" not in r.config for r in sweep.runs)


def test_bootstrap_band_of_two_seeds_spans_them() -> None:
    """With two seeds a resample's mean is a, (a+b)/2 or b (chances 1/4, 1/2, 1/4), so the
    95% percentile band of 500 resamples is [min(a, b), max(a, b)] at every point; one seed
    or equal seeds give the curve itself."""
    from safeoc.experiments.stats import bootstrap_band

    curves = np.array([[0.0, 1.0, 5.0, -2.0], [2.0, 1.0, 3.0, 4.0]])
    low, high = bootstrap_band(curves, 500, seed=0)
    np.testing.assert_array_equal(low, curves.min(axis=0))
    np.testing.assert_array_equal(high, curves.max(axis=0))
    one = curves[:1]
    for edge in bootstrap_band(one, 500, seed=0):
        np.testing.assert_array_equal(edge, one[0])


@pytest.mark.parametrize(
    "path",
    sorted((Path(__file__).parents[1] / "examples" / "sweeps").glob("*.toml")),
    ids=lambda p: p.name,
)
def test_every_example_sweep_file_loads(path: Path, tmp_path: Path) -> None:
    # A sweep file committed ahead of its runs (a plan) must be one the runner accepts, every
    # run's settings a valid config.
    sweep = load_sweep(path, tmp_path / "out")
    assert sweep.runs and all(run.folder.startswith(str(tmp_path)) for run in sweep.runs)


def test_every_deep_preset_pins_the_compiler_of_its_committed_runs(tmp_path: Path) -> None:
    # Every experiment file names the compiler its committed runs were trained with (the claim
    # experiments': torch.compile; the critic loss study's: the ahead-of-time package) in its
    # stage files, so a relaunch trains those runs again bit for bit whatever PPOCConfig's
    # default compiler is; a file whose runs are eager (compile = false) names none.
    from safeoc.experiments import engine

    trained_with = {"critic_loss_study": "aot"}
    for name in engine.experiment_names():
        exp = engine.load_experiment(name)
        tuned, psi = engine.some_choice(exp)
        base = engine.stage_base(exp, tuned)
        texts = [engine.stage_text(exp, 2, engine.planned(exp, psi), base)]
        texts += [engine.tuning_text(exp)] if exp.tuning else []
        for i, text in enumerate(texts):
            sweep = load_sweep(write(tmp_path, text, f"{name}{i}.toml"), tmp_path / "x")
            compilers = {r.config.get("compiler") for r in sweep.runs}
            assert sweep.pack_seeds == 0, name  # separate runs, as committed
            if exp.base.get("compile") is False:  # eager runs: no compiler to pin
                assert compilers == {None} and not any(r.config["compile"] for r in sweep.runs)
                continue
            assert compilers == {trained_with.get(name, "torch")}, name


def test_exact_eval_is_a_flag_of_deep_sweeps(tmp_path: Path) -> None:
    deep = 'trainer = "deep"\nexact_eval = true\n[base]\nenv = "safeoc/FrozenFourRooms-v0"\n'
    sweep = load_sweep(write(tmp_path, deep, "a.toml"), tmp_path / "x")
    assert all(r.exact_eval for r in sweep.runs)
    for bad in ('trainer = "deep"\nexact_eval = 1\n', 'trainer = "tabular"\nexact_eval = true\n'):
        with pytest.raises(SweepError, match="exact_eval"):
            load_sweep(write(tmp_path, bad, "b.toml"), tmp_path / "x")


def test_a_finished_run_without_its_exact_evaluation_gets_it_when_the_sweep_runs_again(
    tmp_path: Path,
) -> None:
    text = (
        'trainer = "deep"\n[base]\nenv = "safeoc/FrozenFourRooms-v0"\ntotal_steps = 256\n'
        "n_steps = 128\nnum_envs = 2\nn_minibatches = 4\nn_epochs = 1\ncompile = false\n"
    )
    first = run_sweep(write(tmp_path, text, "a.toml"), tmp_path / "out", echo=lambda x: None)
    folder = tmp_path / "out" / first.rows[0]["folder"]
    assert not (folder / "eval_exact").exists()
    again = run_sweep(
        write(tmp_path, "exact_eval = true\n" + text, "b.toml"),
        tmp_path / "out",
        echo=lambda x: None,
    )
    assert again.skipped == 1 and (folder / "eval_exact" / "exact.json").is_file()
