"""The Python interface (safeoc.agents) against the trainers and evaluators it wraps."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from safeoc.agents import SafeOptionCritic, SafePPOC
from safeoc.deep.evaluate import evaluate_deep
from safeoc.deep.ppoc import PPOCConfig
from safeoc.deep.training import train_deep

ROOT = Path(__file__).parents[1]
SMALL = dict(n_steps=128, n_minibatches=4, n_epochs=2, compile=False)


def test_the_example_script_runs(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "python_api.py"), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "Safe-PPOC on Pendulum-v1 after 512 steps" in done.stdout
    assert "Safe OC on the frozen four rooms" in done.stdout
    assert (tmp_path / "pendulum" / "checkpoint.pt").is_file()


def test_learn_is_the_trainer_and_a_second_call_goes_on(tmp_path: Path) -> None:
    once = SafePPOC("CartPole-v1", psi=0.1, seed=2, run_dir=tmp_path / "once", **SMALL)
    once.learn(512)
    cfg = PPOCConfig(env="CartPole-v1", psi=0.1, seed=2, total_steps=512, **SMALL)
    direct = train_deep(tmp_path / "cli", cfg, progress=False, tensorboard=False)
    mine, theirs = once._agent.net.state_dict(), direct.net.state_dict()
    for a, b in zip(theirs.values(), mine.values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # Two calls: the second resumes with --steps 512 (the learning rate follows the schedule
    # of 256 steps, then that of 512), in the same run folder.
    twice = SafePPOC("CartPole-v1", psi=0.1, seed=2, run_dir=tmp_path / "twice", **SMALL)
    twice.learn(256).learn(256)
    assert twice.steps_done == 512 and twice._agent.update == 4


def test_predict_plays_the_evaluators_deterministic_policy(tmp_path: Path) -> None:
    agent = SafePPOC("CartPole-v1", psi=0.1, seed=0, run_dir=tmp_path / "r", **SMALL)
    agent.learn(512)
    expected = evaluate_deep(tmp_path / "r", episodes=2, seed=7)["deterministic"]["returns"]
    loaded = SafePPOC.load(tmp_path / "r")
    returns = []
    for episode in range(2):
        env = loaded.make_env()
        obs, _ = env.reset(seed=7 + episode)
        option, total, done = None, 0.0, False
        while not done:
            action, option = loaded.predict(obs, option)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    assert returns == expected


def test_tabular_learn_in_two_calls_equals_one(tmp_path: Path) -> None:
    a = SafeOptionCritic(psi=0.1, trials=2, seed=4, run_dir=tmp_path / "a").learn(60).learn(40)
    b = SafeOptionCritic(psi=0.1, trials=2, seed=4, run_dir=tmp_path / "b").learn(100)
    for name in ("theta", "nu", "kappa", "Q", "sigma"):
        np.testing.assert_array_equal(getattr(a.tables, name), getattr(b.tables, name))


def test_tabular_predict_takes_the_modes_of_mu_and_pi(tmp_path: Path) -> None:
    oc = SafeOptionCritic(psi=0.1, trials=1, seed=0, temperature=0.5, run_dir=tmp_path / "r")
    oc.learn(100)
    theta, kappa = oc.tables.theta[0], oc.tables.kappa[0]
    for state in (0, 10, 50):
        action, option = oc.predict(state)
        assert option == int(np.argmax(kappa[state]))  # softmax keeps the order of the logits
        assert action == int(np.argmax(theta[state, option]))
    exact = SafeOptionCritic.load(tmp_path / "r").evaluate_exact()
    assert exact.start_mean.shape == (1, oc.tables.theta.shape[1])


def test_agents_say_what_is_missing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="has not learned yet"):
        SafePPOC("CartPole-v1", **SMALL).predict(np.zeros(4))
    with pytest.raises(ValueError, match="has not learned yet"):
        SafeOptionCritic().predict(0)
    with pytest.raises(ValueError, match="holds no Safe-PPOC checkpoint"):
        SafePPOC.load(tmp_path)
