"""The frozen four-rooms grid world of the paper (Section 4, Fig. 1) with its exact model."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from safeoc.envs.model import TabularModel

FROZEN_FOUR_ROOMS_LAYOUT = """\
wwwwwwwwwwwww
w     w     w
w   ffwff   w
w  fffffff  w
w   ffwff   w
w     w     w
ww wwww     w
w     www www
w     w     w
w     w     w
w           w
w     w     w
wwwwwwwwwwwww
"""
"""13x13 layout: ``w`` wall, ``f`` frozen free cell, blank free cell (104 free, 15 frozen)."""

FOUR_ROOMS_LAYOUT = FROZEN_FOUR_ROOMS_LAYOUT.replace("f", " ")
"""The classic four rooms of the option-critic paper: the same grid without the frozen patch."""

DEFAULT_GOAL = (7, 9)
"""Grid cell (row, column) of the goal: the east hallway, free-cell index 62."""

ACTION_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))
"""Row/column offsets of actions 0..3: up, down, left, right."""

NoiseRule = Literal["random_action", "random_neighbour"]
Cell = tuple[int, int]


@dataclass(frozen=True)
class GridLayout:
    """A parsed layout: wall and frozen masks, and the free cells in row-major order."""

    walls: np.ndarray
    frozen: np.ndarray
    cells: tuple[Cell, ...]

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.walls.shape[0]), int(self.walls.shape[1]))

    def state_of(self, cell: Cell) -> int:
        """Index of a free cell among the free cells (row-major)."""
        return self.cells.index(cell)


def parse_layout(layout: str) -> GridLayout:
    """Parse a layout string (``w`` wall, ``f`` frozen, blank free), validating its shape.

    Raises:
        ValueError: if the layout is empty, not rectangular, has an unknown character or is not
            enclosed by walls.
    """
    if not isinstance(layout, str):
        raise ValueError(f"layout must be a string, got {type(layout).__name__}")
    rows = [line for line in layout.split("\n") if line.strip() != ""]
    if not rows:
        raise ValueError("layout is empty")
    widths = {len(row) for row in rows}
    if len(widths) != 1:
        raise ValueError(f"layout is not rectangular: row widths {sorted(widths)}")
    unknown = sorted({ch for row in rows for ch in row} - {"w", "f", " "})
    if unknown:
        raise ValueError(f"layout has unknown characters {unknown} (allowed: 'w', 'f', ' ')")
    grid = np.array([list(row) for row in rows])
    walls = grid == "w"
    border = np.concatenate([walls[0], walls[-1], walls[:, 0], walls[:, -1]])
    if not border.all():
        raise ValueError("layout is not enclosed by walls: every border cell must be 'w'")
    cells = tuple((int(r), int(c)) for r, c in zip(*np.nonzero(~walls), strict=True))
    return GridLayout(walls=walls, frozen=grid == "f", cells=cells)


def intended_next_state(grid: GridLayout) -> np.ndarray:
    """``next[s, a]``: the free cell reached by moving in direction a; a wall leaves s in place."""
    nxt = np.empty((len(grid.cells), len(ACTION_MOVES)), dtype=np.int64)
    for s, (r, c) in enumerate(grid.cells):
        for a, (dr, dc) in enumerate(ACTION_MOVES):
            target = (r + dr, c + dc)
            nxt[s, a] = s if grid.walls[target] else grid.state_of(target)
    return nxt


def reachable_states(next_state: np.ndarray, start: int) -> set[int]:
    """States reachable from ``start`` by moves (breadth-first search)."""
    seen, queue = {start}, deque([start])
    while queue:
        s = queue.popleft()
        for s2 in next_state[s]:
            if int(s2) not in seen:
                seen.add(int(s2))
                queue.append(int(s2))
    return seen


def _check_cell(name: str, cell: Any, grid: GridLayout) -> Cell:
    if (
        not isinstance(cell, Sequence)
        or len(cell) != 2
        or not all(isinstance(x, (int, np.integer)) for x in cell)
    ):
        raise ValueError(f"{name} must be a (row, column) pair of ints, got {cell!r}")
    r, c = int(cell[0]), int(cell[1])
    h, w = grid.shape
    if not (0 <= r < h and 0 <= c < w):
        raise ValueError(f"{name} {cell!r} lies outside the {h}x{w} grid")
    if grid.walls[r, c]:
        raise ValueError(f"{name} {cell!r} is a wall")
    return (r, c)


def _check_probability(name: str, value: float) -> float:
    if not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return float(value)


class FourRoomsEnv(gym.Env[np.int64, np.int64]):
    """Four rooms with a frozen patch of random reward in the top hallway.

    ## Description
    A 13x13 grid of four rooms joined by four hallways (the option-critic paper's layout). The
    frozen patch F (15 cells around the top hallway) pays a random reward ~ Normal(mean, std) on
    every arrival; the goal G (east hallway) pays ``goal_reward`` and ends the episode.

    ## Spaces
    Observation: ``Discrete(104)``, the index of the agent's free cell in row-major order.
    Action: ``Discrete(4)``: 0 up, 1 down, 2 left, 3 right.

    ## Rewards
    On arrival in s': ``goal_reward`` if s' is the goal, Normal(``frozen_mean``, ``frozen_std``)
    if s' is frozen (staying in a frozen cell by bumping a wall counts as arriving), else
    ``step_reward``.

    ## Transition noise
    ``noise="random_action"`` (default): with probability ``slip_prob`` the chosen action is
    replaced by a uniformly random one (possibly the same). ``noise="random_neighbour"``: with
    probability ``slip_prob`` the agent moves to a uniformly random free neighbour instead. Moving
    into a wall leaves the agent in place.

    ## Episode end
    Terminated on arrival at the goal; truncated by the time limit of the registration
    (500 steps; ``gymnasium.make(id, max_episode_steps=N)`` changes it).

    ## Arguments
    ``layout``, ``goal`` (row, column), ``goal_reward``, ``step_reward``, ``frozen_mean``,
    ``frozen_std``, ``slip_prob``, ``noise``, ``start_cells`` (None: uniform over non-goal cells),
    ``render_mode`` (``"ansi"`` or ``"rgb_array"``).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["ansi", "rgb_array"], "render_fps": 8}

    def __init__(
        self,
        layout: str = FROZEN_FOUR_ROOMS_LAYOUT,
        goal: Cell = DEFAULT_GOAL,
        goal_reward: float = 50.0,
        step_reward: float = 0.0,
        frozen_mean: float = 0.0,
        frozen_std: float = 8.0,
        slip_prob: float = 1.0 / 3.0,
        noise: NoiseRule = "random_action",
        start_cells: Sequence[Cell] | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.grid = parse_layout(layout)
        goal = _check_cell("goal", goal, self.grid)
        if float(frozen_std) < 0.0:
            raise ValueError(f"frozen_std must be >= 0, got {frozen_std!r}")
        self.slip_prob = _check_probability("slip_prob", slip_prob)
        if noise not in ("random_action", "random_neighbour"):
            raise ValueError(f"noise must be 'random_action' or 'random_neighbour', got {noise!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.noise: NoiseRule = noise
        self.goal_reward, self.step_reward = float(goal_reward), float(step_reward)
        self.frozen_mean, self.frozen_std = float(frozen_mean), float(frozen_std)
        self.render_mode = render_mode

        self.goal_state = self.grid.state_of(goal)
        self.next_state = intended_next_state(self.grid)
        self.frozen_states = np.array([bool(self.grid.frozen[c]) for c in self.grid.cells])
        self.neighbours = [
            sorted({int(s2) for s2 in moves} - {s}) for s, moves in enumerate(self.next_state)
        ]
        if start_cells is None:
            starts = [s for s in range(len(self.grid.cells)) if s != self.goal_state]
        else:
            if len(start_cells) == 0:
                raise ValueError("start_cells must not be empty")
            starts = [
                self.grid.state_of(_check_cell("start_cells", c, self.grid)) for c in start_cells
            ]
            if self.goal_state in starts:
                raise ValueError(f"start_cells contains the goal {goal!r}")
        self.start_states = np.array(sorted(set(starts)), dtype=np.int64)
        for s in self.start_states:
            if self.goal_state not in reachable_states(self.next_state, int(s)):
                raise ValueError(
                    f"layout has no reachable goal: goal {goal!r} cannot be reached from "
                    f"cell {self.grid.cells[int(s)]}"
                )

        self.observation_space = spaces.Discrete(len(self.grid.cells))
        self.action_space = spaces.Discrete(len(ACTION_MOVES))
        self.state = int(self.start_states[0])

    # -- the exact model -------------------------------------------------------------------

    def model(self) -> TabularModel:
        """The exact model: ``P[s,a,s']``, reward mean/variance per transition, terminal, start.

        The goal is absorbing with zero reward (an episode ends on arrival there).
        """
        n_s, n_a = self.observation_space.n, self.action_space.n
        P = np.zeros((n_s, n_a, n_s))
        for s in range(n_s):
            for a in range(n_a):
                P[s, a] = self._next_state_distribution(s, a)
        P[self.goal_state] = 0.0
        P[self.goal_state, :, self.goal_state] = 1.0
        arrival_mean = np.where(self.frozen_states, self.frozen_mean, self.step_reward)
        arrival_mean[self.goal_state] = self.goal_reward
        arrival_var = np.where(self.frozen_states, self.frozen_std**2, 0.0)
        arrival_var[self.goal_state] = 0.0
        reward_mean = np.broadcast_to(arrival_mean, P.shape).copy()
        reward_var = np.broadcast_to(arrival_var, P.shape).copy()
        reward_mean[self.goal_state] = 0.0
        reward_var[self.goal_state] = 0.0
        terminal = np.zeros(n_s, dtype=bool)
        terminal[self.goal_state] = True
        start = np.zeros(n_s)
        start[self.start_states] = 1.0 / len(self.start_states)
        return TabularModel(
            P=P, reward_mean=reward_mean, reward_var=reward_var, terminal=terminal, start=start
        )

    def _next_state_distribution(self, s: int, a: int) -> np.ndarray:
        dist = np.zeros(self.observation_space.n)
        p = self.slip_prob
        dist[self.next_state[s, a]] += 1.0 - p
        if self.noise == "random_action":
            for b in range(self.action_space.n):
                dist[self.next_state[s, b]] += p / self.action_space.n
        elif self.neighbours[s]:
            for s2 in self.neighbours[s]:
                dist[s2] += p / len(self.neighbours[s])
        else:
            dist[s] += p
        return dist

    # -- the Gymnasium API -----------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.int64, dict[str, Any]]:
        super().reset(seed=seed)
        self.state = int(self.np_random.choice(self.start_states))
        return np.int64(self.state), self._info()

    def step(self, action: Any) -> tuple[np.int64, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be in {self.action_space}, got {action!r}")
        s = self.state
        if self.noise == "random_action":
            if self.np_random.random() < self.slip_prob:
                action = self.np_random.integers(self.action_space.n)
            s2 = int(self.next_state[s, int(action)])
        elif self.np_random.random() < self.slip_prob and self.neighbours[s]:
            s2 = int(self.np_random.choice(self.neighbours[s]))
        else:
            s2 = int(self.next_state[s, int(action)])
        self.state = s2
        terminated = s2 == self.goal_state
        if terminated:
            reward = self.goal_reward
        elif self.frozen_states[s2]:
            reward = float(self.np_random.normal(self.frozen_mean, self.frozen_std))
        else:
            reward = self.step_reward
        return np.int64(s2), reward, terminated, False, self._info()

    def _info(self) -> dict[str, Any]:
        return {"cell": self.grid.cells[self.state], "frozen": bool(self.frozen_states[self.state])}

    # -- rendering -------------------------------------------------------------------------

    def render(self) -> str | np.ndarray | None:
        if self.render_mode == "ansi":
            return render_ansi(self.grid, self.goal_state, self.state)
        if self.render_mode == "rgb_array":
            return render_rgb(self.grid, self.goal_state, self.state)
        return None


def render_ansi(grid: GridLayout, goal_state: int, agent_state: int | None = None) -> str:
    """Text grid: ``#`` wall, ``.`` free, ``F`` frozen, ``G`` goal, ``A`` agent."""
    chars = np.where(grid.walls, "#", np.where(grid.frozen, "F", "."))
    chars[grid.cells[goal_state]] = "G"
    if agent_state is not None:
        chars[grid.cells[agent_state]] = "A"
    return "\n".join("".join(row) for row in chars) + "\n"


CELL_COLOURS = {
    "wall": (60, 60, 60),
    "free": (245, 245, 245),
    "frozen": (150, 200, 240),
    "goal": (60, 180, 75),
    "agent": (220, 40, 40),
}


def render_rgb(
    grid: GridLayout, goal_state: int, agent_state: int | None = None, cell_px: int = 16
) -> np.ndarray:
    """RGB image (H*cell_px, W*cell_px, 3) uint8 of the grid; the agent is a centred square."""
    h, w = grid.shape
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = CELL_COLOURS["free"]
    img[grid.frozen] = CELL_COLOURS["frozen"]
    img[grid.walls] = CELL_COLOURS["wall"]
    img[grid.cells[goal_state]] = CELL_COLOURS["goal"]
    img = np.repeat(np.repeat(img, cell_px, axis=0), cell_px, axis=1)
    if agent_state is not None:
        r, c = grid.cells[agent_state]
        q = cell_px // 4
        img[r * cell_px + q : (r + 1) * cell_px - q, c * cell_px + q : (c + 1) * cell_px - q] = (
            CELL_COLOURS["agent"]
        )
    return img
