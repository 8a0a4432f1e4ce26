"""Figures of the risky-task experiment (the data: ``experiments.risky_mujoco.summarise``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from safeoc.plotting import save_png

COLOURS = {
    "PPO": "tab:green",
    "PPOC": "black",
    "Safe-PPOC": "tab:red",
    "Safe-PPOC (td)": "tab:blue",
    "Safe-PPOC (deviation)": "tab:red",
}
TARGET_COLOURS = {"td": "tab:blue", "deviation": "tab:red"}


def save_curves(path: Path, env: str, curves: dict[str, dict[str, list[float]]]) -> Path:
    """Mean +- std over seeds of the logged return of each arm against steps."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for name, c in curves.items():
        steps, mean, std = (np.array(c[k]) for k in ("steps", "mean", "std"))
        colour = COLOURS.get(name, "tab:purple")
        ax.plot(steps, mean, color=colour, lw=1.2, label=name)
        ax.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.2, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return (mean of the last 100 episodes)")
    ax.set_title(f"{env}: mean +- std over seeds", fontsize=9)
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def save_risk_return(path: Path, sweep: dict[str, dict[str, Any]], env: str) -> Path:
    """Per target and psi of the sweep (and PPOC at psi 0): the evaluation's mean return against
    its per-episode std and against its CVaR_10%."""
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.6), dpi=100, sharey=True)
    for ax, key, label in (
        (axes[0], "eval_std", "per-episode return std"),
        (axes[1], "eval_cvar", "CVaR_10% of the return"),
    ):
        for target, by_psi in sweep.items():
            if target == "PPOC":
                ppoc = by_psi["0.0"]
                ax.plot(ppoc[key]["mean"], ppoc["eval_mean"]["mean"], "ks")
                continue
            psis = sorted((p for p in by_psi if float(p) > 0), key=float)
            x = [by_psi[p][key]["mean"] for p in psis]
            y = [by_psi[p]["eval_mean"]["mean"] for p in psis]
            ax.plot(x, y, "o-", color=TARGET_COLOURS.get(target, "tab:green"), lw=0.8, label=target)
            for xi, yi, p in zip(x, y, psis, strict=True):
                ax.annotate(f"{p}", (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(label)
    axes[0].set_ylabel("mean return at evaluation")
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(frameon=False, fontsize=8, title="target (PPOC: square)", title_fontsize=8)
    fig.suptitle(f"{env}: the psi sweeps (labels: psi)", fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def arms_risk_return_figure(games: dict[str, dict[str, Any]]) -> Any:
    """One panel per game with finished runs: each seed's final policy as a small point (its
    per-episode return std, its mean return at evaluation) and each arm's means over seeds as
    a large one (``games``: game -> arm -> ``group_stats``); returns the figure."""
    shown = {game: arms for game, arms in games.items() if arms}
    n = max(len(shown), 1)
    fig, axes = plt.subplots(1, n, figsize=(max(5.2, 3.6 * n), 3.6), dpi=100, squeeze=False)
    for ax, (game, arms) in zip(axes[0], shown.items(), strict=False):
        for name, g in arms.items():
            colour = COLOURS.get(name, "tab:purple")
            x, y = np.array(g["eval_std"]["per_seed"]), np.array(g["eval_mean"]["per_seed"])
            ax.plot(x, y, "o", color=colour, ms=4, alpha=0.45, label="_seeds")
            ax.plot(
                g["eval_std"]["mean"],
                g["eval_mean"]["mean"],
                "D",
                color=colour,
                ms=8,
                mec="white",
                label=name,
            )
        ax.set_title(game, fontsize=9)
        ax.set_xlabel("per-episode return std")
    axes[0][0].set_ylabel("mean return at evaluation")
    if shown:
        axes[0][0].legend(frameon=False, fontsize=8)
    fig.suptitle("final policies: each seed (small), each arm's means (large)", fontsize=9)
    fig.tight_layout()
    return fig


def save_arms_risk_return(path: Path, games: dict[str, dict[str, Any]]) -> Path:
    """``arms_risk_return_figure`` written to ``path``."""
    return save_png(arms_risk_return_figure(games), path)
