"""Figures: the grid world, learning curves with bands, heat maps, trajectories, sweeps and
Fig. 5. Every figure is written with ``save_png`` (atomically, and closed afterwards)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

# Every figure draws an arm or an algorithm in the same colour (``colour``).
COLOURS = {
    "option-critic": "black",
    "Safe OC": "tab:red",
    "PPO": "tab:green",
    "PPOC": "black",
    "Safe-PPOC": "tab:red",
    "Safe-PPOC (td)": "tab:blue",
    "Safe-PPOC (deviation)": "tab:orange",
}
SPARE = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


def colour(name: str, k: int = 0) -> str:
    """An arm's or algorithm's colour: its own, else a spare one by its position ``k``."""
    return COLOURS.get(name, SPARE[k % len(SPARE)])


def save_png(fig: Any, path: str | os.PathLike[str]) -> Path:
    """Write the Matplotlib figure ``fig`` to ``path`` as PNG, atomically, then close it."""
    import matplotlib.pyplot as plt

    from safeoc.io import atomic_write

    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)
