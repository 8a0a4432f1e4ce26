"""Where a Safe-PPOC run's start-up goes, stage by stage, in one fresh process.

Run: ``python benchmarks/startup_profile.py [--env Hopper-v5] [--steps 40960]``. One thread.
Each stage is timed on its own, in the order ``safeoc train deep`` meets them:

- interpreter: from the process's start (its /proc start time) to this script's first line;
- import safeoc.cli (gymnasium, numpy, the command line);
- import safeoc.deep.training (torch, numba, the trainer);
- environment: ``make_envs`` for the run's environments (MuJoCo's model compile);
- agent: the rest of ``SafePPOC(cfg)`` (network, optimiser, normalisers, the first reset);
- first step: the first ``SafePPOC.act`` (the compiled acting kernel's load from Numba's cache)
  and one environment step;
- torch._dynamo: importing the compiler (only runs that compile their update need it).

The last line is JSON. Compare with ``deep_speed.py --short``, which times whole processes.
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402


def process_age() -> float:
    """Seconds since this process started (Linux: /proc/self/stat's start time)."""
    with open("/proc/self/stat") as f:
        start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
    with open("/proc/uptime") as f:
        uptime = float(f.read().split()[0])
    return uptime - start_ticks / os.sysconf("SC_CLK_TCK")


def main() -> None:
    interpreter = process_age() - (time.perf_counter() - T0)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=40_960)
    args = parser.parse_args()
    stages: dict[str, float] = {"interpreter": interpreter}

    def stage(name: str, start: float) -> float:
        now = time.perf_counter()
        stages[name] = now - start
        return now

    t = time.perf_counter()
    import safeoc.cli  # noqa: F401

    t = stage("import safeoc.cli", t)
    import torch

    from safeoc.deep.config import PPOCConfig
    from safeoc.deep.envs import make_envs
    from safeoc.deep.ppoc import SafePPOC
    from safeoc.deep.training import train_deep  # noqa: F401

    torch.set_num_threads(1)
    t = stage("import safeoc.deep.training", t)
    cfg = PPOCConfig(env=args.env, psi=0.1, total_steps=args.steps)
    envs = make_envs(cfg.env, cfg.num_envs, cfg.subprocess_envs, cfg.env_kwargs)
    envs.close()
    t = stage("environment", t)
    agent = SafePPOC(cfg)
    t = stage("agent", t)
    step = agent.act(agent.acting_heads(), agent.obs)
    agent.envs.step(step["action"])
    t = stage("first step", t)
    import torch._dynamo

    stage("torch._dynamo", t)
    total = sum(stages.values())
    for name, seconds in stages.items():
        print(f"{name:30s} {seconds:6.2f} s  {seconds / total:5.1%}")
    print(f"{'to the first step (no compiler)':30s} {total - stages['torch._dynamo']:6.2f} s")
    print(json.dumps({"env": args.env, "compiled": cfg.compiled, **stages}))


if __name__ == "__main__":
    main()
