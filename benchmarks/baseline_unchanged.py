"""Are the Fig. 5 paths of this tree the same, bit for bit, as an older commit's?

Run: ``python benchmarks/baseline_unchanged.py COMMIT [--env Hopper-v5] [--updates 3]``. Trains
PPOC (psi 0, 2 options), PPO (1 option) and Safe-PPOC with the paper's variance target at psi 1
(the psi of Fig. 5's committed Safe-PPOC runs), seed 0, the default 1M-step configuration (so
the compiled update) for ``--updates`` updates, once with this tree and once with a git
worktree of COMMIT, each in its own process on one thread, and compares every column the two
``progress.csv`` files share (timings left out) for exact equality. The paper's variance target
is passed where the tree knows the setting, since PPOC's logged variance critic follows it, and
so is ``--compiler torch`` (the path of the committed runs, whatever the default compiler).

Reusing runs trained at COMMIT as the baseline of a new arm is sound when this prints "same"
for PPOC and PPO; "same" for Safe-PPOC says that a Safe-PPOC run retrained here (the arm
checks of ``reproduce mujoco``) is what COMMIT trains here. The committed runs
themselves may still differ in the last digits where they were trained on another machine
(another CPU's floating-point kernels).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
TIMINGS = {"steps_per_second", "rollout_seconds", "update_seconds"}


def train(
    src: Path,
    out: Path,
    env: str,
    options: int,
    psi: float,
    updates: int,
    target: bool,
    compiler: bool,
) -> pd.DataFrame:
    command = [sys.executable, "-m", "safeoc.cli", "train", "deep", "--env", env, "--psi", str(psi)]
    command += ["--options", str(options), "--seed", "0", "--max-updates", str(updates)]
    command += ["--out", str(out), "--no-progress", "--no-tensorboard"]
    command += ["--variance-target", "td"] if target else []
    command += ["--compiler", "torch"] if compiler else []
    environ = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"}
    subprocess.run(command, check=True, env=environ, stdout=subprocess.DEVNULL, cwd=out.parent)
    return pd.read_csv(out / "progress.csv")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("commit")
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--updates", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old"
        subprocess.run(
            ["git", "worktree", "add", "-q", str(old), args.commit], cwd=ROOT, check=True
        )
        try:
            sources = (old / "src" / "safeoc" / "deep").glob("*.py")
            texts = [f.read_text() for f in sources]
            knows_target = any("variance_target" in text for text in texts)
            knows_compiler = any("compiler: Literal" in text for text in texts)
            cases = ((2, 0.0, "PPOC"), (1, 0.0, "PPO"), (2, 1.0, "Safe-PPOC (td, psi 1)"))
            for options, psi, name in cases:
                a, b = (
                    train(
                        src,
                        Path(tmp) / f"{tag}{options}_{psi}",
                        args.env,
                        options,
                        psi,
                        args.updates,
                        tag == "new" or knows_target,
                        tag == "new" or knows_compiler,
                    )
                    for tag, src in (("new", ROOT / "src"), ("old", old / "src"))
                )
                shared = [c for c in a.columns if c in b.columns and c not in TIMINGS]
                differ = [c for c in shared if not a[c].equals(b[c])]
                verdict = "same" if not differ else f"DIFFERENT in {differ}"
                print(
                    f"{name} on {args.env}, {args.updates} updates, "
                    f"{len(shared)} columns: {verdict}"
                )
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=ROOT, check=True)


if __name__ == "__main__":
    main()
