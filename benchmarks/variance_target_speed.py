"""Safe-PPOC's speed with each variance target and loss, and with the side heads, in one process.

Run: ``python benchmarks/variance_target_speed.py [--env Hopper-v5] [--updates 8]``. One agent
per setting (the default 1M-step configuration, so the compiled update; psi 0.1, 2 options),
all built first and then updated in turn, one update of 2048 steps each per round, so that
whatever else the machine does falls on all of them alike. The first update of each (the
compilation) is left out. Prints the median seconds per update (rollout and learning) of each
setting and its ratio to the paper's target, and a last line of JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from safeoc.deep.ppoc import PPOCConfig, SafePPOC

SETTINGS = {
    "td": {"variance_target": "td"},
    "deviation": {"variance_target": "deviation"},
    "dve": {"variance_target": "dve"},
    "deviation+side heads": {"variance_target": "deviation", "side_variance_heads": True},
    "deviation:gamma": {"variance_target": "deviation", "variance_loss": "gamma"},
    "deviation:beta-nll": {"variance_target": "deviation", "variance_loss": "beta-nll"},
    "deviation+side losses": {"variance_target": "deviation", "side_variance_losses": True},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--updates", type=int, default=8, help="timed updates per setting")
    args = parser.parse_args()
    agents = {
        name: SafePPOC(PPOCConfig(env=args.env, psi=0.1, n_options=2, **kw))
        for name, kw in SETTINGS.items()
    }
    times: dict[str, list[float]] = {name: [] for name in agents}
    for round_ in range(args.updates + 1):
        for name, agent in agents.items():
            start = time.perf_counter()
            agent.learn(agent.collect())
            if round_ > 0:
                times[name].append(time.perf_counter() - start)
    medians = {name: statistics.median(t) for name, t in times.items()}
    base = medians["td"]
    for name, m in medians.items():
        print(f"{name:>22}: {m:.3f} s per update of 2048 steps, {m / base:.3f}x td")
    print(json.dumps({"env": args.env, "updates": args.updates, "seconds": medians}))


if __name__ == "__main__":
    main()
