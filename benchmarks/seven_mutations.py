"""The seven wrong Safe-PPOC formulas a review found that the old deep tests let pass: each is
applied to a copy of the source tree and the deep-algorithm tests must fail on it.

    python benchmarks/seven_mutations.py            # about 2 minutes on 2 cores

Prints one line per change (killed = the tests failed, as they must) and a JSON last line.
Exits 1 if any change survives.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ["tests/test_deep_advantages.py", "tests/test_deep_exact.py", "tests/test_deep.py"]
SELECT = "not cartpole and not resume and not reproduce and not evaluate and not cli_train"

# (what the change does, file, the right text, the wrong text)
CHANGES = [
    (
        "option advantage without its Q - V term",
        "src/safeoc/returns.py",
        '"adv_option": (a_q + q_t - v_t) - psi',
        '"adv_option": (a_q) - psi',
    ),
    (
        "psi's sign flipped in the intra-option advantage",
        "src/safeoc/returns.py",
        '"adv": a_q - psi * a_sigma,',
        '"adv": a_q + psi * a_sigma,',
    ),
    (
        "psi's sign flipped in the termination advantage",
        "src/safeoc/deep/ppoc.py",
        "return u, sigma_u, a_q - self.cfg.psi * a_sigma",
        "return u, sigma_u, a_q + self.cfg.psi * a_sigma",
    ),
    (
        "one gradient-clip group for all heads",
        "src/safeoc/deep/ppoc.py",
        "self.clip_groups = (self.net.other_parameters(), self.net.variance_parameters())",
        "self.clip_groups = (list(self.net.parameters()),)",
    ),
    (
        "gamma instead of gamma^2 in the sigma GAE",
        "src/safeoc/returns.py",
        "a_sigma = gae(delta_bar, gamma**2 * live, lambda_, cut_t)",
        "a_sigma = gae(delta_bar, gamma * live, lambda_, cut_t)",
    ),
    (
        "the next value taken at s_t instead of s_{t+1}",
        "src/safeoc/returns.py",
        "q_next = np.where(inside, np.roll(q_t, -1, axis=0), u_next)",
        "q_next = np.where(inside, q_t, u_next)",
    ),
    (
        "the Q return without its + Q",
        "src/safeoc/returns.py",
        '"ret_q": a_q + q_t,',
        '"ret_q": a_q,',
    ),
]


def run_tests(tree: Path) -> tuple[bool, float]:
    """Run the deep tests against the source in ``tree``; True if they all passed."""
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    start = time.perf_counter()
    command = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider"]
    proc = subprocess.run(
        [*command, "-k", SELECT, *TESTS],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
    )
    return proc.returncode == 0, time.perf_counter() - start


def main() -> int:
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        for part in ("src", "tests", "pyproject.toml"):
            src = ROOT / part
            (shutil.copytree if src.is_dir() else shutil.copy)(src, tree / part)
        passed, seconds = run_tests(tree)
        print(f"{'unchanged source':52s} {'passes' if passed else 'FAILS'} ({seconds:.0f} s)")
        if not passed:
            print("the tests fail on the unchanged source: nothing to measure")
            return 1
        for what, rel, right, wrong in CHANGES:
            path = tree / rel
            text = path.read_text()
            if text.count(right) != 1:
                print(f"{what}: the right text is not found once in {rel}; update this script")
                return 1
            path.write_text(text.replace(right, wrong))
            try:
                passed, seconds = run_tests(tree)
            finally:
                path.write_text(text)
            verdict = "SURVIVED" if passed else "killed"
            print(f"{what:52s} {verdict} ({seconds:.0f} s)")
            results.append({"change": what, "killed": not passed})
    killed = sum(r["killed"] for r in results)
    print(json.dumps({"changes": len(results), "killed": killed, "results": results}))
    return 0 if killed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
