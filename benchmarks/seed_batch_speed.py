"""Many seeds in one process (``safeoc train deep --seeds``) against the same seeds run as
separate processes, one thread each.

Run: ``python benchmarks/seed_batch_speed.py [--task fourrooms|hopper|minatar] [--seeds 10]
[--compile auto] [--updates 3 6] [--workers 1]``. Whole processes, timed from start (imports
included) to end:

- batched: ``safeoc train deep --seeds a-b --max-updates U``, the seeds split into ``--workers``
  batches run at the same time (one: all seeds in one process);
- separate: ``safeoc train deep --seed K --max-updates U`` for K = 0 .. S-1, ``--workers`` at a
  time (one: one after another).

Each is run for two lengths U1 < U2 updates; the marginal time of one update of all S seeds is
(t(U2) - t(U1)) / (U2 - U1), so start-up and environment creation cancel (as in
``benchmarks/deep_speed.py``); a one-update run of each kind first fills the compile caches (the
batch's torch.compile graph, of the same number of seeds; the separate runs' package), so no
timed run compiles more than the other of its kind. Prints both marginal rates in environment
steps per second (all seeds together), their ratio (batched / separate), and each process's
peak memory (RSS). Tasks: ``fourrooms`` (safeoc/FrozenFourRooms-v0 with the settings of
src/safeoc/experiments/fourrooms_deep.toml), ``hopper`` (Hopper-v5) and ``minatar`` (MinAtar
Breakout, its CNN trunks), the last two with the project defaults. ``--compile``: ``on``,
``off`` or ``auto`` (the task's own setting).

``--scaling 1 2 5 10 20 [--plot PATH]``: instead, one batch of each size S alone, its marginal
rate and peak memory against one separate run of one seed (a markdown table, and a figure of
both against S). The last line is JSON.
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
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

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
    "minatar": ["--env", "MinAtar/Breakout-v1", "--psi", "0.1", "--options", "2"],
}
# The settings each task runs with: the four rooms as fourrooms_deep (eager), the others the
# project's defaults for their 1M-step runs (compiled).
EXPERIMENT_COMPILE = {"fourrooms": "off", "hopper": "on", "minatar": "on"}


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


def run_all(jobs: list[list[str]], workers: int) -> tuple[float, float]:
    """Wall seconds of ``jobs`` (``safeoc`` argument lists) run ``workers`` at a time, and the
    largest peak RSS (MiB) of one of them."""
    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        peaks = [peak for _, peak in pool.map(run, jobs)]
    return time.perf_counter() - start, max(peaks)


def command(base: list[str], updates: int, out: Path) -> list[str]:
    """``safeoc train deep`` of the task for ``updates`` updates into ``out`` (no seed yet)."""
    quiet = ["--overwrite", "--no-progress", "--no-tensorboard"]
    return ["train", "deep", *base, "--max-updates", str(updates), "--out", str(out), *quiet]


def batched(
    base: list[str], seeds: int, updates: int, out: Path, workers: int = 1
) -> tuple[float, float]:
    """The seeds as ``workers`` seed batches (contiguous seed ranges), run at the same time."""
    ranges = [list(part) for part in split(list(range(seeds)), workers)]
    jobs = [
        [*command(base, updates, out / f"batch_{r[0]}"), "--seeds", f"{r[0]}-{r[-1]}"]
        for r in ranges
    ]
    return run_all(jobs, workers)


def separate(
    base: list[str], seeds: int, updates: int, out: Path, workers: int = 1
) -> tuple[float, float]:
    """One process per seed, ``workers`` at a time."""
    jobs = [
        [*command(base, updates, out / f"seed_{seed}"), "--seed", str(seed)]
        for seed in range(seeds)
    ]
    return run_all(jobs, workers)


def split(items: list[int], parts: int) -> list[list[int]]:
    """``items`` in ``parts`` contiguous runs of near-equal length."""
    size, extra = divmod(len(items), parts)
    cuts = [k * size + min(k, extra) for k in range(parts + 1)]
    return [items[cuts[k] : cuts[k + 1]] for k in range(parts) if cuts[k + 1] > cuts[k]]


def marginal(
    how: Callable[..., tuple[float, float]],
    base: list[str],
    seeds: int,
    updates: tuple[int, int],
    out: Path,
    workers: int = 1,
) -> dict[str, object]:
    """The marginal rate (environment steps per second, all seeds) of ``how`` from two run
    lengths, after a one-update warm-up of the same shape (it fills the compile caches), and the
    steady rate from the long run's logs (``steady_rate``)."""
    warm_seeds = seeds if how is batched else min(seeds, workers)
    how(base, warm_seeds, 1, out / "warm-up", workers)
    short, long = updates
    t_short, _ = how(base, seeds, short, out / "short", workers)
    t_long, peak = how(base, seeds, long, out / "long", workers)
    if t_long <= t_short:
        raise SystemExit(f"{long} updates took no longer than {short}; rerun on a quieter machine")
    rate = 2048 * seeds * (long - short) / (t_long - t_short)
    return {
        "seconds": [t_short, t_long],
        "steps_per_s": rate,
        "steady_steps_per_s": steady_rate(out / "long", workers),
        "peak_mib": peak,
    }


