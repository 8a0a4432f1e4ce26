"""The four-rooms environments: API, layout facts, exact model against sampling, validation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy import stats

import safeoc
from safeoc.envs import ENV_IDS, FROZEN_FOUR_ROOMS_LAYOUT, FourRoomsEnv, tabular_model


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_check_env_passes(env_id: str) -> None:
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.spec is not None and env.spec.max_episode_steps == 500


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("mode", ["ansi", "rgb_array"])
def test_render_modes(env_id: str, mode: str) -> None:
    env = gym.make(env_id, render_mode=mode)
    env.reset(seed=3)
    frame = env.render()
    if mode == "ansi":
        assert isinstance(frame, str) and frame.count("A") == 1 and frame.count("G") == 1
        assert frame.count("F") == (15 if "Frozen" in env_id else 0)
    else:
        assert isinstance(frame, np.ndarray) and frame.shape == (13 * 16, 13 * 16, 3)
        assert frame.dtype == np.uint8


def test_module_prefix_makes_without_import() -> None:
    env = gym.make("safeoc:safeoc/FrozenFourRooms-v0")
    assert isinstance(env.unwrapped, FourRoomsEnv)
    assert safeoc.__version__


def rollout(env: gym.Env, seed: int, steps: int) -> list[tuple]:
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    trace = [(int(obs),)]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        trace.append((int(obs), float(r), term, trunc, info["cell"], info["frozen"]))
        if term or trunc:
            obs, _ = env.reset()
            trace.append((int(obs),))
    return trace


def test_seeded_determinism() -> None:
    a = rollout(gym.make("safeoc/FrozenFourRooms-v0"), seed=7, steps=3000)
    b = rollout(gym.make("safeoc/FrozenFourRooms-v0"), seed=7, steps=3000)
    c = rollout(gym.make("safeoc/FrozenFourRooms-v0"), seed=8, steps=3000)
    assert a == b
    assert a != c


def test_layout_facts() -> None:
    env = FourRoomsEnv()
    assert env.observation_space.n == 104
    assert env.goal_state == 62 and env.grid.cells[62] == (7, 9)
    assert int(env.frozen_states.sum()) == 15
    assert env.grid.cells[int(np.flatnonzero(env.frozen_states)[7])] == (3, 6)
    model = env.model()
    assert model.start[62] == 0.0 and np.allclose(model.start[model.start > 0], 1 / 103)
    assert np.flatnonzero(model.terminal).tolist() == [62]


def test_hand_computed_transition_row() -> None:
    # Cell (1, 1) is the top-left corner: up and left bump walls. With slip 1/3 the chosen action
    # keeps 2/3 + 1/12; each of the four actions adds 1/12.
    env = FourRoomsEnv()
    P = env.model().P
    s = env.grid.state_of((1, 1))
    right, down = env.grid.state_of((1, 2)), env.grid.state_of((2, 1))
    row = P[s, 3]
    assert row[right] == pytest.approx(2 / 3 + 1 / 12)
    assert row[s] == pytest.approx(2 / 12)  # up and left stay in place
    assert row[down] == pytest.approx(1 / 12)
    assert row.sum() == pytest.approx(1.0)


def test_frozen_reward_moments() -> None:
    env = FourRoomsEnv(slip_prob=0.0)
    env.reset(seed=0)
    hallway = env.grid.state_of((3, 6))
    rewards = []
    for _ in range(20000):
        env.state = hallway
        _, r, *_ = env.step(2)  # left: (3, 5) is frozen
        rewards.append(r)
    rewards_arr = np.array(rewards)
    # 20000 draws of N(0, 8): the mean's standard error is 0.057, the std's about 0.04.
    assert abs(rewards_arr.mean()) < 0.25
    assert abs(rewards_arr.std() - 8.0) < 0.2
    model = env.model()
    s2 = env.grid.state_of((3, 5))
    assert model.reward_mean[hallway, 2, s2] == 0.0 and model.reward_var[hallway, 2, s2] == 64.0


@pytest.mark.parametrize("noise", ["random_action", "random_neighbour"])
def test_sampled_transitions_match_model(noise: str) -> None:
    env = FourRoomsEnv(noise=noise, slip_prob=0.4 if noise == "random_neighbour" else 1 / 3)
    env.reset(seed=123)
    P = env.model().P
    rng = np.random.default_rng(0)
    pairs = [
        (int(s), int(a))
        for s, a in zip(rng.integers(0, 104, 30), rng.integers(0, 4, 30), strict=True)
        if s != env.goal_state
    ]
    pairs += [(env.grid.state_of((1, 1)), 0), (env.grid.state_of((3, 6)), 3)]
    n = 4000
    p_values = []
    for s, a in pairs:
        counts = np.zeros(104)
        for _ in range(n):
            env.state = s
            s2, *_ = env.step(a)
            counts[s2] += 1
        support = P[s, a] > 0
        assert counts[~support].sum() == 0, f"sampled a transition the model rules out at {s, a}"
        if support.sum() > 1:
            p_values.append(stats.chisquare(counts[support], n * P[s, a, support]).pvalue)
    # Bonferroni over the pairs: a correct sampler fails this with probability < 1e-3.
    assert min(p_values) > 1e-3 / len(p_values)


def test_model_rows_and_rewards() -> None:
    model = tabular_model(gym.make("safeoc/FrozenFourRooms-v0"))
    assert np.allclose(model.P.sum(-1), 1.0)
    r = model.expected_reward()
    env = FourRoomsEnv()
    # From above the goal, "down" reaches it with probability 2/3 + 1/12.
    above = env.grid.state_of((6, 9))
    assert r[above, 1] == pytest.approx(50 * (2 / 3 + 1 / 12))
    assert np.count_nonzero(r > 0) == 4 * 2  # the goal's two free neighbours, every action
    assert model.reward_var.max() == 64.0


def test_toy_text_models() -> None:
    """An episode ends on a transition: the model sends it to a terminal copy of the state."""
    lake = tabular_model(gym.make("FrozenLake-v1"))
    assert lake.P.shape == (21, 4, 21) and lake.terminal.tolist() == [False] * 16 + [True] * 5
    assert sorted(lake.observation[16:].tolist()) == [5, 7, 11, 12, 15]  # holes and the goal
    assert lake.start[0] == 1.0 and lake.notes == ()
    cliff = tabular_model(gym.make("CliffWalking-v1"))
    assert cliff.P.shape == (49, 4, 49) and cliff.reward_mean.min() == -100
    assert cliff.observation[48] == 47 and cliff.terminal.sum() == 1


class TwoRewards(gym.Env):
    """From state 0, reward 0 (p 0.99) or 1e155 (p 0.01) on the way to terminal state 1."""

    observation_space = gym.spaces.Discrete(2)
    action_space = gym.spaces.Discrete(1)

    def __init__(self) -> None:
        self.P = {
            0: {0: [(0.99, 1, 0.0, True), (0.01, 1, 1e155, True)]},
            1: {0: [(1.0, 1, 0.0, True)]},
        }
        self.initial_state_distrib = np.array([1.0, 0.0])


def test_toy_text_reward_moments_of_large_rewards() -> None:
    """Mean and variance of a two-outcome reward by hand; 1e155 squared overflows on its own."""
    model = tabular_model(TwoRewards())
    mean = 0.01 * 1e155
    var = 0.99 * mean**2 + (0.1 * (1e155 - mean)) ** 2
    assert model.reward_mean[0, 0, 2] == pytest.approx(mean, rel=1e-12)  # 2: terminal copy of 1
    assert model.reward_var[0, 0, 2] == pytest.approx(var, rel=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"layout": "www\nw w\nww"}, "not rectangular"),
        ({"layout": "wwww\nw  w\nw   \nwwww"}, "not enclosed"),
        ({"layout": "wwww\nw xw\nwwww"}, "unknown characters ['x']"),
        ({"layout": "wwwww\nw w w\nwwwww", "goal": (1, 1)}, "no reachable goal"),
        ({"layout": ""}, "layout is empty"),
        ({"slip_prob": 1.5}, "slip_prob must be a probability in [0, 1], got 1.5"),
        ({"slip_prob": -0.1}, "got -0.1"),
        ({"frozen_std": -8.0}, "frozen_std must be >= 0, got -8.0"),
        ({"goal": (0, 0)}, "goal (0, 0) is a wall"),
        ({"goal": (20, 3)}, "goal (20, 3) lies outside"),
        ({"goal": "x"}, "goal must be a (row, column) pair"),
        ({"start_cells": [(1, 1), (6, 0)]}, "start_cells (6, 0) is a wall"),
        ({"start_cells": [(7, 9)]}, "contains the goal"),
        ({"start_cells": []}, "must not be empty"),
        ({"noise": "wind"}, "noise must be 'random_action' or 'random_neighbour', got 'wind'"),
        ({"render_mode": "human"}, "render_mode must be one of"),
    ],
)
def test_invalid_arguments(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError) as info:
        FourRoomsEnv(**kwargs)
    assert message in str(info.value)


def test_default_layout_constant_unchanged() -> None:
    assert FROZEN_FOUR_ROOMS_LAYOUT.count("f") == 15
    assert FROZEN_FOUR_ROOMS_LAYOUT.count(" ") == 89
