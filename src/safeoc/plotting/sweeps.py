"""Figures of a sweep: learning curves per setting with bootstrap bands, and risk against
return per setting."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import matplotlib.pyplot as plt
import numpy as np

from safeoc.plotting import save_png


class Band(NamedTuple):
    """One setting's curve: x, the mean over seeds and its 95% interval, the seed count."""

    x: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seeds: int


class Point(NamedTuple):
    """One setting's mean (x, y) over seeds and the sample std of each."""

    x: float
    y: float
    x_std: float
    y_std: float


def save_sweep_curves(
    path: str | os.PathLike[str], bands: dict[str, Band], xlabel: str, title: str
) -> Path:
    """Each setting's mean curve over seeds, its 95% bootstrap band shaded."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for label, band in bands.items():
        (line,) = ax.plot(band.x, band.mean, lw=1.2, label=f"{label} ({band.seeds} seeds)")
        ax.fill_between(band.x, band.low, band.high, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("return")
    ax.set_title(title, fontsize=9)
    ax.legend(frameon=False, fontsize=7)
    fig.tight_layout()
    return save_png(fig, path)


def save_risk_return(path: str | os.PathLike[str], points: dict[str, Point]) -> Path:
    """Exact mean return against exact variance of return, one labelled point per setting with
    +- std error bars over seeds."""
    fig, ax = plt.subplots(figsize=(5.2, 4.0), dpi=100)
    for label, p in points.items():
        ax.errorbar(p.x, p.y, xerr=p.x_std, yerr=p.y_std, fmt="o", capsize=3)
        ax.annotate(label, (p.x, p.y), textcoords="offset points", xytext=(5, 5), fontsize=7)
    ax.set_xlabel("variance of return (exact, mean over start states)")
    ax.set_ylabel("mean return (exact, mean over start states)")
    ax.set_title("risk against return (mean +- std over seeds)", fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)
