"""The paper's four-rooms experiment (Figures 1-4) in one call: ``safeoc reproduce fourrooms``.

Stages: the temperature is chosen by a sweep (the paper gives none); option-critic (psi = 0)
and Safe OC (psi > 0) are trained for many trials with the paper's settings; the final
policies are evaluated exactly and by Monte Carlo (the paper's 100 roll-outs per start state for
25 policies); test-time trajectories are sampled; the paper's claims are tested with bootstrap
confidence intervals; figures, ``report.md`` and ``summary.json`` are written. Everything is
written to a temporary folder first and moved into place at the end.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from scipy import stats
from tqdm import tqdm

import safeoc
from safeoc.envs.fourrooms import FourRoomsEnv
from safeoc.experiments.report import render_report
from safeoc.experiments.stats import (
    bootstrap_interval,
    mean_ratio,
    mean_stat,
    sample_std,
    std_ratio,
    std_stat,
)
from safeoc.io import check_removable, mark_folder, write_json, write_text
from safeoc.plotting.curves import save_learning_curves
from safeoc.plotting.grid import save_environment_figure, save_trajectories, save_value_maps
from safeoc.tabular.exact import OptionPolicy, evaluate
from safeoc.tabular.montecarlo import monte_carlo, sample_trajectory
from safeoc.tabular.soc import SOCConfig, SOCTables, metric
from safeoc.tabular.train import (
    Problem,
    TabularRunConfig,
    final_window,
    make_problem,
    train_in_memory,
)

ENV_ID = "safeoc/FrozenFourRooms-v0"


def four_rooms() -> FourRoomsEnv:
    """The grid world itself, for its figures (the learner sees its exact model)."""
    base = gym.make(ENV_ID).unwrapped
    assert isinstance(base, FourRoomsEnv)
    return base


ALGORITHMS = ("option-critic", "Safe OC")


@dataclass(frozen=True)
class FourRoomsSettings:
    """Settings of the reproduction; the defaults are the paper-scale run."""

    trials: int = 50
    episodes: int = 5000
    psi: float = 0.1
    seed: int = 0
    temperature: float | None = None
    sweep_temperatures: tuple[float, ...] = (1.0, 0.5, 0.2, 0.05)
    sweep_trials: int = 10
    sweep_episodes: int = 2000
    eval_policies: int = 25
    rollouts: int = 100
    trajectory_start: tuple[int, int] = (2, 2)
    trajectories: int = 3
    bootstrap: str = "greedy"
    bootstrap_resamples: int = 5000
    workers: int | None = None
    soc_overrides: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def quick(cls) -> FourRoomsSettings:
        """A small preset for CI and smoke tests (well under a minute)."""
        return cls(
            trials=6,
            episodes=300,
            sweep_temperatures=(1.0, 0.5),
            sweep_trials=3,
            sweep_episodes=200,
            eval_policies=4,
            rollouts=20,
            bootstrap_resamples=500,
        )

    def __post_init__(self) -> None:
        for name in (
            "trials",
            "episodes",
            "sweep_trials",
            "sweep_episodes",
            "eval_policies",
            "rollouts",
            "trajectories",
            "bootstrap_resamples",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if self.rollouts < 2:
            raise ValueError(f"rollouts must be >= 2, got {self.rollouts}")
        if self.eval_policies > self.trials:
            raise ValueError(f"eval_policies ({self.eval_policies}) exceeds trials ({self.trials})")
        if not self.psi > 0.0:
            raise ValueError(f"psi of Safe OC must be > 0, got {self.psi!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed!r}")
        if self.temperature is not None and not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature!r}")
        if not self.sweep_temperatures or min(self.sweep_temperatures) <= 0:
            raise ValueError(f"sweep temperatures must be > 0, got {self.sweep_temperatures!r}")

    def soc(self, psi: float, temperature: float) -> SOCConfig:
        return SOCConfig(
            **{
                "psi": psi,
                "temperature": temperature,
                "bootstrap": self.bootstrap,
                **self.soc_overrides,
            }
        )

    @property
    def final_window(self) -> int:
        """Episodes at the end over which final performance is measured."""
        return final_window(self.episodes)


def train_trials(
    problem: Problem,
    cfg: SOCConfig,
    trials: int,
    episodes: int,
    seed: int,
    workers: int | None,
    desc: str,
) -> tuple[SOCTables, np.ndarray]:
    """Train ``trials`` trials for ``episodes`` episodes with a progress bar; tables, metrics."""
    run = TabularRunConfig(
        env=ENV_ID, trials=trials, episodes=episodes, seed=seed, checkpoint_every=250, soc=cfg
    )
    state = train_in_memory(run, problem, workers=workers, desc=desc)
    return state.tables, state.metrics


def final_stats(metrics: np.ndarray, window: int) -> dict[str, np.ndarray]:
    """Per-trial means over the last ``window`` episodes."""
    last = metrics[:, -window:]
    return {
        "return": metric(last, "return").mean(axis=1),
        "discounted_return": metric(last, "discounted_return").mean(axis=1),
        "length": metric(last, "length").mean(axis=1),
        "frozen_share": metric(last, "frozen_steps").sum(axis=1)
        / np.maximum(metric(last, "length").sum(axis=1), 1),
    }


def temperature_sweep(
    settings: FourRoomsSettings, problem: Problem
) -> tuple[float, list[dict[str, Any]]]:
    """Train both algorithms at each sweep temperature; pick the T with the best average final
    discounted return over the two algorithms (a rule that does not look at the variance)."""
    rows = []
    window = final_window(settings.sweep_episodes)
    for T in settings.sweep_temperatures:
        for name, psi in zip(ALGORITHMS, (0.0, settings.psi), strict=True):
            _, metrics = train_trials(
                problem,
                settings.soc(psi, T),
                settings.sweep_trials,
                settings.sweep_episodes,
                settings.seed + 1,
                settings.workers,
                f"sweep T={T} {name}",
            )
            final = final_stats(metrics, window)
            rows.append(
                {
                    "temperature": T,
                    "algorithm": name,
                    "psi": psi,
                    "discounted_return": float(final["discounted_return"].mean()),
                    "return": float(final["return"].mean()),
                    "return_std_across_trials": float(sample_std(final["return"])),
                    "frozen_share": float(final["frozen_share"].mean()),
                }
            )
    score = {
        T: np.mean([r["discounted_return"] for r in rows if r["temperature"] == T])
        for T in settings.sweep_temperatures
    }
    return float(max(score, key=score.get)), rows


def summarise(values: np.ndarray, resamples: int, seed: int) -> dict[str, Any]:
    """Mean over trials with its bootstrap interval."""
    lo, hi = bootstrap_interval((values,), mean_stat, resamples, seed)
    return {"mean": float(values.mean()), "ci95": [lo, hi], "n": int(values.size)}


def claim_tests(
    per_alg: dict[str, dict[str, np.ndarray]], resamples: int, seed: int
) -> dict[str, Any]:
    """The paper's two claims, Safe OC against option-critic."""
    oc, safe = per_alg["option-critic"], per_alg["Safe OC"]
    claims: dict[str, Any] = {}
    for key, label in (("variance_exact", "exact"), ("variance_mc", "Monte Carlo")):
        x, y = safe[key], oc[key]
        u = stats.mannwhitneyu(x, y, alternative="less")
        ratio_ci = bootstrap_interval((x, y), mean_ratio, resamples, seed)
        claims[f"lower_variance_{'exact' if key.endswith('exact') else 'mc'}"] = {
            "claim": f"Safe OC lowers the mean variance of return over start states ({label})",
            "ratio_safe_over_oc": float(x.mean() / y.mean()),
            "ratio_ci95": list(ratio_ci),
            "mann_whitney_p_one_sided": float(u.pvalue),
            "reproduced": bool(u.pvalue < 0.05 and ratio_ci[1] < 1.0),
        }
    x, y = safe["final_return"], oc["final_return"]
    lev = stats.levene(x, y, center="median")
    ratio_ci = bootstrap_interval((x, y), std_ratio, resamples, seed)
    claims["lower_std_across_trials"] = {
        "claim": "Safe OC has a smaller std of the final return across trials (Fig. 2)",
        "ratio_safe_over_oc": float(sample_std(x) / sample_std(y))
        if sample_std(y) > 0
        else float("nan"),
        "ratio_ci95": list(ratio_ci),
        "levene_p_two_sided": float(lev.pvalue),
        "reproduced": bool(
            lev.pvalue < 0.05 and sample_std(x) < sample_std(y) and ratio_ci[1] < 1.0
        ),
    }
    x, y = safe["frozen_share"], oc["frozen_share"]
    u = stats.mannwhitneyu(x, y, alternative="less")
    claims["fewer_frozen_steps"] = {
        "claim": "Safe OC spends a smaller share of its steps in the frozen patch (Fig. 3)",
        "ratio_safe_over_oc": float(x.mean() / y.mean()) if y.mean() > 0 else float("nan"),
        "ratio_ci95": list(bootstrap_interval((x, y), mean_ratio, resamples, seed)),
        "mann_whitney_p_one_sided": float(u.pvalue),
        "reproduced": bool(u.pvalue < 0.05),
    }
    return claims


