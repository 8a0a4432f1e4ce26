"""The paper's Fig. 5: PPO, PPOC and Safe-PPOC on a MuJoCo task over several seeds.

``safeoc reproduce mujoco --env Hopper-v5 --seeds 10 --steps 1000000 --out DIR`` trains every
(algorithm, seed) run into ``DIR/runs/<algorithm>__seed<k>`` (a finished run is kept, a partial
one is resumed), then reads their ``progress.csv`` logs and writes ``fig5_<env>.png`` (mean +- std
over seeds of the recent episodic return against steps, and bars of the std across seeds of the
return over the last 50 updates), ``report.md`` and ``summary.json``.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safeoc.experiments.stats import sample_std
from safeoc.io import RunMismatch, atomic_write, write_json, write_text

ALGORITHMS = {"ppo": ("PPO", 1, 0.0), "ppoc": ("PPOC", 2, 0.0), "safe_ppoc": ("Safe-PPOC", 2, None)}
COLOURS = {"ppo": "tab:blue", "ppoc": "black", "safe_ppoc": "tab:red"}
LAST = 50


@dataclass(frozen=True)
class MujocoSettings:
    env: str = "Hopper-v5"
    seeds: int = 10
    steps: int = 1_000_000
    psi: float = 0.1
    workers: int = 1
    compile: bool | None = None  # None: PPOCConfig's default (on for long runs)

    def __post_init__(self) -> None:
        for name in ("seeds", "steps", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if not self.psi > 0:
            raise ValueError(f"psi of Safe-PPOC must be > 0, got {self.psi!r}")

    def runs(self) -> list[tuple[str, int, dict[str, Any]]]:
        """(algorithm key, seed, config overrides) of every run, seeds interleaved."""
        out = []
        for seed in range(self.seeds):
            for key, (_, options, psi) in ALGORITHMS.items():
                out.append(
                    (
                        key,
                        seed,
                        {
                            "env": self.env,
                            "total_steps": self.steps,
                            "seed": seed,
                            "n_options": options,
                            "psi": self.psi if psi is None else psi,
                            "compile": self.compile,
                        },
                    )
                )
        return out


def train_one(folder: str, overrides: dict[str, Any]) -> str:
    """Train, resume or skip one run (in a worker process); returns what was done."""
    from safeoc.deep.ppoc import CHECKPOINT_FILE, PPOCConfig, load_checkpoint, train_deep

    path, cfg = Path(folder), PPOCConfig(**overrides)  # settings checked by reproduce_mujoco
    if (path / CHECKPOINT_FILE).is_file():
        if int(load_checkpoint(path / CHECKPOINT_FILE)["update"]) >= cfg.n_updates:
            return f"kept {path.name}"
        train_deep(path, resume=True, progress=False)
        return f"resumed {path.name}"
    train_deep(path, cfg, overwrite=True, progress=False)
    return f"trained {path.name}"


def read_progress(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Steps and recent episodic return of every update of one run."""
    with (folder / "progress.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    return (
        np.array([float(r["global_step"]) for r in rows]),
        np.array([float(r["episodic_return"]) for r in rows]),
    )


def summarise(out: Path, settings: MujocoSettings) -> dict[str, Any]:
    """Per algorithm: curves over seeds and the statistics of the last ``LAST`` updates."""
    result: dict[str, Any] = {
        "env": settings.env,
        "steps": settings.steps,
        "seeds": settings.seeds,
        "psi": settings.psi,
        "algorithms": {},
    }
    curves = {}
    for key, (name, options, psi) in ALGORITHMS.items():
        runs = [out / "runs" / f"{key}__seed{s}" for s in range(settings.seeds)]
        series = [read_progress(r) for r in runs if (r / "progress.csv").is_file()]
        if not series:
            continue
        n = min(len(s[1]) for s in series)
        steps = series[0][0][:n]
        returns = np.stack([s[1][:n] for s in series])
        last = returns[:, -LAST:]
        per_seed = np.nanmean(last, axis=1)
        curves[key] = (steps, returns)
        result["algorithms"][key] = {
            "name": name,
            "options": options,
            "psi": settings.psi if psi is None else psi,
            "seeds_done": len(series),
            "updates": int(n),
            "final_return_mean": float(per_seed.mean()),
            "final_return_std_across_seeds": float(sample_std(per_seed)),
            "within_run_std_last_updates": float(np.nanmean(np.nanstd(last, axis=1, ddof=1))),
            "per_seed_final_return": per_seed.tolist(),
        }
    result["curves"] = {
        k: {
            "steps": v[0].tolist(),
            "mean": np.nanmean(v[1], 0).tolist(),
            "std": np.nan_to_num(sample_std(v[1], 0)).tolist(),
        }
        for k, v in curves.items()
    }
    return result


