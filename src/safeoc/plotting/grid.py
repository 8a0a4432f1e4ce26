"""Drawing the four-rooms grid (the paper's Fig. 1)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib.image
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


def draw_value_map(
    ax: Axes,
    grid: GridLayout,
    values: np.ndarray,
    vmin: float,
    vmax: float,
    cmap: str = "Reds",
    title: str | None = None,
) -> matplotlib.image.AxesImage:
    """Heat map of one value per free cell (``values[s]``, NaN drawn blank); walls in grey."""
    image = np.full(grid.shape, np.nan)
    for s, cell in enumerate(grid.cells):
        image[cell] = values[s]
    ax.imshow(np.where(grid.walls, 1.0, np.nan), cmap=ListedColormap(["#3c3c3c"]), vmin=0, vmax=1)
    shown = ax.imshow(image, cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    return shown


def save_value_maps(
    path: str | os.PathLike[str],
    grid: GridLayout,
    maps: dict[str, np.ndarray],
    label: str,
    goal_state: int | None = None,
    ncols: int | None = None,
) -> Path:
    """Heat maps on one shared colour scale, one panel per entry of ``maps``, ``ncols`` a row."""
    finite = np.concatenate([m[np.isfinite(m)] for m in maps.values()])
    vmin, vmax = 0.0, float(finite.max()) if finite.size else 1.0
    cols = ncols or len(maps)
    rows = -(-len(maps) // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.6 * cols + 0.8, 3.6 * rows), dpi=100, squeeze=False
    )
    for ax in axes.ravel()[len(maps) :]:
        ax.set_visible(False)
    shown = None
    for ax, (title, values) in zip(axes.ravel(), maps.items(), strict=False):
        shown = draw_value_map(ax, grid, values, vmin, vmax, title=title)
        if goal_state is not None:
            r, c = grid.cells[goal_state]
            ax.text(c, r, "G", ha="center", va="center", fontsize=8, weight="bold")
    fig.colorbar(shown, ax=axes.ravel().tolist(), label=label, shrink=0.85)
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)


def save_trajectories(
    path: str | os.PathLike[str],
    grid: GridLayout,
    goal_state: int,
    panels: dict[str, list[tuple[np.ndarray, np.ndarray]]],
    n_options: int,
) -> Path:
    """One panel per algorithm: sampled trajectories on the grid, each move coloured by the
    option in control (``panels[name]`` lists (states, options) pairs)."""
    colours = plt.get_cmap("tab10")
    fig, axes = plt.subplots(
        1,
        len(panels),
        figsize=(4.2 * len(panels), 4.6),
        dpi=100,
        squeeze=False,
        layout="constrained",
    )
    fig.get_layout_engine().set(h_pad=0.12)
    rng = np.random.default_rng(0)
    for ax, (title, trajectories) in zip(axes[0], panels.items(), strict=True):
        draw_grid(ax, grid, goal_state, letters=True)
        for k, (states, options) in enumerate(trajectories):
            cells = np.array([grid.cells[s] for s in states], dtype=float)
            cells += rng.uniform(-0.12, 0.12, size=(1, 2)) * (k > 0)  # separate overlapping runs
            for t, w in enumerate(options):
                (r0, c0), (r1, c1) = cells[t], cells[t + 1]
                ax.plot([c0, c1], [r0, r1], color=colours(int(w) % 10), lw=1.6, alpha=0.85)
            ax.plot(cells[0, 1], cells[0, 0], "o", color="black", ms=5)
        ax.set_title(title, fontsize=9)
    handles = [
        plt.Line2D([], [], color=colours(w % 10), lw=2, label=f"option {w}")
        for w in range(n_options)
    ]
    fig.legend(
        handles=handles, loc="outside lower center", ncol=n_options, frameon=False, fontsize=8
    )
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)
