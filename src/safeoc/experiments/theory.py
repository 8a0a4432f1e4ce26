"""``safeoc theory check``: Theorem 1's forms of the TD error and the gradient check, measured.

Policies on the frozen four rooms: ``random`` (zero tables: uniform pi and mu, beta = 1/2),
``partly trained`` and ``trained`` (tables of one trial of the default learner after a few and
after many episodes, psi = 0.1, seed 0).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import safeoc  # noqa: F401
from safeoc.envs.model import TabularModel
from safeoc.tabular.engine import CompiledModel, run_trials
from safeoc.tabular.exact import (
    DELTA_FORMS,
    OptionPolicy,
    evaluate,
    occupancy,
    variance_fixed_point,
)
from safeoc.tabular.gradients import Params, compare_directions
from safeoc.tabular.soc import SOCConfig, SOCTables, psi_table, trial_generators

ENV = "safeoc/FrozenFourRooms-v0"


def four_rooms_policies(
    partly: int, trained: int, seed: int, cfg: SOCConfig
) -> tuple[TabularModel, dict[str, Params]]:
    """The three policies named in the module docstring, as parameter tables."""
    env = gym.make(ENV).unwrapped
    model = env.model()
    compiled = CompiledModel.from_model(model, env.frozen_states)
    tables = SOCTables.initial(model.n_states, model.n_actions, cfg, trials=1)
    policies = {
        "random": Params(tables.theta[0].copy(), tables.nu[0].copy(), tables.kappa[0].copy())
    }
    rngs = trial_generators(seed, 1)
    psi = psi_table(cfg.psi, model.n_states, cfg.n_options)
    done = 0
    for name, episodes in (("partly trained", partly), ("trained", trained)):
        run_trials(tables, psi, cfg, compiled, rngs, episodes - done, 500)
        done = episodes
        policies[name] = Params(tables.theta[0].copy(), tables.nu[0].copy(), tables.kappa[0].copy())
    return model, policies


def theorem1_rows(
    model: TabularModel, policies: dict[str, Params], temperature: float, gamma: float
) -> list[dict[str, Any]]:
    """Error of sigma from each form of delta against the exact variance, per policy."""
    rows = []
    for name, p in policies.items():
        policy = OptionPolicy.from_tables(p.theta, p.nu, p.kappa, temperature)
        exact = evaluate(policy, model, gamma).sigma_swa
        visits = occupancy(policy, model, gamma)[..., None] * policy.pi
        for form in DELTA_FORMS:
            sigma = variance_fixed_point(policy, model, gamma, form)
            err = np.abs(sigma - exact)
            rows.append(
                {
                    "policy": name,
                    "form": form,
                    "max_abs_error": float(err.max()),
                    "max_relative_error": float(err.max() / exact.max()),
                    "weighted_relative_error": float((visits * err).sum() / (visits * exact).sum()),
                }
            )
    return rows


def gradient_rows(
    model: TabularModel,
    policies: dict[str, Params],
    temperature: float,
    gamma: float,
    psis: tuple[float, ...],
) -> list[dict[str, Any]]:
    """Cosine of the paper's direction with the true gradient, per policy, psi and group."""
    rows = []
    for name, p in policies.items():
        for psi in psis:
            table = psi_table(psi, model.n_states, p.nu.shape[1])
            for group, r in compare_directions(p, temperature, model, gamma, table).items():
                rows.append(
                    {
                        "policy": name,
                        "psi": psi,
                        "group": group,
                        **r,
                        "norm_ratio": r["paper_norm"] / r["true_norm"]
                        if r["true_norm"] > 0
                        else float("nan"),
                    }
                )
    return rows


def theory_check(
    partly: int = 100,
    trained: int = 2000,
    seed: int = 0,
    psis: tuple[float, ...] = (0.0, 0.1),
    echo: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Print and return the Theorem 1 table and the gradient-check table."""
    cfg = SOCConfig(psi=0.1)
    model, policies = four_rooms_policies(partly, trained, seed, cfg)
    t1 = theorem1_rows(model, policies, cfg.temperature, cfg.gamma)
    echo(
        f"Theorem 1 on {ENV} (gamma {cfg.gamma}, T {cfg.temperature}): sigma(z,a) from the "
        "variance Bellman equation with each form of delta, against the exact variance"
    )
    echo(f"{'policy':16s} {'form':11s} {'max |err|':>11s} {'max rel':>9s} {'weighted rel':>13s}")
    for r in t1:
        echo(
            f"{r['policy']:16s} {r['form']:11s} {r['max_abs_error']:11.3g} "
            f"{r['max_relative_error']:9.3g} {r['weighted_relative_error']:13.3g}"
        )
    grads = gradient_rows(model, policies, cfg.temperature, cfg.gamma, psis)
    echo("")
    echo(
        "Gradient check: the paper's expected update (Theorems 2-4) against dJ/dTheta of the "
        "exact J = E_d[Q - psi sigma] (autodiff)"
    )
    echo(
        f"{'policy':16s} {'psi':>5s} {'group':6s} {'cosine':>9s} {'|paper|':>10s} "
        f"{'|true|':>10s} {'ratio':>7s}"
    )
    for r in grads:
        echo(
            f"{r['policy']:16s} {r['psi']:5.2f} {r['group']:6s} {r['cosine']:9.4f} "
            f"{r['paper_norm']:10.3g} {r['true_norm']:10.3g} {r['norm_ratio']:7.3f}"
        )
    echo("(cosine nan: both vectors are at round-off level, all options being equal)")
    result = {
        "env": ENV,
        "partly_trained_episodes": partly,
        "trained_episodes": trained,
        "seed": seed,
        "theorem1": t1,
        "gradient": grads,
    }
    echo(json.dumps({"theorem1": len(t1), "gradient": len(grads)}))
    return result
