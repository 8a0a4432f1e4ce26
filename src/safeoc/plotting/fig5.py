"""Fig. 5: learning curves of PPO, PPOC and Safe-PPOC per task, and the psi sweep (the data:
``experiments.mujoco.summarise``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from safeoc.plotting import save_png

COLOURS = {
    "PPO": "tab:blue",
    "PPOC": "black",
    "Safe-PPOC": "tab:red",
    "Safe-PPOC (deviation)": "tab:orange",
}


def save_task_figure(path: Path, env: str, task: dict[str, Any], last: int) -> Path:
    """Mean +- std over seeds of the logged return against steps (``task["curves"]``), and
    bars of the std across seeds of the final return (mean of the last ``last`` updates)."""
    fig, (ax, bars) = plt.subplots(
        1, 2, figsize=(8.4, 4.0), dpi=100, gridspec_kw={"width_ratios": [4, 1]}
    )
    names = [n for n in COLOURS if n in task["curves"]]
    for name in names:
        c = task["curves"][name]
        steps, mean, std = (np.array(c[k]) for k in ("steps", "mean", "std"))
        ax.plot(steps, mean, color=COLOURS[name], lw=1.2, label=f"{name} ({len(c['seeds'])})")
        ax.fill_between(steps, mean - std, mean + std, color=COLOURS[name], alpha=0.2, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return (mean of the last 100 episodes)")
    ax.set_title(f"{env}: mean +- std over seeds", fontsize=9)
    ax.legend(frameon=False, fontsize=8)
    shown = [n for n in names if n in task and n != "curves"]
    bars.bar(
        range(len(shown)),
        [task[n]["std_across_seeds"] for n in shown],
        color=[COLOURS[n] for n in shown],
    )
    bars.set_xticks(range(len(shown)), shown, rotation=45, fontsize=8)
    bars.set_title(f"std across seeds,\nlast {last} updates", fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)


def save_psi_sweep(
    path: Path,
    sweep: dict[str, Any],
    env: str,
    new_sweep: dict[str, Any] | None = None,
    new_target: str = "deviation",
    target: str = "td",
) -> Path:
    """Per psi > 0 of the sweep (Safe-PPOC with ``target``): mean final return against the
    across-seed std and against the final policies' per-episode std at evaluation, PPOC (psi 0)
    as a black square; with ``new_sweep`` (the Safe-PPOC arm with ``new_target``) its points
    beside them, so both arms read off one figure."""
    fig, axes = plt.subplots(1, 2, figsize=(8.4, 3.6), dpi=100, sharey=True)
    arms = [(sweep, COLOURS["Safe-PPOC"], target)]
    if new_sweep:
        arms.append((new_sweep, COLOURS.get(f"Safe-PPOC ({new_target})", "tab:orange"), new_target))
    for ax, key, label in (
        (axes[0], "std_across_seeds", "std of the final return across seeds"),
        (axes[1], "eval_episode_std_mean", "per-episode return std at evaluation"),
    ):
        if "0.0" in sweep:
            ppoc = sweep["0.0"]
            ax.plot(ppoc[key], ppoc["final_return_mean"], "s", color="black", label="PPOC (psi 0)")
        for points, colour, name in arms:
            psis = sorted((p for p in points if float(p) > 0), key=float)
            x = [points[p][key] for p in psis]
            y = [points[p]["final_return_mean"] for p in psis]
            ax.plot(x, y, "o-", color=colour, lw=0.8, label=f"Safe-PPOC ({name})")
            for xi, yi, p in zip(x, y, psis, strict=True):
                ax.annotate(f"{p}", (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel(label)
    axes[0].set_ylabel("mean final return")
    axes[0].legend(frameon=False, fontsize=8, title="labels: psi", title_fontsize=8)
    fig.suptitle(f"{env}: the psi sweep" + ("s" if new_sweep else ""), fontsize=9)
    fig.tight_layout()
    return save_png(fig, path)
