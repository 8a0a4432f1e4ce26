"""The continuous frozen four rooms: a point robot on the paper's map (docs/environment.md).

The same 13 x 13 map as ``safeoc/FrozenFourRooms-v0`` (walls, hallways, the goal in the east
hallway, the 15 frozen cells), each cell a unit square; the robot is a point with a position
(row, column) and a velocity, pushed by a clipped force.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from safeoc.envs.fourrooms import (
    CELL_COLOURS,
    DEFAULT_GOAL,
    FROZEN_FOUR_ROOMS_LAYOUT,
    parse_layout,
)

MAX_SPEED = 0.5
"""The largest speed of the robot along each axis, in cells per step (below 1, so that a step
crosses at most one cell boundary per axis and no wall can be passed through)."""


class PointFourRoomsEnv(gym.Env[np.ndarray, np.ndarray]):
    """A point robot in the frozen four rooms.

    State: position p = (row, column) in cells and velocity v, ``self.state = [p, v]``
    (float64). Action: a force a in [-1, 1]^2 (clipped). Each step:

        v' = clip(damping v + gain a + noise_std xi, -MAX_SPEED, MAX_SPEED),  xi ~ N(0, I)
        p' = p + v', one axis after the other; a move along an axis that would end in a wall
             cell stops at the boundary of the current cell, and that velocity component is 0.

    Rewards on arrival in the cell of p': ``goal_reward`` (50) in the goal cell, which ends the
    episode; Normal(``frozen_mean``, ``frozen_std``^2) in a frozen cell, for every step spent
    there (the discrete task's patch, per step); ``step_reward`` (0) elsewhere. A start is the
    centre of a free cell other than the goal, drawn uniformly, moved by U(-0.25, 0.25) on each
    axis, at rest. Observation: (row / 13, column / 13, v_row / MAX_SPEED, v_col / MAX_SPEED),
    float32. Registered with 1,000 steps per episode (twice the discrete task's 500, as the
    robot moves at most half a cell per step). ``self.state`` is the whole state, so a
    snapshot of it and of the generator restores an episode exactly
    (``deep/envstate.py``).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        goal_reward: float = 50.0,
        step_reward: float = 0.0,
        frozen_mean: float = 0.0,
        frozen_std: float = 8.0,
        damping: float = 0.5,
        gain: float = 0.25,
        noise_std: float = 0.02,
        render_mode: str | None = None,
    ) -> None:
        for name, value in (("frozen_std", frozen_std), ("noise_std", noise_std)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        if not 0 <= damping < 1:
            raise ValueError(f"damping must be in [0, 1), got {damping!r}")
        if not gain > 0:
            raise ValueError(f"gain must be > 0, got {gain!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.grid = parse_layout(FROZEN_FOUR_ROOMS_LAYOUT)
        self.goal_cell = DEFAULT_GOAL
        self.goal_state = self.grid.state_of(DEFAULT_GOAL)
        self.goal_reward, self.step_reward = float(goal_reward), float(step_reward)
        self.frozen_mean, self.frozen_std = float(frozen_mean), float(frozen_std)
        self.damping, self.gain, self.noise_std = float(damping), float(gain), float(noise_std)
        self.render_mode = render_mode
        self.start_cells = [c for c in self.grid.cells if c != self.goal_cell]
        h, w = self.grid.shape
        self.scale = np.array([h, w, MAX_SPEED, MAX_SPEED])
        self.observation_space = spaces.Box(
            np.array([0, 0, -1, -1], np.float32), np.array([1, 1, 1, 1], np.float32)
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        centre = np.array(self.start_cells[0], float) + 0.5
        self.state: np.ndarray = np.concatenate([centre, np.zeros(2)])

    def cell_of(self, position: np.ndarray) -> tuple[int, int]:
        return int(np.floor(position[0])), int(np.floor(position[1]))

    def observation(self) -> np.ndarray:
        return (self.state / self.scale).astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        cell = self.start_cells[int(self.np_random.integers(len(self.start_cells)))]
        position = np.array(cell, float) + 0.5 + self.np_random.uniform(-0.25, 0.25, 2)
        self.state = np.concatenate([position, np.zeros(2)])
        return self.observation(), self.info()

    def info(self) -> dict[str, Any]:
        cell = self.cell_of(self.state[:2])
        return {"cell": cell, "frozen": bool(self.grid.frozen[cell])}

    def moved(self, position: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p + v, one axis after the other, stopped at the boundary of a wall cell."""
        p, v = position.copy(), velocity.copy()
        for axis in (0, 1):
            target = p.copy()
            target[axis] += v[axis]
            if self.grid.walls[self.cell_of(target)]:
                edge = np.floor(p[axis]) + (1.0 if v[axis] > 0 else 0.0)
                p[axis] = np.nextafter(edge, np.floor(p[axis]) + 0.5)
                v[axis] = 0.0
            else:
                p = target
        return p, v

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        noise = self.noise_std * self.np_random.standard_normal(2)
        v = np.clip(self.damping * self.state[2:] + self.gain * a + noise, -MAX_SPEED, MAX_SPEED)
        p, v = self.moved(self.state[:2], v)
        self.state = np.concatenate([p, v])
        cell = self.cell_of(p)
        if cell == self.goal_cell:
            return self.observation(), self.goal_reward, True, False, self.info()
        reward = self.step_reward
        if self.grid.frozen[cell]:
            reward = self.frozen_mean + self.frozen_std * float(self.np_random.standard_normal())
        return self.observation(), float(reward), False, False, self.info()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        px = 16
        img = np.empty((*self.grid.shape, 3), dtype=np.uint8)
        img[:] = CELL_COLOURS["free"]
        img[self.grid.frozen] = CELL_COLOURS["frozen"]
        img[self.grid.walls] = CELL_COLOURS["wall"]
        img[self.goal_cell] = CELL_COLOURS["goal"]
        img = np.repeat(np.repeat(img, px, axis=0), px, axis=1)
        r, c = (self.state[:2] * px).astype(int)
        img[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3] = CELL_COLOURS["agent"]
        return img
