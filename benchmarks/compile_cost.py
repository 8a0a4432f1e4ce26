"""What the first compiled run costs: each compiler's run with its compiled update cached, on a
fresh machine, and with settings the cache has not seen.

Run: ``python benchmarks/compile_cost.py [--env Hopper-v5] [--updates 40]``. Every run is the
default 1M-step command ``safeoc train deep --env ENV --psi PSI --options 2 --compiler C``
stopped after ``--updates`` updates, one whole process on one thread, timed from its start to
its end. For each compiler (``torch``: torch.compile in every process; ``aot``, the default:
the update compiled ahead of time into a cached package, which a run that does not find it
builds in a child process and waits for before its first update; ``aot-eager``: the same with
``--compile-start eager``, the run updating eagerly while the package is built):

- warm: psi 0.1 after an untimed run of the same command, so the compiled update is cached;
- fresh machine: psi 0.1 with an empty compile cache (``TORCHINDUCTOR_CACHE_DIR`` a new
  temporary folder: no compiled code, no remembered CPU probe);
- new psi: a psi no run has used (0.1 plus a nonce), in the warm cache: what a user trying a
  new psi pays (psi acts on the advantages, outside the update's graph);
- new loss weight: a value function weight no run has used (``--vf-coef`` 0.5 plus a nonce),
  in the warm cache: a setting inside the update's graph, so a new graph to compile.

Each new value leaves its compiled update in the compile cache (some MB).

Prints each run's wall time, its first update (rollout and update), the update from which an
``aot`` run ran its package (``aot_update`` in progress.csv), and what each cold run lost
against the warm run of its compiler. The last line is JSON. A child build a run left under
way is waited for before the next run starts, so that no build runs beside a timing.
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

COMPILERS = ("torch", "aot", "aot-eager")
FLAGS = {
    "torch": ["--compiler", "torch"],
    "aot": ["--compiler", "aot"],
    "aot-eager": ["--compiler", "aot", "--compile-start", "eager"],
}


def timed_run(
    env: str, compiler: str, updates: int, cache: str | None, psi: float = 0.1, vf: float = 0.5
) -> dict:
    """One whole training process: its wall time and what its progress.csv says."""
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        command = [sys.executable, "-m", "safeoc.cli", "train", "deep", "--env", env]
        command += ["--psi", repr(psi), "--vf-coef", repr(vf), "--options", "2"]
        command += FLAGS[compiler]
        command += ["--max-updates", str(updates), "--out", str(run)]
        command += ["--no-progress", "--no-tensorboard"]
        environ = {**os.environ, "OMP_NUM_THREADS": "1"}
        if cache is not None:
            environ["TORCHINDUCTOR_CACHE_DIR"] = cache
        start = time.perf_counter()
        subprocess.run(command, env=environ, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        with (run / "progress.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
    wait_for_builds()
    first = float(rows[0]["rollout_seconds"]) + float(rows[0]["update_seconds"])
    package_from = next(
        (int(r["update"]) for r in rows if float(r.get("aot_update") or 0.0) == 1.0), None
    )
    return {"wall_s": round(wall, 2), "first_update_s": round(first, 2), "aot_from": package_from}


def wait_for_builds() -> None:
    """Until no ``python -m safeoc.deep.aot_build`` child of an earlier run is left."""
    builds = ["pgrep", "-f", "safeoc.deep.aot_build"]
    while subprocess.run(builds, capture_output=True).returncode == 0:
        time.sleep(1.0)


def describe(name: str, result: dict, warm: dict | None) -> str:
    line = f"{name:36s} {result['wall_s']:6.1f} s (first update {result['first_update_s']:5.1f} s)"
    if result["aot_from"] is not None:
        line += f", the package from update {result['aot_from']}"
    if warm is not None:
        line += f"; lost {result['wall_s'] - warm['wall_s']:+.1f} s against warm"
    return line


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--compilers", nargs="+", choices=COMPILERS, default=list(COMPILERS))
    args = parser.parse_args()
    results: dict[str, dict] = {}
    for compiler in args.compilers:
        nonce = (time.time_ns() // 1000) % 100_000 * 1e-9  # values no earlier run has used
        timed_run(args.env, compiler, args.updates, None)  # fills the cache
        warm = results[f"{compiler} warm"] = timed_run(args.env, compiler, args.updates, None)
        print(describe(f"{compiler}, warm", warm, None), flush=True)
        with tempfile.TemporaryDirectory() as cache:
            fresh = timed_run(args.env, compiler, args.updates, cache)
        results[f"{compiler} fresh machine"] = fresh
        print(describe(f"{compiler}, fresh machine", fresh, warm), flush=True)
        psi = 0.1 + nonce
        new = timed_run(args.env, compiler, args.updates, None, psi=psi)
        results[f"{compiler} new psi"] = new
        print(describe(f"{compiler}, new psi ({psi!r})", new, warm), flush=True)
        vf = 0.5 + nonce
        new = timed_run(args.env, compiler, args.updates, None, vf=vf)
        results[f"{compiler} new loss weight"] = new
        print(describe(f"{compiler}, new vf_coef ({vf!r})", new, warm), flush=True)
    print(json.dumps({"env": args.env, "updates": args.updates, "runs": results}))


if __name__ == "__main__":
    main()