def plot_fig5(path: Path, summary: dict[str, Any]) -> None:
    import matplotlib.pyplot as plt

    fig, (ax, bars) = plt.subplots(
        1, 2, figsize=(8.4, 4.0), dpi=100, gridspec_kw={"width_ratios": [4, 1]}
    )
    for key, c in summary["curves"].items():
        steps, mean, std = (np.array(c[k]) for k in ("steps", "mean", "std"))
        info = summary["algorithms"][key]
        ax.plot(
            steps,
            mean,
            color=COLOURS[key],
            lw=1.2,
            label=f"{info['name']} ({info['seeds_done']} seeds)",
        )
        ax.fill_between(steps, mean - std, mean + std, color=COLOURS[key], alpha=0.2, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episodic return (mean of the last 100 episodes)")
    ax.set_title(f"{summary['env']}: mean +- std over seeds", fontsize=9)
    ax.legend(frameon=False, fontsize=8)
    keys = list(summary["algorithms"])
    bars.bar(
        range(len(keys)),
        [summary["algorithms"][k]["final_return_std_across_seeds"] for k in keys],
        color=[COLOURS[k] for k in keys],
    )
    bars.set_xticks(
        range(len(keys)), [summary["algorithms"][k]["name"] for k in keys], rotation=45, fontsize=8
    )
    bars.set_title(f"std across seeds,\nlast {LAST} updates", fontsize=9)
    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)


def render_report(summary: dict[str, Any], figure: str) -> str:
    lines = [
        f"# {summary['env']}: PPO, PPOC and Safe-PPOC",
        "",
        "```",
        f"safeoc reproduce mujoco --env {summary['env']} --seeds {summary['seeds']} "
        f"--steps {summary['steps']} --psi {summary['psi']}",
        "```",
        "",
        f"![Fig. 5]({figure})",
        "",
        f"Return: the mean of the last 100 training episodes, logged at every update; final: "
        f"its mean over the last {LAST} updates of each seed. psi acts on the scaled reward "
        "(reward divided by the running std of the discounted return; docs/deep.md). Every "
        "std is the sample std (ddof 1): across seeds, and within a run across its last "
        f"{LAST} updates.",
        "",
        "| algorithm | options | psi | seeds | final return (mean over seeds) | std across seeds "
        f"| mean within-run std (last {LAST} updates) |",
        "|---|---|---|---|---|---|---|",
    ]
    for info in summary["algorithms"].values():
        lines.append(
            f"| {info['name']} | {info['options']} | {info['psi']} | "
            f"{info['seeds_done']} | {info['final_return_mean']:.1f} | "
            f"{info['final_return_std_across_seeds']:.1f} | "
            f"{info['within_run_std_last_updates']:.1f} |"
        )
    lines += ["", "Per-seed final returns:", ""]
    for info in summary["algorithms"].values():
        values = ", ".join(f"{v:.0f}" for v in info["per_seed_final_return"])
        lines.append(f"- {info['name']}: {values}")
    return "\n".join(lines) + "\n"


def reproduce_mujoco(
    out: str | os.PathLike[str], settings: MujocoSettings, echo: Callable[[str], None] = print
) -> dict[str, Any]:
    """Train what is missing, then write the figure, the report and the summary."""
    from safeoc.deep.ppoc import PPOCConfig, check_run_config

    folder = Path(out)
    jobs = [
        (str(folder / "runs" / f"{key}__seed{seed}"), overrides)
        for key, seed, overrides in settings.runs()
    ]
    mismatches = []
    for path, overrides in jobs:  # every run is checked before any is trained
        try:
            check_run_config(Path(path), PPOCConfig(**overrides))
        except RunMismatch as err:
            mismatches.append(str(err))
    if mismatches:
        more = f" ({len(mismatches) - 1} more runs differ)" if len(mismatches) > 1 else ""
        raise RunMismatch(mismatches[0] + more)
    (folder / "runs").mkdir(parents=True, exist_ok=True)
    if settings.workers == 1:
        for job in jobs:
            echo(train_one(*job))
    else:
        with ProcessPoolExecutor(max_workers=settings.workers) as pool:
            for message in pool.map(train_one, *zip(*jobs, strict=True)):
                echo(message)
    summary = summarise(folder, settings)
    figure = f"fig5_{settings.env.lower().replace('-', '_')}.png"
    plot_fig5(folder / figure, summary)
    write_text(folder / "report.md", render_report(summary, figure))
    write_json(folder / "summary.json", summary)
    return summary
