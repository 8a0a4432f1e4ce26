"""Choose the softmax temperature T: final performance of OC and Safe OC over T and bootstrap.

Run: ``python benchmarks/temperature_sweep.py [--trials 20] [--episodes 2000]``. For every
bootstrap (greedy = the paper's max/min, expected = under mu), T and psi in {0, 0.1} it trains
on FrozenFourRooms (seed 0) and prints, over the last 200 episodes: mean return, mean discounted
return, the std across trials of the per-trial mean return, mean length and the share of steps
spent in frozen cells. The last line is JSON with every row.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym

import safeoc  # noqa: F401
from safeoc.tabular.engine import CompiledModel, run_trials
from safeoc.tabular.soc import SOCConfig, SOCTables, psi_table, trial_generators


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--temperatures", type=float, nargs="+", default=[1.0, 0.5, 0.2, 0.05])
    args = parser.parse_args()
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    model = env.model()
    compiled = CompiledModel.from_model(model, env.frozen_states)
    rows = []
    print("bootstrap    T   psi  return  disc.return  std_across  length  frozen_share  seconds")
    for bootstrap in ("greedy", "expected"):
        for temperature in args.temperatures:
            for psi in (0.0, 0.1):
                cfg = SOCConfig(psi=psi, temperature=temperature, bootstrap=bootstrap)
                tables = SOCTables.initial(model.n_states, model.n_actions, cfg, args.trials)
                start = time.perf_counter()
                metrics, _ = run_trials(
                    tables,
                    psi_table(psi, model.n_states, cfg.n_options),
                    cfg,
                    compiled,
                    trial_generators(0, args.trials),
                    args.episodes,
                    500,
                )
                last = metrics[:, -200:]
                row = {
                    "bootstrap": bootstrap,
                    "temperature": temperature,
                    "psi": psi,
                    "return": float(last[:, :, 0].mean()),
                    "discounted_return": float(last[:, :, 1].mean()),
                    "std_across_trials": float(last[:, :, 0].mean(axis=1).std()),
                    "length": float(last[:, :, 2].mean()),
                    "frozen_share": float(last[:, :, 5].sum() / last[:, :, 2].sum()),
                    "seconds": time.perf_counter() - start,
                }
                rows.append(row)
                print(
                    f"{bootstrap:9s} {temperature:5.2f} {psi:4.1f} {row['return']:7.2f} "
                    f"{row['discounted_return']:12.2f} {row['std_across_trials']:11.2f} "
                    f"{row['length']:7.1f} {row['frozen_share']:13.3f} {row['seconds']:8.1f}",
                    flush=True,
                )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
