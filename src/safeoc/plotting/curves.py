"""Learning curves: mean over trials per episode with +-std bands."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from safeoc.plotting import colour, save_png


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average along the last axis (shorter windows at the start)."""
    if window <= 1:
        return x.astype(float)
    c = np.cumsum(np.asarray(x, dtype=float), axis=-1)
    out = c.copy()
    out[..., window:] = c[..., window:] - c[..., :-window]
    counts = np.minimum(np.arange(1, x.shape[-1] + 1), window)
    return out / counts


def save_learning_curves(
    path: str | os.PathLike[str],
    curves: dict[str, np.ndarray],
    ylabel: str,
    window: int = 20,
    title: str | None = None,
    xlabel: str = "episode",
    runs_label: str = "trials",
) -> Path:
    """Plot, for each algorithm, per-episode values (trials, episodes): mean +- std over trials.

    Each trial's curve is first smoothed by a trailing moving average over ``window`` episodes.
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    # Bands light and outlined, each algorithm's drawn above the previous one's, so that a
    # wide band does not hide a narrow one; the means on top of every band.
    for k, (name, values) in enumerate(curves.items()):
        smooth = moving_average(values, window)
        mean = smooth.mean(axis=0)
        std = smooth.std(axis=0, ddof=1) if len(smooth) > 1 else np.zeros_like(mean)
        episodes = np.arange(1, values.shape[1] + 1)
        shade = colour(name, k)
        ax.fill_between(
            episodes, mean - std, mean + std, color=shade, alpha=0.15, lw=0, zorder=1 + k
        )
        for edge in (mean - std, mean + std):
            ax.plot(episodes, edge, color=shade, lw=0.5, alpha=0.6, zorder=1 + k)
        ax.plot(
            episodes,
            mean,
            color=shade,
            label=f"{name} ({values.shape[0]} {runs_label}; band: +- std)",
            lw=1.3,
            zorder=10 + k,
        )
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(
        title
        or f"{ylabel}: mean +- std over {runs_label}"
        + (f" (moving average of {window})" if window > 1 else ""),
        fontsize=9,
    )
    ax.legend(frameon=False)
    fig.tight_layout()
    return save_png(fig, path)