def reproduce_fourrooms(
    out: str | os.PathLike[str],
    settings: FourRoomsSettings,
    overwrite: bool = False,
    echo: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run every stage and write the figures, ``report.md`` and ``summary.json`` to ``out``."""
    target = Path(out)
    if target.exists() and not target.is_dir():
        raise ValueError(f"{target} is a file, not a folder")
    replace = target.exists() and any(target.iterdir())
    if replace and not overwrite:
        raise ValueError(f"{target} exists; pass --overwrite to replace it")
    if replace:
        check_removable(target)  # before any work, and never the current directory
    target = target.resolve()
    staging = target.parent / f".{target.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        try:
            mark_folder(staging, "reproduction")
        except OSError as err:  # named by the folder asked for, not by its staging copy
            raise OSError(err.errno, err.strerror, str(Path(out))) from None
        summary = run_stages(staging, settings, echo)
        write_text(staging / "report.md", render_report(summary))
        write_json(staging / "summary.json", summary)
        if target.exists():
            check_removable(target)
            shutil.rmtree(target)
        staging.rename(target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary


def run_stages(
    folder: Path, settings: FourRoomsSettings, echo: Callable[[str], None]
) -> dict[str, Any]:
    """The stages of ``reproduce_fourrooms``; returns the summary."""
    wall: dict[str, float] = {}
    clock = time.perf_counter()
    problem = make_problem(TabularRunConfig(env=ENV_ID))
    env, model = four_rooms(), problem.model
    save_environment_figure(
        folder / "fig1_environment.png",
        env.grid,
        env.goal_state,
        title="Frozen four rooms (F: frozen, G: goal)",
    )
    wall["figure 1"] = time.perf_counter() - clock

    clock = time.perf_counter()
    sweep: list[dict[str, Any]] = []
    if settings.temperature is None:
        temperature, sweep = temperature_sweep(settings, problem)
        echo(f"temperature chosen by the sweep: T = {temperature}")
    else:
        temperature = settings.temperature
    wall["temperature sweep"] = time.perf_counter() - clock

    clock = time.perf_counter()
    results = {}
    for name, psi in zip(ALGORITHMS, (0.0, settings.psi), strict=True):
        cfg = settings.soc(psi, temperature)
        results[name] = (
            cfg,
            *train_trials(
                problem,
                cfg,
                settings.trials,
                settings.episodes,
                settings.seed,
                settings.workers,
                f"train {name}",
            ),
        )
    wall["training"] = time.perf_counter() - clock

    clock = time.perf_counter()
    starts = np.flatnonzero(model.start > 0)
    per_alg: dict[str, dict[str, np.ndarray]] = {}
    maps: dict[str, np.ndarray] = {}
    for name, (cfg, tables, metrics) in tqdm(
        results.items(), desc="evaluate", file=sys.stderr, leave=False
    ):
        policy = OptionPolicy.from_tables(tables.theta, tables.nu, tables.kappa, temperature)
        exact = evaluate(policy, model, cfg.gamma)
        k = settings.eval_policies
        first = OptionPolicy(policy.pi[:k], policy.beta[:k], policy.mu[:k])
        mc = monte_carlo(
            first,
            model,
            cfg.gamma,
            n_rollouts=settings.rollouts,
            seed=settings.seed + 7,
            starts=starts,
            horizon=problem.max_steps,
            workers=settings.workers,
        )
        final = final_stats(metrics, settings.final_window)
        per_alg[name] = {
            "final_return": final["return"],
            "final_discounted_return": final["discounted_return"],
            "frozen_share": final["frozen_share"],
            "variance_exact": exact.start_var[:k][:, starts].mean(axis=1),
            "variance_exact_all": exact.start_var[:, starts].mean(axis=1),
            "variance_mc": mc.var[:, starts].mean(axis=1),
            "mean_return_exact": exact.start_mean[:, starts].mean(axis=1),
        }
        maps[f"{name}, Monte Carlo"] = mc.var.mean(axis=0)
        maps[f"{name}, exact"] = exact.start_var[:k].mean(axis=0)
    wall["evaluation (exact + Monte Carlo)"] = time.perf_counter() - clock

    clock = time.perf_counter()
    start_state = env.grid.state_of(tuple(settings.trajectory_start))
    rng = np.random.default_rng(settings.seed + 11)
    panels = {}
    for name, (_, tables, _) in results.items():
        policy = OptionPolicy.from_tables(
            tables.theta[0], tables.nu[0], tables.kappa[0], temperature
        )
        panels[f"{name} (trial 0)"] = [
            sample_trajectory(policy, model, start_state, rng, problem.max_steps)
            for _ in range(settings.trajectories)
        ]
    n_options = results["Safe OC"][0].n_options
    save_trajectories(folder / "fig3_trajectories.png", env.grid, env.goal_state, panels, n_options)
    save_learning_curves(
        folder / "fig2_return.png",
        {n: metric(m, "return") for n, (_, _, m) in results.items()},
        "undiscounted return per episode",
    )
    save_learning_curves(
        folder / "fig2_td_error.png",
        {n: metric(m, "abs_td_sum") for n, (_, _, m) in results.items()},
        "sum of |TD error| per episode",
    )
    ordered = {
        f"{name}, {kind}": maps[f"{name}, {kind}"]
        for kind in ("Monte Carlo", "exact")
        for name in ALGORITHMS
    }
    label = f"variance of the discounted return (mean of {settings.eval_policies} policies)"
    for name, shared in (("fig4_variance.png", False), ("fig4_variance_shared_scale.png", True)):
        save_value_maps(
            folder / name, env.grid, ordered, label, env.goal_state, ncols=2, shared_scale=shared
        )
    wall["trajectories and figures"] = time.perf_counter() - clock

    clock = time.perf_counter()
    resamples, seed = settings.bootstrap_resamples, settings.seed
    table = {
        name: {key: summarise(values, resamples, seed) for key, values in arrays.items()}
        for name, arrays in per_alg.items()
    }
    for name, arrays in per_alg.items():
        x = arrays["final_return"]
        table[name]["return_std_across_trials"] = {
            "value": float(sample_std(x)),
            "ci95": list(bootstrap_interval((x,), std_stat, resamples, seed)),
        }
    claims = claim_tests(per_alg, resamples, seed)
    wall["statistics"] = time.perf_counter() - clock
    lengths = {
        name: float(metric(m[:, -settings.final_window :], "length").mean())
        for name, (_, _, m) in results.items()
    }
    return {
        "safeoc_version": safeoc.__version__,
        "env": ENV_ID,
        "settings": {
            **asdict(replace(settings, soc_overrides={})),
            "soc_overrides": settings.soc_overrides,
            "final_window": settings.final_window,
        },
        "algorithm_configs": {name: cfg.to_dict() for name, (cfg, _, _) in results.items()},
        "temperature": {
            "chosen": temperature,
            "chosen_by_sweep": settings.temperature is None,
            "rule": "highest mean over both algorithms of the final discounted "
            "return (the variance is not looked at)",
            "sweep": sweep,
        },
        "algorithms": table,
        "final_episode_length": lengths,
        "claims": claims,
        "wall_time_s": wall,
        "figures": [
            "fig1_environment.png",
            "fig2_return.png",
            "fig2_td_error.png",
            "fig3_trajectories.png",
            "fig4_variance.png",
            "fig4_variance_shared_scale.png",
        ],
    }
