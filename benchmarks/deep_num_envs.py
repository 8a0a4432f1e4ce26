"""One Safe-PPOC run on several cores: 2 environments in child processes against 1 environment.

Run: ``python benchmarks/deep_num_envs.py [--env Hopper-v5] [--steps 81920]``. Whole processes
of the default command ``safeoc train deep --env ENV --psi 0.1 --options 2``, one after the
other, each stopped after ``--steps`` environment steps:

- ``--num-envs 1`` (the default: rollouts of 2048 steps, 32 minibatches of 64);
- ``--num-envs 2 --subprocess-envs`` (each environment in its own process; rollouts of 2 x 2048
  steps, 32 minibatches of 128: the update count per environment step halves);
- ``--num-envs 2`` in this process (the same numbers as the previous line, for comparison).

Prints each one's wall time and steady rate (updates after the first, from its log), the
speed-ups against one environment, and a last line of JSON. Meant for a machine with at least
two cores and nothing else running.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

N_STEPS = 2048


def run(env: str, steps: int, extra: list[str]) -> dict[str, float]:
    """Wall seconds and steady steps/s of one whole training process."""
    num_envs = int(extra[extra.index("--num-envs") + 1])
    updates = max(2, steps // (N_STEPS * num_envs))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        command = [sys.executable, "-m", "safeoc.cli", "train", "deep", "--env", env]
        command += ["--psi", "0.1", "--options", "2", "--max-updates", str(updates), *extra]
        command += ["--out", str(out), "--no-progress", "--no-tensorboard"]
        environ = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        start = time.perf_counter()
        subprocess.run(command, check=True, env=environ, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        with (out / "progress.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
    seconds = sum(float(r["rollout_seconds"]) + float(r["update_seconds"]) for r in rows[1:])
    done = N_STEPS * num_envs * updates
    return {
        "steps": done,
        "wall_s": round(wall, 2),
        "steps_per_s": round(done / wall, 1),
        "steady_steps_per_s": round(N_STEPS * num_envs * (len(rows) - 1) / seconds, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=81_920)
    args = parser.parse_args()
    cases = {
        "1 env": ["--num-envs", "1"],
        "2 envs, subprocesses": ["--num-envs", "2", "--subprocess-envs"],
        "2 envs, in process": ["--num-envs", "2"],
    }
    results = {name: run(args.env, args.steps, extra) for name, extra in cases.items()}
    base = results["1 env"]
    for name, r in results.items():
        print(
            f"{name}: {r['steps']} steps in {r['wall_s']:.1f} s ({r['steps_per_s']:,.0f} steps/s), "
            f"steady {r['steady_steps_per_s']:,.0f} steps/s: "
            f"{r['steady_steps_per_s'] / base['steady_steps_per_s']:.2f}x steady, "
            f"{r['steps_per_s'] / base['steps_per_s']:.2f}x whole process"
        )
    print(json.dumps({"env": args.env, "cpu_count": os.cpu_count(), **results}))


if __name__ == "__main__":
    main()
