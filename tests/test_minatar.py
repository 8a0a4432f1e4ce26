"""MinAtar's games (``pip install -e ".[minatar]"``): made by id, snapshotted exactly."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from safeoc.checkpoint import load_arrays, save_arrays
from safeoc.deep.envstate import can_snapshot, restore, snapshot
from safeoc.envs import make_env

pytest.importorskip("minatar")
GAMES = ("Breakout", "Asterix", "Freeway", "Seaquest", "SpaceInvaders")


def play(env: gym.Env, actions: np.ndarray) -> list[tuple[bytes, float, bool]]:
    """Observation bytes, reward and episode end of each step; a new episode after each end."""
    out = []
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(int(a))
        out.append((obs.tobytes(), float(reward), bool(terminated or truncated)))
        if terminated or truncated:
            env.reset()
    return out


@pytest.mark.parametrize("game", GAMES)
def test_a_restored_game_plays_on_exactly(game: str, tmp_path: Path) -> None:
    # Snapshot mid-episode, through a checkpoint file (arrays, no pickle), into an environment
    # seeded otherwise: the next 300 steps (episode ends and new episodes included) are the
    # original's bit for bit; without the snapshot they are not.
    env = make_env(f"MinAtar/{game}-v1")
    env.reset(seed=1)
    actions = np.random.default_rng(0).integers(0, env.action_space.n, 500)
    play(env, actions[:200])
    assert can_snapshot(env)
    path = tmp_path / "snap.npz"
    save_arrays(path, snapshot(env), "snapshot")
    want = play(env, actions[200:])
    other = make_env(f"MinAtar/{game}-v1")
    other.reset(seed=99)
    assert play(other, actions[200:]) != want
    other.reset(seed=99)
    restore(other, load_arrays(path, "snapshot", ("minatar_state",)))
    assert play(other, actions[200:]) == want
    assert any(r != 0 for _, r, _ in want) or game == "Freeway"


def test_a_missing_minatar_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_minatar(name: str, *args: object, **kwargs: object) -> object:
        if name.startswith("minatar"):
            raise ImportError("No module named 'minatar'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_minatar)
    monkeypatch.delitem(gym.registry, "MinAtar/Breakout-v1", raising=False)
    with pytest.raises(ValueError, match=r"pip install -e '\.\[minatar\]'"):
        make_env("MinAtar/Breakout-v1")


def test_a_deep_run_on_minatar_resumes_exactly(tmp_path: Path) -> None:
    # Safe-PPOC on Breakout's image flattened (a Box of 10 x 10 x 4 booleans): stopped after one
    # update and resumed, the run logs what the uninterrupted one logs, bit for bit.
    import pandas as pd

    from safeoc.cli import main

    args = ["train", "deep", "--env", "MinAtar/Breakout-v1", "--options", "2", "--psi", "0.1"]
    args += ["--steps", "512", "--n-steps", "128", "--minibatches", "4", "--no-progress"]
    args += ["--no-tensorboard"]
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    assert main([*args, "--out", str(tmp_path / "parts"), "--max-updates", "1"]) == 0
    assert main(["train", "deep", "--out", str(tmp_path / "parts"), "--resume"]) == 0
    whole, parts = (pd.read_csv(tmp_path / n / "progress.csv") for n in ("whole", "parts"))
    columns = [c for c in whole.columns if "seconds" not in c and c != "steps_per_second"]
    assert len(whole) == 4
    pd.testing.assert_frame_equal(whole[columns], parts[columns], check_exact=True)
