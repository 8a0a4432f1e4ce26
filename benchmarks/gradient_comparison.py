"""Paper update (Theorems 2-4) vs the true gradient of J = E_d[Q - psi sigma] on four rooms.

Run: ``python benchmarks/gradient_comparison.py [--trials 20] [--episodes 2000] [--psi 0.1]``.
Each variant trains on FrozenFourRooms (seed 0); the final policies are evaluated exactly:
J (the objective), the mean over start states of the mean and of the variance of the return
(first option from mu), and the share of steps in frozen cells over the last 200 episodes.
Numbers are means over trials with the std across trials. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

import safeoc  # noqa: F401
from safeoc.tabular.engine import CompiledModel, run_trials
from safeoc.tabular.exact import OptionPolicy, evaluate
from safeoc.tabular.soc import SOCConfig, SOCTables, psi_table, trial_generators

VARIANTS = {
    "option-critic (psi=0)": dict(psi=0.0),
    "paper, greedy bootstrap": dict(),
    "paper, expected bootstrap": dict(bootstrap="expected"),
    "paper, expected + total sigma": dict(bootstrap="expected", sigma_target="total"),
    "true gradient": dict(
        bootstrap="expected", sigma_target="total", gradient="true", kappa_at_start=True
    ),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--psi", type=float, default=0.1)
    parser.add_argument("--temperature", type=float, default=0.5)
    args = parser.parse_args()
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    model = env.model()
    compiled = CompiledModel.from_model(model, env.frozen_states)
    starts = np.flatnonzero(model.start > 0)
    rows = []
    print(
        f"{'variant':32s} {'J':>14s} {'mean return':>14s} {'variance':>16s} {'frozen':>7s} "
        f"{'s':>5s}"
    )
    for name, overrides in VARIANTS.items():
        cfg = SOCConfig(**{"psi": args.psi, "temperature": args.temperature, **overrides})
        tables = SOCTables.initial(model.n_states, model.n_actions, cfg, trials=args.trials)
        start = time.perf_counter()
        metrics, _ = run_trials(
            tables,
            psi_table(cfg.psi, model.n_states, cfg.n_options),
            cfg,
            compiled,
            trial_generators(0, args.trials),
            args.episodes,
            500,
        )
        seconds = time.perf_counter() - start
        policy = OptionPolicy.from_tables(tables.theta, tables.nu, tables.kappa, cfg.temperature)
        values = evaluate(policy, model, cfg.gamma)
        mean = values.start_mean[:, starts].mean(axis=1)
        var = values.start_var[:, starts].mean(axis=1)
        J = mean - args.psi * np.einsum("s,bsw,bsw->b", model.start, policy.mu, values.sigma_sw)
        last = metrics[:, -200:]
        frozen = float(last[:, :, 5].sum() / last[:, :, 2].sum())
        row = {
            "variant": name,
            "J": float(J.mean()),
            "J_std": float(J.std()),
            "mean_return": float(mean.mean()),
            "mean_return_std": float(mean.std()),
            "variance": float(var.mean()),
            "variance_std": float(var.std()),
            "frozen_share": frozen,
            "seconds": seconds,
        }
        rows.append(row)
        print(
            f"{name:32s} {J.mean():7.2f}+-{J.std():5.2f} {mean.mean():7.2f}+-{mean.std():5.2f} "
            f"{var.mean():8.1f}+-{var.std():6.1f} {frozen:7.3f} {seconds:5.1f}",
            flush=True,
        )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
