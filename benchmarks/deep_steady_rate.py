"""Steady training rate of Safe-PPOC's default configuration, in one process.

Run: ``python benchmarks/deep_steady_rate.py [LABEL]``; with ``PYTHONPATH=TREE/src`` it measures
another checkout of the code, so two versions can be compared in one command::

    for tree in OLD NEW OLD NEW; do
        PYTHONPATH=$tree/src python benchmarks/deep_steady_rate.py $tree
    done

One thread; Hopper-v5, psi 0.1, 2 options, a 1M-step configuration (the compiled update by
default); one update as warm-up (it holds any compilation), then 8 timed updates; and the
time of one call of the acting copy of the network (``NumpyHeads``) on one observation.
"""

from __future__ import annotations

import sys
import time

import torch


def main() -> None:
    torch.set_num_threads(1)
    from safeoc.deep.networks import NumpyHeads
    from safeoc.deep.ppoc import PPOCConfig, SafePPOC

    label = sys.argv[1] if len(sys.argv) > 1 else "safeoc"
    agent = SafePPOC(PPOCConfig(env="Hopper-v5", psi=0.1, n_options=2, total_steps=1_000_000))
    start = time.perf_counter()
    agent.learn(agent.collect())
    first = time.perf_counter() - start
    rollout = update = 0.0
    for _ in range(8):
        start = time.perf_counter()
        ro = agent.collect()
        middle = time.perf_counter()
        agent.learn(ro)
        rollout, update = rollout + middle - start, update + time.perf_counter() - middle
    heads, obs = NumpyHeads(agent.net), agent.obs
    for _ in range(1000):
        heads(obs)
    start = time.perf_counter()
    for _ in range(20_000):
        heads(obs)
    per_call = (time.perf_counter() - start) / 20_000 * 1e6
    steady = 8 * 2048 / (rollout + update)
    print(
        f"{label}: acting copy {per_call:.1f} us per call; first update {first:.2f} s; "
        f"steady {steady:,.0f} steps/s (rollout {rollout / 8:.3f} s, "
        f"update {update / 8:.3f} s per 2048 steps)"
    )


if __name__ == "__main__":
    main()
