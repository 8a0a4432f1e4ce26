"""Safe-PPOC on the risky MuJoCo tasks: PPOC against Safe-PPOC with the paper's variance target
and with the default one, over many seeds, with rules fixed before any main run.

``safeoc reproduce risky-mujoco --out DIR`` is two sweeps of the project's sweep runner
(``experiments/sweeps.py``: finished runs skipped, unfinished ones resumed, locally or on Ray)
into ``DIR/runs``; every run's final policy is evaluated over ``eval_episodes`` episodes as
soon as it finishes (the sweep file's ``eval_episodes``):

1. stage 1, every run that does not depend on a psi*: for each variance target, the psi sweep
   on ``sweep_env`` (``psi_grid`` x ``sweep_seeds``, 2 options) and PPOC (psi 0) on ``seeds``
   seeds of every task;
2. psi* per target by the rule stated before any result (``choose_psis``): the largest psi of
   the target's sweep whose mean final return over its seeds is at least ``tolerance`` x
   PPOC's on the same seeds (the smallest psi of the grid when none is);
3. stage 2: the same runs plus Safe-PPOC with each target's psi* on ``seeds`` seeds of every
   task.

psi is in the units the critics use: rewards are divided by the running standard deviation of
the discounted return, so the variance of a scaled return is of order 1 and psi x sigma is
measured against a mean of the same scale. PPOC's runs name the default target too: at psi 0
the variance critic acts on nothing (it has its own trunk, loss and clip group), so PPOC is the
baseline of both Safe-PPOC arms.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from safeoc.returns import ACTING_TARGETS

ENVS = ("safeoc/RiskyHopper-v0", "safeoc/RiskyHalfCheetah-v0")
TARGETS = ("td", "deviation")  # the paper's target and the default (the critic study's choice)
PPOC_TARGET = "deviation"
PSI_GRID = (0.05, 0.1, 0.2, 0.5, 1.0)
STAGE_FILES = ("risky_stage1.toml", "risky_stage2.toml")


@dataclass(frozen=True)
class RiskySettings:
    """What the risky-task experiment trains (the defaults are the full experiment)."""

    envs: tuple[str, ...] = ENVS
    sweep_env: str = "safeoc/RiskyHopper-v0"
    targets: tuple[str, ...] = TARGETS
    psi_grid: tuple[float, ...] = PSI_GRID
    seeds: int = 10
    sweep_seeds: int = 3
    steps: int = 1_000_000
    tolerance: float = 0.9
    eval_episodes: int = 100

    def __post_init__(self) -> None:
        for name in ("seeds", "sweep_seeds", "steps", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.sweep_seeds > self.seeds:
            raise ValueError(f"sweep_seeds {self.sweep_seeds} is more than seeds {self.seeds}")
        if not self.envs or self.sweep_env not in self.envs:
            raise ValueError(f"the sweep task {self.sweep_env!r} must be one of {self.envs}")
        unknown = [t for t in self.targets if t not in ACTING_TARGETS]
        if not self.targets or unknown:
            raise ValueError(f"targets must be some of {ACTING_TARGETS}, got {self.targets}")
        if not self.psi_grid or any(not p > 0 for p in self.psi_grid):
            raise ValueError(f"psi_grid must hold psi > 0 only (PPOC runs anyway): {self.psi_grid}")
        if not 0 < self.tolerance <= 1:
            raise ValueError(f"tolerance must be in (0, 1], got {self.tolerance!r}")


def entry(env: str, psi: float, target: str, seeds: range) -> dict[str, Any]:
    return {"env": env, "psi": float(psi), "variance_target": target, "seeds": list(seeds)}


def stage_runs(settings: RiskySettings, psi_star: dict[str, float] | None) -> list[dict[str, Any]]:
    """The ``[[runs]]`` entries of stage 1 (``psi_star`` None) or of stage 2 (psi* per target),
    in start order: the psi sweeps and their PPOC seeds first."""
    s = settings
    sweep = range(s.sweep_seeds)
    runs = [entry(s.sweep_env, 0.0, PPOC_TARGET, sweep)]
    runs += [entry(s.sweep_env, psi, t, sweep) for psi in s.psi_grid for t in s.targets]
    runs.append(entry(s.sweep_env, 0.0, PPOC_TARGET, range(s.sweep_seeds, s.seeds)))
    runs += [entry(env, 0.0, PPOC_TARGET, range(s.seeds)) for env in s.envs if env != s.sweep_env]
    runs = [r for r in runs if r["seeds"]]
    if psi_star is None:
        return runs
    for target in s.targets:
        psi = psi_star[target]
        for env in s.envs:
            first = s.sweep_seeds if env == s.sweep_env and psi in s.psi_grid else 0
            if first < s.seeds:
                runs.append(entry(env, psi, target, range(first, s.seeds)))
    return runs


def sweep_text(settings: RiskySettings, psi_star: dict[str, float] | None) -> str:
    """The sweep file of a stage (TOML)."""
    stage = 1 if psi_star is None else 2
    lines = [
        f"# The risky MuJoCo tasks, stage {stage} (written by safeoc reproduce risky-mujoco)",
        'trainer = "deep"',
        'name = "risky_mujoco"',
        f"eval_episodes = {settings.eval_episodes}",
        "",
        "[base]",
        f"total_steps = {settings.steps}",
    ]
    for run in stage_runs(settings, psi_star):
        lines += ["", "[[runs]]"] + [f"{k} = {json.dumps(v)}" for k, v in run.items()]
    return "\n".join(lines) + "\n"


def sweep_means(
    rows: list[dict[str, Any]], settings: RiskySettings, target: str | None, psi: float
) -> float:
    """Mean final return over the sweep seeds of one psi of the sweep task (target None: PPOC)."""
    seeds = set(range(settings.sweep_seeds))
    values = [
        r["final_return"]
        for r in rows
        if r["env"] == settings.sweep_env
        and float(r["psi"]) == psi
        and (target is None or r["variance_target"] == target)
        and r["seed"] in seeds
    ]
    if len(values) != len(seeds):
        who = "PPOC" if target is None else f"{target} psi {psi}"
        raise ValueError(
            f"the psi sweep is not finished: {who} has {len(values)} of {len(seeds)} runs"
        )
    return float(np.mean(values))


def choose_psis(rows: list[dict[str, Any]], settings: RiskySettings) -> dict[str, Any]:
    """psi* per target: the largest psi of the grid whose mean final return over the sweep seeds
    (``runs.deep_final_return``, result.json's ``final_return``) is at least ``tolerance`` x
    PPOC's (psi 0) on the same seeds of the sweep task; with no such psi, the smallest psi of
    the grid (and the report says so). ``rows``: one per finished run, with ``env``, ``psi``,
    ``variance_target``, ``seed`` and ``final_return``."""
    ppoc = sweep_means(rows, settings, None, 0.0)
    bar = settings.tolerance * ppoc
    out: dict[str, Any] = {"ppoc_mean_final_return": ppoc, "bar": bar, "targets": {}}
    for target in settings.targets:
        means = {psi: sweep_means(rows, settings, target, psi) for psi in settings.psi_grid}
        within = [psi for psi, m in means.items() if m >= bar]
        out["targets"][target] = {
            "psi_star": max(within) if within else min(settings.psi_grid),
            "mean_final_return_by_psi": {str(k): v for k, v in means.items()},
            "no_psi_within_bar": not within,
        }
    return out
