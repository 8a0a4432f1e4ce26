"""Drawing the four-rooms grid (the paper's Fig. 1)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import ListedColormap

from safeoc.envs.fourrooms import GridLayout
from safeoc.io import atomic_write

GRID_COLOURS = ListedColormap(["#f5f5f5", "#3c3c3c", "#96c8f0", "#3cb44b"])


def draw_grid(ax: Axes, grid: GridLayout, goal_state: int, letters: bool = True) -> None:
    """Draw walls, free cells, the frozen patch (F) and the goal (G) on ``ax``."""
    codes = np.zeros(grid.shape, dtype=int)
    codes[grid.walls] = 1
    codes[grid.frozen] = 2
    goal = grid.cells[goal_state]
    codes[goal] = 3
    ax.imshow(codes, cmap=GRID_COLOURS, vmin=0, vmax=3, interpolation="nearest")
    if letters:
        rows, cols = np.nonzero(grid.frozen)
        for r, c in zip(rows, cols, strict=True):
            ax.text(c, r, "F", ha="center", va="center", fontsize=8, color="#1f3b73")
        ax.text(
            goal[1],
            goal[0],
            "G",
            ha="center",
            va="center",
            fontsize=10,
            color="white",
            weight="bold",
        )
    ax.set_xticks([])
    ax.set_yticks([])


def save_environment_figure(
    path: str | os.PathLike[str], grid: GridLayout, goal_state: int, title: str | None = None
) -> Path:
    """Write a PNG of the grid with F and G marked (the paper's Fig. 1)."""
    fig, ax = plt.subplots(figsize=(4, 4), dpi=100)
    draw_grid(ax, grid, goal_state)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)
