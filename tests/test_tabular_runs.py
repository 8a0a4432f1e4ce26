"""Tabular runs: learning, run folders, checkpoints, resume after a kill, and the CLI."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest

import safeoc  # noqa: F401
from safeoc.checkpoint import CheckpointError, generator_from_state, generator_state
from safeoc.cli import main
from safeoc.runs import CHECKPOINT_FILES, METRICS_FILE
from safeoc.tabular.engine import CompiledModel, run_trials
from safeoc.tabular.soc import SOCConfig, SOCTables, psi_table, trial_generators
from safeoc.tabular.train import TabularRunConfig, load_run, train_tabular

CHECKPOINT_FILE = CHECKPOINT_FILES["tabular"]


def engine_metrics(cfg: SOCConfig, trials: int, episodes: int, seed: int = 0) -> np.ndarray:
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    compiled = CompiledModel.from_model(env.model(), env.frozen_states)
    tables = SOCTables.initial(104, 4, cfg, trials=trials)
    metrics, _ = run_trials(
        tables,
        psi_table(cfg.psi, 104, cfg.n_options),
        cfg,
        compiled,
        trial_generators(seed, trials),
        episodes,
        500,
    )
    return metrics


def test_learning_beats_the_random_policy() -> None:
    # The threshold is measured, not guessed: the same engine with every step size at 0 keeps
    # the initial tables, i.e. uniform pi and mu, so it gives the random policy's return.
    frozen_cfg = SOCConfig(alpha_q=0, alpha_sigma=0, alpha_theta=0, alpha_nu=0, alpha_kappa=0)
    random_disc = engine_metrics(frozen_cfg, 10, 100)[:, :, 1].mean()  # about 9.4
    oc = engine_metrics(SOCConfig(psi=0.0), 10, 1000)[:, -100:]
    safe = engine_metrics(SOCConfig(psi=0.1), 10, 1000)[:, -100:]
    # Discounted return of the last 100 of 1000 episodes, 10 trials, seed 0 (about 26.7 for
    # option-critic and 18.3 for Safe OC): both learned to reach the goal faster than chance.
    assert oc[:, :, 1].mean() > 2.0 * random_disc
    assert safe[:, :, 1].mean() > 1.5 * random_disc
    assert (oc[:, :, 1].mean(axis=1) > random_disc).all()
    # And psi > 0 did what it is for: fewer steps in the frozen patch per step taken.
    frozen_share = lambda m: m[:, :, 5].sum() / m[:, :, 2].sum()  # noqa: E731
    assert frozen_share(safe) < frozen_share(oc)


def test_generator_state_round_trip() -> None:
    rng = np.random.default_rng(42)
    rng.random(17)
    rng.standard_normal(3)
    copy = generator_from_state(generator_state(rng))
    np.testing.assert_array_equal(rng.random(100), copy.random(100))


def small_cfg(**soc: float) -> TabularRunConfig:
    return TabularRunConfig(
        trials=3, episodes=40, seed=4, checkpoint_every=15, soc=SOCConfig(psi=0.1, **soc)
    )


def test_run_folder_contents(tmp_path: Path) -> None:
    out = tmp_path / "run"
    state = train_tabular(out, small_cfg(), progress=False)
    config = json.loads((out / "config.json").read_text())
    assert config["trainer"] == "tabular" and config["soc"]["temperature"] == 0.5
    with np.load(out / CHECKPOINT_FILE, allow_pickle=False) as data:
        assert data["theta"].shape == (3, 104, 4, 4) and data["nu"].shape == (3, 104, 4)
        assert data["kappa"].shape == (3, 104, 4) and data["sigma"].shape == (3, 104, 4, 4)
        assert data["Q"].shape == (3, 104, 4, 4) and int(data["episode"]) == 40
        assert data["rng_state"].shape == (3, 6)
        assert all(data[name].dtype != object for name in data.files)
    frame = pd.read_parquet(out / METRICS_FILE)
    assert len(frame) == 3 * 40
    assert list(frame.columns) == [
        "trial",
        "episode",
        "return",
        "discounted_return",
        "length",
        "abs_td_sum",
        "option_switches",
        "frozen_steps",
    ]
    assert np.isfinite(frame.to_numpy(dtype=float)).all()
    np.testing.assert_array_equal(
        state.metrics[1, :, 2], frame[frame.trial == 1]["length"].to_numpy()
    )
    assert not list(out.glob(".*.tmp"))


def test_chunked_run_equals_engine(tmp_path: Path) -> None:
    state = train_tabular(tmp_path / "run", small_cfg(), progress=False)
    direct = engine_metrics(SOCConfig(psi=0.1), 3, 40, seed=4)
    np.testing.assert_array_equal(state.metrics, direct)


def test_resume_extends_to_the_same_result(tmp_path: Path) -> None:
    whole = train_tabular(tmp_path / "a", small_cfg(), progress=False)
    half = TabularRunConfig(**{**small_cfg().__dict__, "episodes": 25})
    train_tabular(tmp_path / "b", half, progress=False)
    resumed = train_tabular(tmp_path / "b", resume=True, episodes=40, progress=False)
    for name in SOCTables.NAMES:
        np.testing.assert_array_equal(getattr(whole.tables, name), getattr(resumed.tables, name))
    np.testing.assert_array_equal(whole.metrics, resumed.metrics)


def test_resume_after_kill_equals_uninterrupted(tmp_path: Path) -> None:
    args = [
        "train",
        "tabular",
        "--trials",
        "6",
        "--episodes",
        "3000",
        "--seed",
        "9",
        "--psi",
        "0.1",
        "--checkpoint-every",
        "50",
        "--workers",
        "1",
        "--no-progress",
    ]
    killed = tmp_path / "killed"
    code = "import sys; from safeoc.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, *args, "--out", str(killed)])
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            ckpt = killed / CHECKPOINT_FILE
            if ckpt.exists() and load_run(killed).episode >= 100:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    stopped_at = load_run(killed).episode
    assert 100 <= stopped_at < 3000, "the run must be killed part-way"
    assert main([*args[:2], "--out", str(killed), "--resume", "--no-progress"]) == 0
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    a, b = load_run(killed), load_run(tmp_path / "whole")
    assert a.episode == b.episode == 3000
    for name in SOCTables.NAMES:
        np.testing.assert_array_equal(getattr(a.tables, name), getattr(b.tables, name))
    np.testing.assert_array_equal(a.metrics, b.metrics)


def test_checkpoint_refuses_foreign_and_damaged_files(tmp_path: Path) -> None:
    out = tmp_path / "run"
    train_tabular(out, small_cfg(), progress=False)
    ckpt = out / CHECKPOINT_FILE
    good = ckpt.read_bytes()
    ckpt.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="not a readable safeoc checkpoint"):
        load_run(out)
    with ckpt.open("wb") as f:
        np.savez(f, theta=np.zeros(3))
    with pytest.raises(CheckpointError, match="format tag"):
        load_run(out)
    with ckpt.open("wb") as f:
        np.savez(f, format=np.array("safeoc-tabular-v1"), theta=np.zeros(3))
    with pytest.raises(CheckpointError, match="lacks the arrays"):
        load_run(out)


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_cli_train_refuses_existing_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "run")
    base = ["train", "tabular", "--trials", "2", "--episodes", "10", "--out", out, "--no-progress"]
    code, stdout, _ = run_cli(base, capsys)
    assert code == 0 and "2 trials x 10 episodes" in stdout
    before = (tmp_path / "run" / CHECKPOINT_FILE).read_bytes()
    code, _, err = run_cli(base, capsys)
    assert code == 2 and "exists; pass --resume" in err and err.count("\n") == 1
    assert (tmp_path / "run" / CHECKPOINT_FILE).read_bytes() == before
    code, _, _ = run_cli([*base, "--overwrite", "--psi", "0.3"], capsys)
    assert code == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["soc"]["psi"] == 0.3
    code, _, err = run_cli(["train", "tabular", "--out", out, "--resume", "--psi", "1"], capsys)
    assert code == 2 and "drop --psi (only --episodes may change)" in err


def test_cli_overwrite_refuses_a_foreign_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    code, _, err = run_cli(["train", "tabular", "--out", str(tmp_path), "--overwrite"], capsys)
    assert code == 2 and "safeoc did not make it" in err
    assert (tmp_path / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--trials", "0"], "trials must be an int >= 1, got 0"),
        (["--episodes", "-5"], "episodes must be an int >= 1, got -5"),
        (["--seed", "-1"], "seed must be an int >= 0, got -1"),
        (["--temperature", "0"], "temperature must be a finite number in [1e-06, 1e+06], got 0.0"),
        (["--gamma", "2"], "gamma must be a finite number in [0, 1], got 2.0"),
        (["--options", "0"], "n_options must be an int >= 1, got 0"),
        (["--alpha-theta", "-0.1"], "alpha_theta must be a finite number >= 0, got -0.1"),
        (["--alpha-q", "1.5"], "alpha_q must be a finite number in [0, 1], got 1.5"),
        (["--env", ":::"], "bad environment id ':::': expected Id"),
        (["--env", "CartPole-v1"], "'CartPole-v1' has a Box observation_space"),
        (["--env", "Nope-v9"], "unknown environment 'Nope-v9'"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
        (["--trials", "x"], "Invalid value for '--trials'"),
        (["--bootstrap", "max"], "Invalid value for '--bootstrap'"),
        (["--resume"], "not a safeoc run folder"),
    ],
)
def test_cli_bad_values(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    out = tmp_path / "run"
    code, _, err = run_cli(["train", "tabular", "--out", str(out), *extra], capsys)
    assert code == 2
    assert message in err and err.count("\n") == 1 and err.startswith("error: ")
    assert not out.exists() or not any(out.iterdir())


def test_cli_train_other_discrete_env(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, stdout, _ = run_cli(
        [
            "train",
            "tabular",
            "--env",
            "FrozenLake-v1",
            "--trials",
            "2",
            "--episodes",
            "50",
            "--out",
            str(tmp_path / "lake"),
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0 and "FrozenLake-v1" in stdout
    # 16 observations and 5 terminal copies (holes and goal) of the model's states
    assert load_run(tmp_path / "lake").tables.theta.shape == (2, 21, 4, 4)


def test_training_in_memory_equals_a_run_folder_and_stops_on_nan(tmp_path: Path) -> None:
    """train_in_memory gives train_tabular's tables and metrics bit for bit; a reward whose
    square overflows makes it raise Diverged naming the chunk, not return NaN tables."""
    from dataclasses import replace

    from safeoc.checks import Diverged
    from safeoc.envs.model import random_model
    from safeoc.tabular.train import Problem, make_problem, train_in_memory

    cfg = TabularRunConfig(trials=2, episodes=30, seed=4, checkpoint_every=7)
    kept = train_in_memory(cfg, progress=False)
    saved = train_tabular(tmp_path / "run", cfg, progress=False, workers=1)
    for name in SOCTables.NAMES:
        np.testing.assert_array_equal(getattr(kept.tables, name), getattr(saved.tables, name))
    np.testing.assert_array_equal(kept.metrics, saved.metrics)
    assert make_problem(cfg).max_steps == 500

    model = random_model(5, 2, np.random.default_rng(0))
    huge = replace(model, reward_mean=np.full_like(model.reward_mean, 1e160))
    problem = Problem(model=huge, frozen=np.zeros(5, dtype=bool), max_steps=50)
    small = TabularRunConfig(trials=1, episodes=20, checkpoint_every=5, soc=SOCConfig(n_options=2))
    with pytest.raises(Diverged, match=r"became NaN or infinite in episodes 1-5"):
        train_in_memory(small, problem, progress=False)
