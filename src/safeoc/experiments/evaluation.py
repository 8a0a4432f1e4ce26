"""Evaluating a trained tabular run: exact or Monte Carlo mean and variance per start state.

Outputs in the evaluation folder (default ``RUN/eval_exact`` or ``RUN/eval_mc``):

``variance_map.npz``
    ``start_mean``, ``start_var`` (trials, S): mean and variance of the discounted return from
    each start state, the first option drawn from mu; ``se_mean``, ``se_var`` (Monte Carlo
    only): their standard errors; ``start_states`` (the states evaluated); ``method``.
``variance_map.json``
    ``method``, ``gamma``, ``n_rollouts`` and ``horizon`` (Monte Carlo), ``trials``, and per
    trial ``mean_return`` and ``mean_variance`` (averages over the start states), with
    ``mean_over_trials`` of both.
``variance_map.png``, ``mean_map.png``
    heat maps over the grid of the variance and mean per start state, averaged over trials
    (grid worlds only).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from safeoc.checkpoint import save_arrays
from safeoc.checks import check_memory
from safeoc.io import write_json, written_together
from safeoc.tabular.exact import OptionPolicy, evaluate
from safeoc.tabular.montecarlo import default_horizon, monte_carlo
from safeoc.tabular.train import load_run, make_problem

Method = Literal["exact", "monte-carlo"]


def run_policy(run_dir: Path) -> tuple[Any, OptionPolicy, Any]:
    """The run's state, its policies (all trials) and its problem (model, time limit)."""
    state = load_run(run_dir)
    t = state.tables
    policy = OptionPolicy.from_tables(t.theta, t.nu, t.kappa, state.cfg.soc.temperature)
    return state, policy, make_problem(state.cfg)


def evaluate_run(
    run_dir: str | Path,
    method: Method,
    n_rollouts: int = 100,
    seed: int = 0,
    horizon: int | None = None,
    out: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate every trial of a run; write the files above; return the JSON summary."""
    run = Path(run_dir)
    state, policy, problem = run_policy(run)
    gamma = state.cfg.soc.gamma
    starts = np.flatnonzero(problem.model.start > 0)
    arrays: dict[str, np.ndarray] = {"start_states": starts, "method": np.array(method)}
    summary: dict[str, Any] = {"method": method, "gamma": gamma, "trials": state.cfg.trials}
    if method == "exact":
        values = evaluate(policy, problem.model, gamma)
        mean, var = values.start_mean, values.start_var
    else:
        steps = horizon or problem.max_steps or default_horizon(gamma)
        check_memory(
            f"{n_rollouts:,} roll-outs per start state",
            8.0 * state.cfg.trials * len(starts) * n_rollouts,
        )
        est = monte_carlo(
            policy,
            problem.model,
            gamma,
            n_rollouts=n_rollouts,
            seed=seed,
            starts=starts,
            horizon=steps,
        )
        mean, var = est.mean, est.var
        arrays |= {"se_mean": est.se_mean, "se_var": est.se_var}
        summary |= {"n_rollouts": n_rollouts, "horizon": steps, "seed": seed}
    arrays |= {"start_mean": mean, "start_var": var}
    per_trial_mean = mean[:, starts].mean(axis=1)
    per_trial_var = var[:, starts].mean(axis=1)
    summary |= {
        "mean_return": per_trial_mean.tolist(),
        "mean_variance": per_trial_var.tolist(),
        "mean_over_trials": {
            "mean_return": float(per_trial_mean.mean()),
            "mean_variance": float(per_trial_var.mean()),
        },
    }
    folder = Path(out) if out else run / ("eval_exact" if method == "exact" else "eval_mc")
    with written_together(folder) as staging:
        save_arrays(staging / "variance_map.npz", arrays, "safeoc-variance-map-v1")
        write_json(staging / "variance_map.json", summary)
        base = gym.make(state.cfg.env, **state.cfg.env_kwargs).unwrapped
        if hasattr(base, "grid"):
            from safeoc.plotting.grid import save_value_maps

            label = "exact" if method == "exact" else f"Monte Carlo, {n_rollouts} roll-outs"
            save_value_maps(
                staging / "variance_map.png",
                base.grid,
                {f"variance of return ({label})": var.mean(axis=0)},
                "variance",
                base.goal_state,
            )
            save_value_maps(
                staging / "mean_map.png",
                base.grid,
                {f"mean return ({label})": mean.mean(axis=0)},
                "mean",
                base.goal_state,
            )
    summary["folder"] = str(folder)
    return summary


def summary_table(summary: dict[str, Any]) -> str:
    """Plain-text table: one row per trial, then the mean over trials."""
    lines = [
        "start-state mean and variance of the discounted return, averaged over start states",
        f"{'trial':>5}  {'mean':>12}  {'variance':>12}",
    ]
    for i, (m, v) in enumerate(zip(summary["mean_return"], summary["mean_variance"], strict=True)):
        lines.append(f"{i:>5}  {m:>12.3f}  {v:>12.3f}")
    over = summary["mean_over_trials"]
    lines.append(f"{'all':>5}  {over['mean_return']:>12.3f}  {over['mean_variance']:>12.3f}")
    return "\n".join(lines)
