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
from safeoc.plotting import save_png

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
        label_cells(ax, grid, goal_state)
    ax.set_xticks([])
    ax.set_yticks([])


def label_cells(
    ax: Axes,
    grid: GridLayout,
    goal_state: int,
    size: float = 8,
    goal_size: float = 10,
    zorder: float = 3,
) -> None:
    """Write F on the frozen cells and G on the goal (``zorder`` above what is drawn below)."""
    rows, cols = np.nonzero(grid.frozen)
    for r, c in zip(rows, cols, strict=True):
        ax.text(c, r, "F", ha="center", va="center", fontsize=size, color="#1f3b73", zorder=zorder)
    goal = grid.cells[goal_state]
    ax.text(
        goal[1],
        goal[0],
        "G",
        ha="center",
        va="center",
        fontsize=goal_size,
        color="white",
        weight="bold",
        zorder=zorder,
    )


def save_environment_figure(
    path: str | os.PathLike[str], grid: GridLayout, goal_state: int, title: str | None = None
) -> Path:
    """Write a PNG of the grid with F and G marked (the paper's Fig. 1)."""
    fig, ax = plt.subplots(figsize=(4, 4), dpi=100)
    draw_grid(ax, grid, goal_state)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_png(fig, path)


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


def colour_scale(values: list[np.ndarray]) -> tuple[float, float, str]:
    """The colour range and map of heat maps of ``values`` (NaN ignored): [0, max] in reds
    where no value is negative (max 1 where none is positive), else [-m, m] with m the largest
    |value|, blue below zero and red above."""
    finite = np.concatenate([np.ravel(v)[np.isfinite(np.ravel(v))] for v in values])
    if finite.size and finite.min() < 0:
        m = float(np.abs(finite).max())
        return -m, m, "RdBu_r"
    return 0.0, (float(finite.max()) if finite.size and finite.max() > 0 else 1.0), "Reds"


def save_value_maps(
    path: str | os.PathLike[str],
    grid: GridLayout,
    maps: dict[str, np.ndarray],
    label: str,
    goal_state: int | None = None,
    ncols: int | None = None,
    shared_scale: bool = True,
) -> Path:
    """Heat maps, one panel per entry of ``maps``, ``ncols`` a row: on one colour scale, or
    (``shared_scale=False``) on one scale per column with a colour bar under each column, so
    that a column of small values shows its own structure."""
    cols = ncols or len(maps)
    rows = -(-len(maps) // cols)
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(3.3 * cols, 3.3 * rows + 0.9),
        dpi=100,
        squeeze=False,
        layout="constrained",
    )
    for ax in axes.ravel()[len(maps) :]:
        ax.set_visible(False)
    entries = list(maps.items())

    column_of = [i % cols for i in range(len(entries))]
    if shared_scale:
        scale = [colour_scale([v for _, v in entries])] * cols
    else:
        scale = [
            colour_scale([v for (_, v), c in zip(entries, column_of, strict=True) if c == k])
            for k in range(cols)
        ]
    shown: dict[int, matplotlib.image.AxesImage] = {}
    for i, (ax, (title, values)) in enumerate(zip(axes.ravel(), entries, strict=False)):
        vmin, vmax, cmap = scale[column_of[i]]
        shown[column_of[i]] = draw_value_map(ax, grid, values, vmin, vmax, cmap, title=title)
        if goal_state is not None:
            r, c = grid.cells[goal_state]
            ax.text(c, r, "G", ha="center", va="center", fontsize=8, weight="bold")
    if shared_scale:
        fig.colorbar(shown[0], ax=axes.ravel().tolist(), label=label, shrink=0.85)
    else:
        for k, image in shown.items():
            fig.colorbar(image, ax=axes[:, k].tolist(), location="bottom", shrink=0.9)
        fig.suptitle(f"{label}; one colour scale per column", fontsize=9)
    return save_png(fig, path)


