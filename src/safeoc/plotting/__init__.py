"""Figures: the grid world, learning curves with bands, heat maps, trajectories, sweeps and
Fig. 5. Every figure is written with ``save_png`` (atomically, and closed afterwards)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")


def save_png(fig: Any, path: str | os.PathLike[str]) -> Path:
    """Write the Matplotlib figure ``fig`` to ``path`` as PNG, atomically, then close it."""
    import matplotlib.pyplot as plt

    from safeoc.io import atomic_write

    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)
