"""Many seeds in one process (``safeoc train deep --seeds``) against the same seeds run one after
another as separate processes, one thread each.

Run: ``python benchmarks/seed_batch_speed.py [--task fourrooms] [--seeds 10] [--compile auto]
[--updates 3 6]``. Whole processes, timed from start (imports included) to end:

- batched: ``safeoc train deep --seeds 0-(S-1) --max-updates U``;
- separate: ``safeoc train deep --seed K --max-updates U`` for K = 0 .. S-1, one after another.

Each is run for two lengths U1 < U2 updates; the marginal time of one update of all S seeds is
(t(U2) - t(U1)) / (U2 - U1), so start-up and environment creation cancel (as in
``benchmarks/deep_speed.py``); a one-update run of each kind first fills the compile caches (the
batch's torch.compile graph, of the same number of seeds; the separate runs' package), so no
timed run compiles more than the other of its kind. Prints both marginal rates in environment
steps per second (all seeds together), their ratio (batched / separate), and each process's
peak memory (RSS). Tasks:
``fourrooms`` (safeoc/FrozenFourRooms-v0 with the settings of
src/safeoc/experiments/fourrooms_deep.toml) and ``hopper`` (Hopper-v5, the project defaults).
``--compile``: ``on``, ``off`` or ``auto`` (the task's own setting). The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TASKS = {
    "fourrooms": [
        "--env",
        "safeoc/FrozenFourRooms-v0",
        "--options",
        "4",
        "--num-envs",
        "8",
        "--n-steps",
        "256",
        "--no-normalize-obs",
        "--steps",
        "200000",
        "--psi",
        "0.3",
    ],
    "hopper": ["--env", "Hopper-v5", "--psi", "0.1", "--options", "2"],
}
EXPERIMENT_COMPILE = {"fourrooms": "off", "hopper": "on"}  # the settings the task runs with


PEAK = (
    "import resource, sys; from safeoc.cli import main; code = main(sys.argv[1:]); "
    "print('peak', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); "
    "sys.exit(code)"
)


def run(args: list[str]) -> tuple[float, float]:
    """Seconds and peak RSS (MiB) of one ``safeoc`` process."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", PEAK, *args],
        check=True,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    seconds = time.perf_counter() - start
    peak = next(line for line in reversed(done.stderr.splitlines()) if line.startswith("peak"))
    return seconds, int(peak.split()[1]) / 1024


def batched(base: list[str], seeds: int, updates: int, out: Path) -> tuple[float, float]:
    args = ["train", "deep", *base, "--seeds", f"0-{seeds - 1}", "--max-updates", str(updates)]
    return run([*args, "--out", str(out), "--overwrite", "--no-progress", "--no-tensorboard"])


def separate(base: list[str], seeds: int, updates: int, out: Path) -> tuple[float, float]:
    total, peak = 0.0, 0.0
    for seed in range(seeds):
        args = ["train", "deep", *base, "--seed", str(seed), "--max-updates", str(updates)]
        folder = out / f"seed_{seed}"
        seconds, memory = run(
            [*args, "--out", str(folder), "--overwrite", "--no-progress", "--no-tensorboard"]
        )
        total, peak = total + seconds, max(peak, memory)
    return total, peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=list(TASKS), default="fourrooms")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--compile", choices=["on", "off", "auto"], default="auto")
    parser.add_argument("--updates", type=int, nargs=2, default=[3, 6])
    a = parser.parse_args()
    compile_ = EXPERIMENT_COMPILE[a.task] if a.compile == "auto" else a.compile
    base = [*TASKS[a.task], "--compile" if compile_ == "on" else "--no-compile"]
    short, long = a.updates
    steps_per_update = 2048 * a.seeds
    result: dict[str, object] = {"task": a.task, "seeds": a.seeds, "compile": compile_}
    with tempfile.TemporaryDirectory() as tmp:
        for name, how in (("batched", batched), ("separate", separate)):
            warm_seeds = a.seeds if name == "batched" else 1  # the batch's graph has S in it
            how(base, warm_seeds, 1, Path(tmp) / f"{name}_warm-up")  # fills the compile caches
            t_short, _ = how(base, a.seeds, short, Path(tmp) / f"{name}_short")
            t_long, peak = how(base, a.seeds, long, Path(tmp) / f"{name}_long")
            if t_long <= t_short:
                raise SystemExit(f"{name}: {long} updates took no longer than {short}; rerun")
            per_update = (t_long - t_short) / (long - short)
            rate = steps_per_update / per_update
            result[name] = {"seconds": [t_short, t_long], "steps_per_s": rate, "peak_mib": peak}
            print(
                f"{name}: {t_short:.1f} s ({short} updates), {t_long:.1f} s ({long}); "
                f"marginal {rate:,.0f} steps/s of all {a.seeds} seeds; peak RSS {peak:.0f} MiB"
            )
    ratio = result["batched"]["steps_per_s"] / result["separate"]["steps_per_s"]  # type: ignore[index]
    result["ratio"] = ratio
    print(f"batched / separate: {ratio:.2f}x")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
