"""Many seeds in one process (``safeoc train deep --seeds``): each seed of a batch is the separate
run of that seed (its first rollout bit for bit, its updates to float tolerance eagerly and
compiled), the seeds never mix, each seed's folder is an ordinary
run folder, and a batch killed and resumed equals the uninterrupted one bit for bit."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from safeoc.cli import main
from safeoc.deep.config import PPOCConfig
from safeoc.deep.ppoc import SafePPOC
from safeoc.deep.seeds import SeedBatch, parse_seeds
from safeoc.deep.training import seed_folder, train_deep, train_deep_seeds
from test_aot import TIMING_COLUMNS as TIMING
from test_aot import assert_equal_state

TIMING_COLUMNS = list(TIMING)
SMALL = dict(n_steps=64, num_envs=2, n_minibatches=4, n_epochs=2, total_steps=5 * 64 * 2)
TASKS = {
    "box": dict(env="Pendulum-v1", psi=0.1, max_grad_norm=0.05),
    "discrete": dict(env="safeoc/FrozenFourRooms-v0", n_options=4, psi=0.3, normalize_obs=False),
    "image": dict(env="MinAtar/Breakout-v1", n_options=2, psi=0.1),  # the CNN trunks
    "ppo": dict(env="CartPole-v1", n_options=1, psi=0.0),  # PPO: one option, no penalty
}


def small_config(task: str = "box", **changes: object) -> PPOCConfig:
    return PPOCConfig(**{**SMALL, **TASKS[task], "compile": False, **changes})


def separate(cfg: PPOCConfig, seed: int) -> SafePPOC:
    return SafePPOC(dataclasses.replace(cfg, seed=seed))


def assert_same_agent(a: SafePPOC, b: SafePPOC, rtol: float = 0.0, atol: float = 0.0) -> None:
    """Parameters and Adam moments equal (to the tolerances; 0: bit for bit)."""
    for (name, pa), pb in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=rtol, atol=atol, msg=name)
        sa, sb = a.optimizer.state[pa], b.optimizer.state[pb]
        assert float(sa["step"]) == float(sb["step"])
        for key in ("exp_avg", "exp_avg_sq"):  # relative to the largest entry, as compiled
            error = float((sa[key] - sb[key]).abs().max())
            assert error <= rtol * float(sb[key].abs().max()) + atol, (name, key)


def assert_same_rollout(a: object, b: object) -> None:
    for field in dataclasses.fields(a):  # type: ignore[arg-type]
        x, y = getattr(a, field.name), getattr(b, field.name)
        if x is None:
            assert y is None
        else:
            np.testing.assert_array_equal(x, y, err_msg=field.name)


def test_seeds_parse_as_ranges_and_lists() -> None:
    assert parse_seeds("0-3") == (0, 1, 2, 3)
    assert parse_seeds("0,3,7") == (0, 3, 7)
    assert parse_seeds("5-6, 1") == (5, 6, 1)
    assert parse_seeds("4") == (4,)
    for bad, message in (("3-1", "not a range"), ("a", "not a seed"), ("1,1", "twice")):
        with pytest.raises(ValueError, match=message):
            parse_seeds(bad)
    with pytest.raises(ValueError, match="not a"):
        parse_seeds("-2")


@pytest.mark.parametrize("task", list(TASKS))
def test_each_seed_of_an_eager_batch_is_its_separate_run(task: str) -> None:
    # The first rollout is the separate run's bit for bit; the updates (eager: one gradient by
    # vmap over the seeds) are too on this machine; the test allows float tolerance.
    cfg = small_config(task)
    batch = SeedBatch(cfg, (0, 3))
    alone = [separate(cfg, 0), separate(cfg, 3)]
    try:
        for update in range(3):
            rollouts = batch.collect()
            stats = batch.learn(rollouts)
            for k, agent in enumerate(alone):
                rollout = agent.collect()
                if update == 0:
                    assert_same_rollout(rollouts[k], rollout)
                own = agent.learn(rollout)
                for key in ("total", "variance", "policy", "value", "termination"):
                    assert stats[k][key] == pytest.approx(own[key], rel=1e-5, abs=1e-7), key
                assert_same_agent(batch.agents[k], agent, rtol=1e-5, atol=1e-7)
    finally:
        batch.close()


def test_a_batch_of_one_seed_is_its_separate_run_bit_for_bit() -> None:
    # One seed learns as its separate run does (no seed axis).
    cfg = small_config()
    batch, alone = SeedBatch(cfg, (4,)), separate(cfg, 4)
    try:
        for _ in range(2):
            stats = batch.learn(batch.collect())
            assert stats == [alone.learn(alone.collect())]
        assert_same_agent(batch.agents[0], alone)
    finally:
        batch.close()
        alone.envs.close()


def batch_weights(
    cfg: PPOCConfig, seeds: tuple[int, ...], updates: int
) -> list[list[torch.Tensor]]:
    batch = SeedBatch(cfg, seeds)
    try:
        for _ in range(updates):
            batch.learn(batch.collect())
    finally:
        batch.close()
    return [[p.detach().clone() for p in a.net.parameters()] for a in batch.agents]


@pytest.mark.parametrize("compiled", ["eager", "torch"])
def test_a_seeds_numbers_do_not_depend_on_the_other_seeds(
    compiled: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Seed 0 beside seed 1 and beside seed 2 (other data, other weights): bit for bit the same.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = small_config(
        compile=compiled != "eager", compiler="aot" if compiled == "aot" else "torch"
    )
    first, second = batch_weights(cfg, (0, 1), 2), batch_weights(cfg, (0, 2), 2)
    for a, b in zip(first[0], second[0], strict=True):
        assert torch.equal(a, b)
    assert not all(torch.equal(a, b) for a, b in zip(first[1], second[1], strict=True))


@pytest.mark.parametrize(
    ("compiler", "task"),
    [
        ("torch", "box"),
        pytest.param("aot", "box", marks=pytest.mark.slow),  # builds a package
        pytest.param("torch", "image", marks=pytest.mark.slow),  # the CNN trunks
    ],
)
def test_a_compiled_batch_is_its_separate_compiled_runs_bit_for_bit(
    compiler: str, task: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Compiled, each seed runs its own compiled update (no seed axis): its losses, weights and
    # Adam moments are its separate compiled run's, bit for bit, as the learning rate anneals.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = small_config(task, compile=True, compiler=compiler)
    batch = SeedBatch(cfg, (0, 3))
    alone = [separate(cfg, 0), separate(cfg, 3)]
    try:
        for _ in range(3):
            stats = batch.learn(batch.collect())
            for k, agent in enumerate(alone):
                assert stats[k] == agent.learn(agent.collect())
                assert_same_agent(batch.agents[k], agent)
        assert batch.update is None and batch.agents[0].fused.kind == compiler
    finally:
        batch.close()
        for agent in alone:
            agent.envs.close()


def test_each_seed_folder_is_an_ordinary_run(tmp_path: Path) -> None:
    # Its config is the separate run's (its own seed), batch.json names the batch, progress.csv
    # holds the separate run's numbers, and `safeoc evaluate` reads it unchanged.
    cfg = small_config()
    out = tmp_path / "batch"
    train_deep_seeds(out, cfg, (2, 5), progress=False, tensorboard=False)
    train_deep(
        tmp_path / "alone", dataclasses.replace(cfg, seed=5), progress=False, tensorboard=False
    )
    folder = seed_folder(out, 5)
    config = json.loads((folder / "config.json").read_text())
    assert config == json.loads((tmp_path / "alone" / "config.json").read_text())
    assert json.loads((folder / "batch.json").read_text())["seeds"] == [2, 5]
    batched = pd.read_csv(folder / "progress.csv").drop(columns=[*TIMING_COLUMNS, "seeds_in_batch"])
    alone = pd.read_csv(tmp_path / "alone" / "progress.csv").drop(columns=TIMING_COLUMNS)
    pd.testing.assert_frame_equal(batched, alone, check_exact=False, rtol=1e-5, atol=1e-7)
    assert main(["evaluate", str(folder), "--episodes", "2"]) == 0
    assert (folder / "eval" / "evaluation.json").is_file()


def batch_numbers(out: Path, seeds: tuple[int, ...]) -> list[tuple[pd.DataFrame, dict]]:
    return [
        (
            pd.read_csv(seed_folder(out, s) / "progress.csv").drop(columns=TIMING_COLUMNS),
            torch.load(seed_folder(out, s) / "checkpoint.pt", weights_only=True),
        )
        for s in seeds
    ]


def test_a_killed_batch_resumed_equals_the_uninterrupted_one(tmp_path: Path) -> None:
    args = ["train", "deep", "--env", "Pendulum-v1", "--psi", "0.1", "--n-steps", "64"]
    args += ["--num-envs", "2", "--minibatches", "4", "--epochs", "2", "--steps", "2560"]
    args += ["--seeds", "1,4", "--checkpoint-every", "2", "--no-progress", "--no-tensorboard"]
    args += ["--no-compile"]
    killed = tmp_path / "killed"
    code = "import sys; from safeoc.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, *args, "--out", str(killed)])
    progress = seed_folder(killed, 4) / "progress.csv"
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if progress.is_file() and len(progress.read_text().splitlines()) >= 6:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    rows = len(progress.read_text().splitlines()) - 1
    assert 5 <= rows < 20, "the batch must be killed part-way"
    assert main(["train", "deep", "--out", str(killed), "--resume", "--no-progress"]) == 0
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    for (pa, sa), (pb, sb) in zip(
        batch_numbers(killed, (1, 4)), batch_numbers(tmp_path / "whole", (1, 4)), strict=True
    ):
        pd.testing.assert_frame_equal(pa, pb, check_exact=True)
        assert_equal_state(sa, sb)
        assert int(sa["update"]) == 20


def test_bad_seed_options_are_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["train", "deep", "--env", "Pendulum-v1", "--steps", "128", "--no-progress"]
    for extra, message in (
        (["--seeds", "3-1"], "not a range"),
        (["--seeds", "0-2", "--seed", "4"], "--seed and --seeds"),
        (["--seeds", "x"], "not a seed"),
    ):
        assert main([*base, *extra, "--out", str(tmp_path / "run")]) != 0
        err = capsys.readouterr().err.strip()
        assert message in err and "Traceback" not in err, err
        assert len(err.splitlines()) == 1, err
        assert not (tmp_path / "run").exists()