def steady_rate(out: Path, workers: int) -> float:
    """Steps per second of all seeds from the training logs of the runs in ``out``: per
    process, the steps of every update after the first over their logged rollout and update
    seconds (start-up, the first update and teardown left out); the mean rate of a process
    times ``workers`` (the processes that ran at once)."""
    steps = seconds = 0.0
    for process in sorted(p for p in out.iterdir() if p.is_dir()):
        logs = sorted(process.glob("seed_*/progress.csv")) or [process / "progress.csv"]
        with logs[0].open() as handle:
            rows = list(csv.DictReader(handle))[1:]
        steps += 2048 * len(logs) * len(rows)
        seconds += sum(float(r["rollout_seconds"]) + float(r["update_seconds"]) for r in rows)
    return workers * steps / seconds


def compare(a: argparse.Namespace, base: list[str], tmp: Path) -> dict[str, object]:
    """Batched against separate runs, ``a.workers`` processes at a time."""
    result: dict[str, Any] = {"workers": a.workers}
    for name, how in (("batched", batched), ("separate", separate)):
        row = marginal(how, base, a.seeds, a.updates, tmp / name, a.workers)
        result[name] = row
        t_short, t_long = row["seconds"]  # type: ignore[misc]
        print(
            f"{name} ({a.workers} at a time): {t_short:.1f} s ({a.updates[0]} updates), "
            f"{t_long:.1f} s ({a.updates[1]}); marginal {row['steps_per_s']:,.0f} steps/s of "
            f"all {a.seeds} seeds (steady, from the logs: {row['steady_steps_per_s']:,.0f}); "
            f"peak RSS {row['peak_mib']:.0f} MiB a process"
        )
    batch, alone = result["batched"], result["separate"]
    result["ratio"] = batch["steps_per_s"] / alone["steps_per_s"]
    result["steady_ratio"] = batch["steady_steps_per_s"] / alone["steady_steps_per_s"]
    print(
        f"batched / separate: {result['ratio']:.2f}x marginal, {result['steady_ratio']:.2f}x steady"
    )
    return result


def scaling(a: argparse.Namespace, base: list[str], tmp: Path) -> dict[str, object]:
    """Throughput and memory of one batch of S seeds for each S of ``a.scaling``, against one
    separate run of one seed; a markdown table and, with ``--plot``, a figure."""
    alone: dict[str, Any] = marginal(separate, base, 1, a.updates, tmp / "alone")
    rows = []
    print(
        "| seeds | steps/s of all seeds, marginal (steady) | x one separate run, marginal "
        "(steady) | peak RSS MiB | (peak - one run's) / seeds, MiB |"
    )
    print("|---|---|---|---|---|")
    for seeds in a.scaling:
        row: dict[str, Any] = marginal(batched, base, seeds, a.updates, tmp / f"batch_{seeds}")
        row["per_seed_mib"] = (row["peak_mib"] - alone["peak_mib"]) / seeds
        rows.append({"seeds": seeds, **row})
        speed = row["steps_per_s"] / alone["steps_per_s"]
        steady = row["steady_steps_per_s"] / alone["steady_steps_per_s"]
        print(
            f"| {seeds} | {row['steps_per_s']:,.0f} ({row['steady_steps_per_s']:,.0f}) | "
            f"{speed:.2f} ({steady:.2f}) | {row['peak_mib']:.0f} | {row['per_seed_mib']:.0f} |"
        )
    print(
        f"one separate run: {alone['steps_per_s']:,.0f} steps/s marginal "
        f"({alone['steady_steps_per_s']:,.0f} steady), peak RSS {alone['peak_mib']:.0f} MiB"
    )
    if a.plot:
        plot_scaling(Path(a.plot), a.task, rows, alone)
    return {"alone": alone, "scaling": rows}


def plot_scaling(path: Path, task: str, rows: list[dict[str, Any]], alone: dict[str, Any]) -> None:
    """Steady throughput and peak memory of a batch against S, one separate run beside."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = [r["seeds"] for r in rows]
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.4))
    left.plot(seeds, [r["steady_steps_per_s"] for r in rows], "o-", label="one batch of S seeds")
    left.plot(seeds, [alone["steady_steps_per_s"]] * len(seeds), "--", label="separate runs")
    left.set(xlabel="seeds S", ylabel="steps/s, all seeds", title=f"{task}: steady throughput")
    left.legend()
    right.plot(seeds, [r["peak_mib"] for r in rows], "o-", label="one batch of S seeds")
    right.plot(seeds, [alone["peak_mib"]] * len(seeds), "--", label="one separate run")
    right.set(xlabel="seeds S", ylabel="peak RSS (MiB)", title="memory of the process")
    right.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=list(TASKS), default="fourrooms")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--compile", choices=["on", "off", "auto"], default="auto")
    parser.add_argument("--updates", type=int, nargs=2, default=[3, 6])
    parser.add_argument("--workers", type=int, default=1, help="processes at a time (cores)")
    parser.add_argument("--scaling", type=int, nargs="+", help="batch sizes S to measure alone")
    parser.add_argument("--plot", help="with --scaling: where the figure goes")
    a = parser.parse_args()
    if a.updates[0] >= a.updates[1] or a.updates[0] < 1:
        parser.error(f"--updates needs 1 <= U1 < U2, got {a.updates}")
    if a.workers < 1 or a.seeds < a.workers:
        parser.error(f"--workers must be in [1, --seeds], got {a.workers}")
    compile_ = EXPERIMENT_COMPILE[a.task] if a.compile == "auto" else a.compile
    base = [*TASKS[a.task], "--compile" if compile_ == "on" else "--no-compile"]
    result: dict[str, object] = {"task": a.task, "seeds": a.seeds, "compile": compile_}
    with tempfile.TemporaryDirectory() as tmp:
        result |= scaling(a, base, Path(tmp)) if a.scaling else compare(a, base, Path(tmp))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