def save_trajectories(
    path: str | os.PathLike[str],
    grid: GridLayout,
    goal_state: int,
    panels: dict[str, list[tuple[np.ndarray, np.ndarray]]],
    n_options: int,
) -> Path:
    """One row per algorithm, one panel per sampled trajectory (``panels[name]`` lists
    (states, options) pairs): each move coloured by the option in control, the start marked,
    and the panel's title saying whether and when the goal was reached."""
    colours = plt.get_cmap("tab10")
    cols = max(len(t) for t in panels.values())
    fig, axes = plt.subplots(
        len(panels),
        cols,
        figsize=(3.0 * cols, 3.2 * len(panels) + 0.4),
        dpi=100,
        squeeze=False,
        layout="constrained",
    )
    for row, (name, trajectories) in zip(axes, panels.items(), strict=True):
        for ax in row[len(trajectories) :]:
            ax.set_visible(False)
        for k, (ax, (states, options)) in enumerate(zip(row, trajectories, strict=False)):
            draw_grid(ax, grid, goal_state, letters=False)
            cells = np.array([grid.cells[s] for s in states], dtype=float)
            for t, w in enumerate(options):
                (r0, c0), (r1, c1) = cells[t], cells[t + 1]
                ax.plot([c0, c1], [r0, r1], color=colours(int(w) % 10), lw=1.4, alpha=0.75)
            ax.plot(cells[0, 1], cells[0, 0], "o", color="black", ms=6, zorder=4)
            label_cells(ax, grid, goal_state, size=6, goal_size=9, zorder=5)  # above the lines
            moves = len(options)
            outcome = (
                f"reached G in {moves} steps"
                if states[-1] == goal_state
                else f"G not reached in {moves} steps"
            )
            ax.set_title(f"{name}, run {k + 1}:\n{outcome}", fontsize=8)
    handles = [
        plt.Line2D([], [], color=colours(w % 10), lw=2, label=f"option {w}")
        for w in range(n_options)
    ]
    handles.append(plt.Line2D([], [], color="black", marker="o", ls="", ms=6, label="start"))
    fig.legend(
        handles=handles, loc="outside lower center", ncol=n_options + 1, frameon=False, fontsize=8
    )
    return save_png(fig, path)


def save_point_paths(
    path: str | os.PathLike[str],
    grid: GridLayout,
    goal_state: int,
    panels: dict[str, list[tuple[np.ndarray, np.ndarray | None]]],
    n_options: int = 0,
) -> Path:
    """Paths of the continuous four rooms' robot on the map, one panel per entry of ``panels``
    (a title and its (positions, options) pairs): positions (T + 1, 2) as (row, column) in cells,
    cell (r, c) spanning [r, r + 1) x [c, c + 1); each step coloured by its option (options
    (T,)), or each path by its own colour where options is None; a dot at each start."""
    colours = plt.get_cmap("tab10")
    fig, axes = plt.subplots(
        1, len(panels), figsize=(3.6 * len(panels), 4.0), dpi=110, squeeze=False
    )
    for ax, (title, paths) in zip(axes[0], panels.items(), strict=True):
        draw_grid(ax, grid, goal_state, letters=False)
        for k, (p, options) in enumerate(paths):
            x, y = p[:, 1] - 0.5, p[:, 0] - 0.5
            if options is None:
                ax.plot(x, y, color=colours(k % 10), lw=1.2)
            else:
                for t, w in enumerate(options):
                    if w >= 0:
                        ax.plot(x[t : t + 2], y[t : t + 2], color=colours(int(w) % 10), lw=1.2)
            ax.plot(x[0], y[0], "o", color="black", ms=4, zorder=4)
        label_cells(ax, grid, goal_state, size=6, goal_size=9, zorder=5)
        ax.set_title(title, fontsize=9)
    if n_options:
        handles = [
            plt.Line2D([], [], color=colours(w % 10), lw=2, label=f"option {w}")
            for w in range(n_options)
        ]
        fig.legend(handles=handles, loc="lower center", ncol=n_options, frameon=False, fontsize=8)
    fig.tight_layout(rect=(0, 0.06 if n_options else 0, 1, 1))
    return save_png(fig, path)
