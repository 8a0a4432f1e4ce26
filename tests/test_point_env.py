"""The continuous frozen four rooms (`safeoc/PointFourRooms-v0`): its map, dynamics, rewards
and snapshots, each against a case worked by hand or the discrete task."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safeoc  # noqa: F401  (registers the environments)
from safeoc.deep.envstate import can_snapshot, restore, snapshot
from safeoc.envs import POINT_ENV_ID, FourRoomsEnv
from safeoc.envs.point import MAX_SPEED, PointFourRoomsEnv


def placed(env: PointFourRoomsEnv, row: float, col: float, v: tuple = (0.0, 0.0)) -> None:
    env.reset(seed=0)
    env.state = np.array([row, col, *v], dtype=np.float64)


def test_gymnasiums_checker_passes_and_the_map_is_the_discrete_tasks() -> None:
    env = gym.make(POINT_ENV_ID)
    check_env(env.unwrapped)
    assert env.spec is not None and env.spec.max_episode_steps == 1000
    grid, discrete = env.unwrapped.grid, FourRoomsEnv().grid
    assert np.array_equal(grid.walls, discrete.walls) and np.array_equal(
        grid.frozen, discrete.frozen
    )
    assert env.unwrapped.goal_cell == discrete.cells[FourRoomsEnv().goal_state]
    assert len(env.unwrapped.start_cells) == 103 and grid.frozen.sum() == 15


def test_one_step_of_the_dynamics_by_hand() -> None:
    # From rest at (9.5, 2.5), no noise, force (1, -0.5): v = 0.25 (1, -0.5), p = (9.75, 2.375);
    # the same force again: v = 0.5 v + 0.25 a = (0.375, -0.1875).
    env = PointFourRoomsEnv(noise_std=0.0)
    placed(env, 9.5, 2.5)
    obs, reward, term, trunc, _ = env.step(np.array([1.0, -0.5]))
    assert np.allclose(env.state, [9.75, 2.375, 0.25, -0.125]) and reward == 0.0
    assert np.allclose(obs, [9.75 / 13, 2.375 / 13, 0.5, -0.25]) and not (term or trunc)
    env.step(np.array([1.0, -0.5]))
    assert np.allclose(env.state[2:], [0.375, -0.1875])
    env.step(np.array([5.0, 0.0]))  # clipped to 1; the speed to MAX_SPEED
    assert env.state[2] == pytest.approx(min(0.5 * 0.375 + 0.25, MAX_SPEED))


def test_walls_are_hard_boundaries() -> None:
    # Pushing north from (1.2, 3.5) at full speed: the wall of row 0 stops the robot inside
    # its cell with no northward speed; the other axis moves on.
    env = PointFourRoomsEnv(noise_std=0.0)
    placed(env, 1.2, 3.5, (-0.5, 0.2))
    env.step(np.array([-1.0, 0.0]))
    assert 1.0 <= env.state[0] < 1.2 and env.state[2] == 0.0
    assert env.state[1] == pytest.approx(3.5 + 0.5 * 0.2)
    # A long random walk never puts the robot in a wall cell.
    env = PointFourRoomsEnv(noise_std=0.2)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20_000):
        _, _, term, _, _ = env.step(rng.uniform(-1, 1, 2))
        assert not env.grid.walls[env.cell_of(env.state[:2])]
        if term:
            env.reset()


def test_the_frozen_patch_pays_normal_rewards_per_step_and_the_goal_ends_the_episode() -> None:
    # At rest in a frozen cell with no noise the robot stays: 4,000 rewards of N(0, 8^2), mean
    # within 4 standard errors (0.51) and variance within 4 of its (5.7).
    env = PointFourRoomsEnv(noise_std=0.0)
    placed(env, 2.5, 4.5)
    assert env.grid.frozen[2, 4]
    rewards = np.array([env.step(np.zeros(2))[1] for _ in range(4000)])
    assert abs(rewards.mean()) < 4 * 8 / np.sqrt(4000)
    assert abs(rewards.var(ddof=1) - 64) < 4 * 64 * np.sqrt(2 / 3999)
    placed(env, 9.5, 2.5)
    assert env.step(np.zeros(2))[1] == 0.0  # a free cell
    placed(env, 6.9, 9.5, (0.5, 0.0))  # just north of the goal (7, 9), moving south
    _, reward, term, _, info = env.step(np.ones(2) * [1.0, 0.0])
    assert reward == 50.0 and term and info["cell"] == (7, 9)


def test_a_snapshot_restores_an_episode_exactly() -> None:
    env = gym.make(POINT_ENV_ID)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(40):
        env.step(rng.uniform(-1, 1, 2))
    assert can_snapshot(env)
    snap = snapshot(env)
    actions = rng.uniform(-1, 1, (200, 2))
    first = [env.step(a)[:3] for a in actions]
    assert restore(env, snap) is None
    again = [env.step(a)[:3] for a in actions]
    for (o1, r1, t1), (o2, r2, t2) in zip(first, again, strict=True):
        assert np.array_equal(o1, o2) and r1 == r2 and t1 == t2


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"noise_std": -1.0}, "noise_std"), ({"damping": 1.0}, "damping"), ({"gain": 0.0}, "gain")],
)
def test_bad_settings_are_refused_by_name(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PointFourRoomsEnv(**kwargs)
