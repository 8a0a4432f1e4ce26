"""Figures of the experiments the engine runs (the data: ``experiments.engine.summarise``):
learning curves per task, the psi sweep's risk and return, and each seed's final policy."""

from __future__ import annotations

import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from safeoc.plotting import colour, save_png


def stat(group: dict[str, Any], spec: str) -> Any:
    """A group's statistic named "metric:stat" (e.g. "eval_std:mean")."""
    metric, _, name = spec.partition(":")
    return group[metric][name]


def save_curves(
    path: Path,
    task: str,
    curves: dict[str, dict[str, list[float]]],
    arms: dict[str, dict[str, Any]],
    bars: str | None = None,
    label: Callable[[str], str] = str,
) -> Path:
    """Mean +- std over seeds of each arm's logged return against steps; with ``bars``
    ("metric:stat", named by ``label``), a panel of that statistic per arm beside it."""
    panels = 2 if bars else 1
    fig, axes = plt.subplots(
        1,
        panels,
        figsize=(8.4 if bars else 6.4, 4.0),
        dpi=100,
        squeeze=False,
        gridspec_kw={"width_ratios": [4, 1][:panels]},
    )
    ax = axes[0][0]
    for k, (name, c) in enumerate(curves.items()):
        steps, mean, std = (np.array(c[key]) for key in ("steps", "mean", "std"))
        ax.plot(steps, mean, color=colour(name, k), lw=1.2, label=f"{name} ({len(c['seeds'])})")
        ax.fill_between(steps, mean - std, mean + std, color=colour(name, k), alpha=0.2, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return (mean of the last 100 episodes)")
    ax.set_title(f"{task}: mean +- std over seeds", fontsize=9)
    ax.legend(frameon=False, fontsize=8)
    if bars:
        names = list(arms)
        axes[0][1].bar(
            range(len(names)),
            [stat(arms[n], bars) for n in names],
            color=[colour(n, k) for k, n in enumerate(names)],
        )
        axes[0][1].set_xticks(range(len(names)), names, rotation=45, fontsize=8)
        axes[0][1].set_title(textwrap.fill(label(bars), 24), fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def save_risk_return(
    path: Path,
    sweep: dict[str, dict[str, Any]],
    task: str,
    xs: list[str],
    y: str,
    baseline: str,
    label: Callable[[str], str] = str,
) -> Path:
    """Per swept arm and psi (the ``baseline`` arm as a square): ``y`` against each of ``xs``
    (statistics "metric:stat" of the groups, named by ``label``)."""
    fig, axes = plt.subplots(
        1, len(xs), figsize=(4.2 * len(xs), 3.6), dpi=100, sharey=True, squeeze=False
    )
    for ax, x in zip(axes[0], xs, strict=True):
        for k, (arm, by_psi) in enumerate(sweep.items()):
            psis = sorted(by_psi, key=float)
            if arm == baseline:
                g = by_psi[psis[0]]
                ax.plot(stat(g, x), stat(g, y), "s", color="black", label=f"{arm} (psi {psis[0]})")
                continue
            points = [(stat(by_psi[p], x), stat(by_psi[p], y)) for p in psis]
            ax.plot(*zip(*points, strict=True), "o-", color=colour(arm, k), lw=0.8, label=arm)
            for (xi, yi), p in zip(points, psis, strict=True):
                ax.annotate(p, (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(label(x))
    axes[0][0].set_ylabel(label(y))
    axes[0][0].legend(frameon=False, fontsize=8, title="labels: psi", title_fontsize=8)
    fig.suptitle(f"{task}: the psi sweep", fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def arms_risk_return_figure(tasks: dict[str, dict[str, Any]]) -> Any:
    """One panel per task with finished runs: each seed's final policy as a small point (its
    per-episode return std, its mean return at evaluation) and each arm's means over seeds as
    a large one (``tasks``: task -> arm -> group statistics); returns the figure."""
    shown = {task: arms for task, arms in tasks.items() if arms}
    n = max(len(shown), 1)
    fig, axes = plt.subplots(1, n, figsize=(max(5.2, 3.6 * n), 3.6), dpi=100, squeeze=False)
    for ax, (task, arms) in zip(axes[0], shown.items(), strict=False):
        for k, (name, g) in enumerate(arms.items()):
            x, y = np.array(g["eval_std"]["per_seed"]), np.array(g["eval_mean"]["per_seed"])
            ax.plot(x, y, "o", color=colour(name, k), ms=4, alpha=0.45, label="_seeds")
            ax.plot(
                g["eval_std"]["mean"],
                g["eval_mean"]["mean"],
                "D",
                color=colour(name, k),
                ms=8,
                mec="white",
                label=name,
            )
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("per-episode return std")
    axes[0][0].set_ylabel("mean return at evaluation")
    if shown:
        axes[0][0].legend(frameon=False, fontsize=8)
    fig.suptitle("final policies: each seed (small), each arm's means (large)", fontsize=9)
    fig.tight_layout()
    return fig


def save_arms_risk_return(path: Path, tasks: dict[str, dict[str, Any]]) -> Path:
    """``arms_risk_return_figure`` written to ``path``."""
    return save_png(arms_risk_return_figure(tasks), path)


def save_performance_profiles(
    path: Path,
    panels: dict[str, tuple[str, np.ndarray, dict[str, tuple[np.ndarray, ...]]]],
    reference: str,
    label: Callable[[str], str] = str,
) -> Path:
    """One panel per metric (``panels``: metric -> (which is better, thresholds, arm ->
    (profile, band low, band high))): each arm's share of runs above each threshold, or at or
    below it where lower is better."""
    n = len(panels)
    cols = min(n, 2)
    rows = -(-n // cols)
    fig, grid = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), dpi=100, squeeze=False)
    axes = grid.ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax, (metric, (better, taus, curves)) in zip(axes, panels.items(), strict=False):
        for k, (arm, (profile, low, high)) in enumerate(curves.items()):
            ax.plot(taus, profile, color=colour(arm, k), lw=1.2, label=arm)
            ax.fill_between(taus, low, high, color=colour(arm, k), alpha=0.2, lw=0)
        ax.axvline(1.0, color="grey", lw=0.6, ls=":")
        ax.set_xlabel(f"score (1 = {reference}'s mean per task)")
        ax.set_title(f"{label(metric)} ({better} is better)", fontsize=9)
        side = "<=" if better == "lower" else ">"
        ax.set_ylabel(f"share of runs with score {side} threshold")
    axes[0].legend(frameon=False, fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)
