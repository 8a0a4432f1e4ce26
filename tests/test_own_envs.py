"""Environments the project was not built around: the tabular model of toy-text environments
(and of small custom ones) against Monte Carlo returns of the environment itself."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import safeoc  # noqa: F401
from safeoc.cli import main
from safeoc.deep.envs import make_env as make_deep_env
from safeoc.deep.ppoc import PPOCConfig
from safeoc.deep.training import load_checkpoint, train_deep
from safeoc.envs import tabular_model
from safeoc.envs.model import START_RESETS
from safeoc.io import CONFIG_VERSION
from safeoc.tabular.exact import OptionPolicy, evaluate
from safeoc.tabular.train import TabularRunConfig, load_run, make_problem


class CashOut(gym.Env):
    """Positions 0..3; action 0 walks right (p 0.8, reward -0.1), action 1 cashes out: reward =
    position and the episode ends there. No state ends an episode on arrival."""

    observation_space = gym.spaces.Discrete(4)
    action_space = gym.spaces.Discrete(2)

    def __init__(self) -> None:
        self.P = {
            s: {
                0: [(0.8, min(s + 1, 3), -0.1, False), (0.2, s, -0.1, False)],
                1: [(1.0, s, float(s), True)],
            }
            for s in range(4)
        }
        self.initial_state_distrib = np.array([1.0, 0.0, 0.0, 0.0])
        self.s = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.s = 0
        return self.s, {}

    def step(self, action: int):
        outcomes = self.P[self.s][int(action)]
        k = self.np_random.choice(len(outcomes), p=[o[0] for o in outcomes])
        _, self.s, reward, done = outcomes[k]
        return self.s, reward, done, False, {}


class RandomStart(gym.Env):
    """Starts in state 0 or 1 with probability 1/2 each (no initial_state_distrib); the only
    action ends the episode with reward 1 in state 1 and 0 in state 0."""

    observation_space = gym.spaces.Discrete(2)
    action_space = gym.spaces.Discrete(1)

    def __init__(self) -> None:
        self.P = {s: {0: [(1.0, s, float(s), True)]} for s in range(2)}
        self.s = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.s = int(self.np_random.integers(2))
        return self.s, {}

    def step(self, action: int):
        return self.s, float(self.s), True, False, {}


gym.register("test/CashOut-v0", entry_point=CashOut)
gym.register("test/RandomStart-v0", entry_point=RandomStart)


def environment_returns(env_id: str, gamma: float, episodes: int, seed: int) -> np.ndarray:
    """Discounted returns of uniformly random actions, stepping the environment itself (no
    time limit; cut where gamma^t < 1e-12)."""
    env = gym.make(env_id).unwrapped
    rng = np.random.default_rng(seed)
    horizon = math.ceil(math.log(1e-12) / math.log(gamma))
    returns = np.empty(episodes)
    for i in range(episodes):
        env.reset(seed=seed + i)
        g, discount = 0.0, 1.0
        for _ in range(horizon):
            _, r, terminated, _, _ = env.step(int(rng.integers(env.action_space.n)))
            g += discount * r
            discount *= gamma
            if terminated:
                break
        returns[i] = g
    return returns


def model_moments(env_id: str, gamma: float) -> tuple[float, float]:
    """Exact mean and variance of the same returns from the model (one option, uniform pi)."""
    model = tabular_model(gym.make(env_id))
    n_s, n_a = model.n_states, model.n_actions
    policy = OptionPolicy(
        pi=np.full((n_s, 1, n_a), 1.0 / n_a), beta=np.zeros((n_s, 1)), mu=np.ones((n_s, 1))
    )
    exact = evaluate(policy, model, gamma)
    mean = float(model.start @ exact.start_mean)
    second = float(model.start @ (exact.start_var + exact.start_mean**2))
    return mean, second - mean**2


@pytest.mark.parametrize(
    ("env_id", "gamma", "episodes"),
    [
        ("test/CashOut-v0", 0.9, 4000),
        ("test/RandomStart-v0", 0.9, 4000),
        ("FrozenLake-v1", 0.95, 4000),
        ("CliffWalking-v1", 0.8, 1500),
        ("CliffWalkingSlippery-v1", 0.8, 1500),
        ("Taxi-v4", 0.8, 1500),
    ],
)
def test_exact_moments_equal_the_environments_own_returns(
    env_id: str, gamma: float, episodes: int
) -> None:
    """Mean and variance within 4 standard errors of Monte Carlo on the environment."""
    mean, var = model_moments(env_id, gamma)
    g = environment_returns(env_id, gamma, episodes, seed=0)
    n, s2 = len(g), g.var(ddof=1)
    m4 = np.mean((g - g.mean()) ** 4)
    se_var = math.sqrt(max(m4 - s2**2 * (n - 3) / (n - 1), 0.0) / n)
    assert abs(g.mean() - mean) < 4 * math.sqrt(s2 / n) + 1e-12, (g.mean(), mean)
    assert abs(s2 - var) < 4 * se_var + 1e-12, (s2, var)


def test_a_terminating_action_does_not_make_its_state_terminal() -> None:
    model = tabular_model(gym.make("test/CashOut-v0"))
    assert model.terminal.tolist() == [False] * 4 + [True] * 4
    assert model.observation.tolist() == [0, 1, 2, 3, 0, 1, 2, 3]
    mean, var = model_moments("test/CashOut-v0", 0.9)
    assert mean > 0.1 and var > 0.1  # every state terminal would give 0 and 0


def test_a_start_distribution_without_initial_state_distrib_comes_from_resets() -> None:
    model = tabular_model(gym.make("test/RandomStart-v0"))
    se = math.sqrt(0.25 / START_RESETS)
    assert abs(model.start[0] - 0.5) < 4 * se and model.start[0] + model.start[1] == 1.0
    assert (
        model.notes and f"estimated from {START_RESETS} resets (2 start states)" in model.notes[0]
    )


class NeverEnds(gym.Env):
    """Two states and no way to end an episode."""

    observation_space = gym.spaces.Discrete(2)
    action_space = gym.spaces.Discrete(1)

    def __init__(self) -> None:
        self.P = {0: {0: [(1.0, 1, 1.0, False)]}, 1: {0: [(1.0, 0, 0.0, False)]}}
        self.initial_state_distrib = np.array([1.0, 0.0])


gym.register("test/NeverEnds-v0", entry_point=NeverEnds)


def test_time_limits_are_the_environments_own_or_given(tmp_path: Path) -> None:

    assert make_problem(TabularRunConfig(env="FrozenLake-v1")).max_steps == 100  # its TimeLimit
    cliff = make_problem(TabularRunConfig(env="CliffWalking-v1"))
    assert cliff.max_steps is None and "has no time limit" in cliff.notes[-1]
    given = make_problem(TabularRunConfig(env="CliffWalking-v1", max_episode_steps=7))
    assert given.max_steps == 7 and given.notes == ()
    with pytest.raises(ValueError, match=r"never end .* give --max-episode-steps"):
        make_problem(TabularRunConfig(env="test/NeverEnds-v0"))
    args = ["train", "tabular", "--env", "CliffWalking-v1", "--trials", "1", "--episodes", "3"]
    assert main([*args, "--max-episode-steps", "5", "--out", str(tmp_path / "r")]) == 0
    assert load_run(tmp_path / "r").metrics[0, :, 2].max() <= 5  # episode lengths


def test_env_kwargs_reach_the_environment(tmp_path: Path) -> None:

    args = ["train", "tabular", "--env", "FrozenLake-v1", "--trials", "1", "--episodes", "5"]
    args += ["--env-kwargs", '{"is_slippery": false, "map_name": "8x8"}', "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "r")]) == 0
    run = load_run(tmp_path / "r")
    assert run.cfg.env_kwargs == {"is_slippery": False, "map_name": "8x8"}
    assert run.tables.theta.shape[1] == 64 + 11  # 8x8 observations, 10 holes and the goal


def test_rewards_are_the_environments_own_outcomes(tmp_path: Path) -> None:
    """CliffWalkingSlippery pays -1 or -100 where both lead to the same state: the learner
    draws those values (its returns are integers), not a Normal with their mean and variance."""
    model = tabular_model(gym.make("CliffWalkingSlippery-v1"))
    values, _, count, std = model.reward_draws()
    two = np.argwhere(count > 1)
    assert len(two) > 0 and (std == 0).all()
    s, a, s2 = two[0]
    assert sorted(values[s, a, s2]) == [-100.0, -1.0]
    args = ["train", "tabular", "--env", "CliffWalkingSlippery-v1", "--trials", "2"]
    args += ["--episodes", "30", "--max-episode-steps", "200", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "r")]) == 0
    returns = load_run(tmp_path / "r").metrics[:, :, 0]
    assert np.array_equal(returns, np.round(returns)) and returns.min() <= -100


def test_the_documented_custom_environment_trains_by_module_id(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """docs/own-environment.md's example, run as a user would: its module beside them, the
    ``safeoc`` console script, ``--env my_envs:my/Corridor-v0``."""
    doc = (Path(__file__).parents[1] / "docs" / "own-environment.md").read_text()
    (tmp_path / "my_envs.py").write_text(doc.split("```python\n")[1].split("```")[0])
    script = Path(sys.executable).parent / "safeoc"
    args = [str(script), "train", "tabular", "--env", "my_envs:my/Corridor-v0", "--options", "2"]
    args += ["--trials", "2", "--episodes", "30", "--no-progress"]
    done = subprocess.run([*args, "--out", "runs/c"], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    monkeypatch.syspath_prepend(str(tmp_path))  # so that this process finds my_envs too
    assert load_run(tmp_path / "runs" / "c").tables.theta.shape == (2, 3 + 1, 2, 2)
    missing = subprocess.run(
        [str(script), "train", "tabular", "--env", "nomodule:X-v0", "--out", "r"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert missing.stderr.count("\n") == 1 and "No module named 'nomodule'" in missing.stderr


# -- the deep trainer --------------------------------------------------------------------------

DEEP_SMALL = dict(n_steps=64, num_envs=2, n_minibatches=4, n_epochs=1, compile=False)


class Pixels(gym.Env):
    """An image observation (4 x 4 x 3 bytes) and two actions."""

    observation_space = gym.spaces.Box(0, 255, (4, 4, 3), dtype=np.uint8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), float(action), False, False, {}


gym.register("test/Pixels-v0", entry_point=Pixels, max_episode_steps=10)


def test_deep_observations_are_flattened_discrete_one_hot_tuple_concatenated() -> None:
    pixels = make_deep_env("test/Pixels-v0", {})
    obs, _ = pixels.reset(seed=0)
    assert obs.shape == (48,)  # the image as a flat vector
    lake = make_deep_env("FrozenLake-v1", {"map_name": "8x8"})
    obs, _ = lake.reset(seed=0)
    assert obs.shape == (64,) and obs.sum() == 1.0 and obs[0] == 1.0  # one-hot of state 0
    jack = make_deep_env("Blackjack-v1", {})
    obs, _ = jack.reset(seed=0)
    assert obs.shape == (32 + 11 + 2,) and obs.sum() == 3.0  # one-hot of each of the 3 parts


def test_deep_env_kwargs_and_module_ids(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "deep_mod.py").write_text(
        "import gymnasium as gym\n"
        "gym.register('deepmod/Pend-v0', "
        "entry_point='gymnasium.envs.classic_control.pendulum:PendulumEnv', "
        "max_episode_steps=50)\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    args = ["train", "deep", "--env", "deep_mod:deepmod/Pend-v0", "--steps", "128"]
    args += ["--n-steps", "64", "--minibatches", "2", "--env-kwargs", '{"g": 3.7}']
    assert main([*args, "--no-compile", "--no-progress", "--no-tensorboard", "--out", "r"]) == 0
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["env_kwargs"] == {"g": 3.7} and saved["config_version"] == CONFIG_VERSION == 7
    assert make_deep_env("deep_mod:deepmod/Pend-v0", saved["env_kwargs"]).unwrapped.g == 3.7


def test_a_deep_run_on_an_environment_without_snapshot_resumes_with_new_episodes(
    tmp_path: Path,
) -> None:
    cfg = PPOCConfig(
        env="Blackjack-v1", total_steps=4 * 128, seed=1, checkpoint_every=1, **DEEP_SMALL
    )
    notes: list[str] = []
    train_deep(
        tmp_path / "r", cfg, progress=False, tensorboard=False, max_updates=2, echo=notes.append
    )
    resumed = train_deep(
        tmp_path / "r", resume=True, progress=False, tensorboard=False, echo=notes.append
    )
    assert resumed.update == 4 and len(notes) == 2  # once per call, before training
    assert "cannot be snapshotted" in notes[0]
    state = load_checkpoint(tmp_path / "r" / "checkpoint.pt")
    assert all("restart" in snap for snap in state["envs"])


def test_deep_configs_of_version_1_have_no_env_kwargs_and_later_ones_must_say() -> None:
    old = asdict(PPOCConfig(env="CartPole-v1"))  # as a version-1 safeoc wrote it
    del old["env_kwargs"]
    assert PPOCConfig.from_dict({**old, "config_version": 1}).env_kwargs == {}
    with pytest.raises(ValueError, match="env_kwargs"):
        PPOCConfig.from_dict({**old, "config_version": 2})


def test_sweep_files_carry_env_kwargs(tmp_path: Path) -> None:
    sweep = tmp_path / "s.toml"
    sweep.write_text(
        'trainer = "tabular"\nseeds = [0]\n\n[base]\nenv = "FrozenLake-v1"\n'
        "env_kwargs = { is_slippery = false }\ntrials = 1\nepisodes = 5\n\n[grid]\npsi = [0.0]\n"
    )
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "sw")]) == 0
    (run,) = (tmp_path / "sw").glob("psi=*")
    assert load_run(run).cfg.env_kwargs == {"is_slippery": False}


def test_a_resumed_deep_run_can_be_extended(tmp_path: Path) -> None:
    """--resume --steps N: the run goes on to N steps; the learning rate follows the schedule
    of a run of N steps, lr0 (1 - update / n_updates), from the update reached."""
    base = ["train", "deep", "--env", "CartPole-v1", "--n-steps", "128", "--minibatches", "4"]
    base += ["--no-compile", "--no-progress", "--no-tensorboard", "--out", str(tmp_path / "r")]
    assert main([*base, "--steps", "256"]) == 0
    assert main([*base, "--resume", "--steps", "128"]) == 2  # below the 256 steps done
    extended = train_deep(tmp_path / "r", resume=True, total_steps=512, progress=False)
    assert extended.update == 4 and extended.global_step == 512
    lr0 = extended.cfg.learning_rate
    assert extended.optimizer.param_groups[0]["lr"] == pytest.approx(lr0 * (1 - 3 / 4))
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["total_steps"] == 512
    assert (tmp_path / "r" / "progress.csv").read_text().count("\n") == 1 + 4


class DictWalk(gym.Env):
    """A Dict observation (a position Box and a Discrete flag) and a Box action: the position
    moves by the action; the episode ends after 20 steps."""

    observation_space = gym.spaces.Dict(
        {"flag": gym.spaces.Discrete(2), "pos": gym.spaces.Box(-10.0, 10.0, (2,))}
    )
    action_space = gym.spaces.Box(-1.0, 1.0, (2,))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos, self.t = self.np_random.normal(size=2), 0
        return self.observe(), {}

    def observe(self) -> dict:
        return {"flag": int(self.pos[0] > 0), "pos": self.pos.astype(np.float32)}

    def step(self, action):
        self.pos = np.clip(self.pos + np.asarray(action), -10.0, 10.0)
        self.t += 1
        return self.observe(), -float(np.abs(self.pos).sum()), False, self.t >= 20, {}


gym.register("test/DictWalk-v0", entry_point=DictWalk)


def test_a_dict_observation_trains_and_its_run_resumes(tmp_path: Path) -> None:
    env = make_deep_env("test/DictWalk-v0", {})
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2 + 2,)  # one-hot flag, then the position
    cfg = PPOCConfig(env="test/DictWalk-v0", total_steps=4 * 128, checkpoint_every=1, **DEEP_SMALL)
    notes: list[str] = []
    train_deep(tmp_path / "r", cfg, progress=False, tensorboard=False, max_updates=2)
    agent = train_deep(
        tmp_path / "r", resume=True, progress=False, tensorboard=False, echo=notes.append
    )
    assert agent.update == 4 and notes and "cannot be snapshotted" in notes[0]
