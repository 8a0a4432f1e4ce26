"""The Monte Carlo oracle (``safeoc check-critic``) on chosen runs of an experiment.

An experiment's reports quote the calibration of each Safe-PPOC arm's variance critic on one
seed: ``check_arms`` checks each run given at its final checkpoint and files the check under
``OUT/arm_checks/RUN/`` (or ``OUT/CHECKS_DIR/RUN/``: ``checks_dir``, for a second set of checks
with other settings): ``critic_check.json`` and ``calibration.png``, as ``check-critic`` writes
them, and ``source.json``, which says which checkpoint was checked. Run folders keep
only their small files once committed; where a run's checkpoint is gone, the run is trained
again from its ``config.json`` into a scratch folder, as the sweep runner trains it, and the
retrained log is compared with the run's: equal means the checkpoint checked is the run's own
(training is deterministic on one machine), and a difference is reported, never hidden.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from safeoc.io import read_json, write_json
from safeoc.runs import RunFolder

CHECKS_DIR = "arm_checks"
SOURCE_FILE = "source.json"  # written last: a check without it is done again
CHECK_SEED = 0  # the oracle's own seed (states drawn, roll-outs)
OWN_CHECKPOINT = "the run's own final checkpoint"
RETRAINED_DIR = "retrained"  # runs trained again for their checkpoint (not committed)


def logged_columns(progress: pd.DataFrame) -> list[str]:
    """The columns of a progress log that training determines (not the clock's)."""
    return [c for c in progress.columns if "seconds" not in c and c != "steps_per_second"]


def unshared_columns(run: Path, copy: Path) -> list[str]:
    """The columns training determines that only one of the two logs has (a run trained by
    an older commit logs fewer diagnostics than today's trainer)."""
    a, b = (set(logged_columns(RunFolder(p).read_progress())) for p in (run, copy))
    return sorted(a ^ b)


def first_difference(run: Path, copy: Path) -> tuple[int, float] | None:
    """Where the two runs' logs first differ in a value training determines, over the columns
    both logs have: the update (1-based row of ``progress.csv``) and the largest relative
    difference in that row (inf where a row is missing); None where they are equal bit for
    bit."""
    a, b = (RunFolder(p).read_progress() for p in (run, copy))
    columns = [c for c in logged_columns(a) if c in set(logged_columns(b))]
    for row in range(min(len(a), len(b))):
        left = a.iloc[row][columns].to_numpy(float)
        right = b.iloc[row][columns].to_numpy(float)
        same = (left == right) | (np.isnan(left) & np.isnan(right))
        if not same.all():
            scale = np.maximum(np.abs(left), np.abs(right))[~same]
            gap = np.abs(left - right)[~same] / np.where(scale > 0, scale, 1.0)
            return row + 1, float(np.nan_to_num(gap, nan=math.inf).max())
    return None if len(a) == len(b) else (min(len(a), len(b)) + 1, math.inf)


def comparison_text(run: Path, copy: Path) -> str:
    """How the retrained copy's log compares with the run's, in words."""
    found = first_difference(run, copy)
    if found is None:
        text = "a retrained copy, its log equal to the run's bit for bit"
    else:
        update, gap = found
        text = (
            f"a retrained copy, whose log differs from the run's from update {update} (by up "
            f"to {gap:.1g} of a value there)"
        )
    unshared = unshared_columns(run, copy)
    if unshared:
        text += f" in the columns both logs have (not in both: {', '.join(unshared)})"
    return text


def retrain(run: Path, copy: Path) -> Path:
    """Train ``run`` again from its ``config.json`` into ``copy`` (resumed where an earlier
    call left a checkpoint there), as the sweep runner trains a run."""
    from safeoc.deep.config import PPOCConfig
    from safeoc.experiments.sweeps import train_deep_run

    cfg = RunFolder(run).load_config(PPOCConfig)
    copy.parent.mkdir(parents=True, exist_ok=True)
    train_deep_run(copy, cfg)
    return copy


def checkpoint_source(run: Path, scratch: Path) -> tuple[Path, str]:
    """The folder whose final checkpoint stands for ``run``'s, and how it came to be."""
    from safeoc.deep.training import TRAINER

    if RunFolder(run).has_checkpoint(TRAINER):
        return run, OWN_CHECKPOINT
    copy = retrain(run, scratch / run.name)
    return copy, comparison_text(run, copy)


def check_arm(
    run: Path,
    out: Path,
    scratch: Path,
    states: int,
    rollouts: int,
    checks_dir: str = CHECKS_DIR,
) -> dict[str, Any]:
    """``check-critic`` on ``run``'s final checkpoint (``checkpoint_source``), filed in
    ``out/checks_dir/RUN``."""
    from safeoc.experiments.critic_check import check_critic

    where = out / checks_dir / run.name
    (where / SOURCE_FILE).unlink(missing_ok=True)  # an earlier check's, until this one is filed
    folder, source = checkpoint_source(run, scratch)
    check_critic(folder, states=states, rollouts=rollouts, seed=CHECK_SEED, out=where)
    write_json(where / SOURCE_FILE, {"run": run.name, "checkpoint": source})
    return read_arm_check(where)


def read_arm_check(where: Path) -> dict[str, Any]:
    """A filed check: its run, which checkpoint, and the oracle's result."""
    return {**read_json(where / "critic_check.json"), **read_json(where / SOURCE_FILE)}


def read_arm_checks(out: Path, checks_dir: str = CHECKS_DIR) -> list[dict[str, Any]]:
    """Every check filed under ``out/checks_dir``, by run name."""
    folder = out / checks_dir
    if not folder.is_dir():
        return []
    found = sorted(p for p in folder.iterdir() if (p / SOURCE_FILE).is_file())
    return [read_arm_check(p) for p in found]


def filed_with(where: Path, states: int, rollouts: int) -> bool:
    """Whether ``where`` holds a finished check at ``states`` x ``rollouts``."""
    if not (where / SOURCE_FILE).is_file():
        return False
    filed = read_json(where / "critic_check.json")["settings"]
    return (filed["states"], filed["rollouts"]) == (states, rollouts)


def check_arms(
    runs: list[Path],
    out: Path,
    scratch: Path,
    states: int = 30,
    rollouts: int = 50,
    workers: int = 1,
    echo: Callable[[str], None] = print,
    checks_dir: str = CHECKS_DIR,
) -> list[dict[str, Any]]:
    """``check_arm`` on each of ``runs`` not checked yet at ``states`` x ``rollouts`` in
    ``out/checks_dir`` (a check filed with other settings is done again), ``workers`` at a
    time (one thread each); the filed checks of all of them."""
    from safeoc.experiments.sweeps import submit, worker_pool

    todo = [r for r in runs if not filed_with(out / checks_dir / r.name, states, rollouts)]
    for run in todo:
        echo(f"check-critic {run.name} ({states} states x {rollouts} roll-outs)")
    if todo:
        with worker_pool(workers) as pool:
            futures = [
                submit(pool, check_arm, r, out, scratch, states, rollouts, checks_dir) for r in todo
            ]
            for run, future in zip(todo, futures, strict=True):
                echo(f"checked {run.name}: {future.result()['checkpoint']}")
    return [read_arm_check(out / checks_dir / r.name) for r in runs]


def arm_check_rows(
    out: Path,
    runs: Sequence[Any],
    envs: Sequence[str],
    first_target: str,
    checks_dir: str = CHECKS_DIR,
) -> list[dict[str, Any]]:
    """The filed checks of ``OUT/checks_dir``, one row per run of ``runs`` (each with
    ``name``, ``env``, ``target`` and ``psi``), in the order of ``envs``, ``first_target``
    first within a task: its task, target and psi, the step checked, which checkpoint, the
    acting head's and the constant predictor's calibration, and Q's squared error over the
    variance."""
    by_name = {r.name: r for r in runs}
    rows = []
    for check in read_arm_checks(out, checks_dir):
        run = by_name.get(check["run"])
        if run is None:
            continue
        variance = check["summary"]["variance"]
        rows.append(
            {
                "run": run.name,
                "env": run.env,
                "target": run.target,
                "psi": run.psi,
                "step": check["global_step"],
                "checkpoint": check["checkpoint"],
                "acting": variance[run.target],
                "constant": variance["constant"],
                "floor": check["summary"]["q_squared_error_over_variance_median"],
                "noise": check["summary"].get("mc_variance_relative_se_median"),
                "states": check["settings"]["states"],
                "rollouts": check["settings"]["rollouts"],
            }
        )
    order = {env: k for k, env in enumerate(envs)}
    rows.sort(key=lambda r: (order.get(r["env"], len(order)), r["target"] != first_target))
    return rows


def number(x: float | None, digits: int = 1) -> str:
    """``x`` with ``digits`` decimals; "n/a" for None (JSON's null) or a non-finite value."""
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


HEADING = "## Each Safe-PPOC arm's variance critic against Monte Carlo (seed 0)"


def arm_check_lines(
    rows: list[dict[str, Any]], checks_dir: str = CHECKS_DIR, heading: str = HEADING, note: str = ""
) -> list[str]:
    """The section on each arm's variance critic against the Monte Carlo oracle (the checks
    filed in ``checks_dir``; ``note``: a paragraph after the heading)."""
    if not rows:
        return []

    # A filed check keeps an undefined value (no valid state) as JSON's null: "n/a".
    fixed = number

    def cell(e: dict[str, Any]) -> str:
        low, high = e["ratio_iqr"]
        within = None if e["within_factor_2"] is None else 100 * e["within_factor_2"]
        ratios = f"{fixed(e['median_ratio'], 2)} [{fixed(low, 2)}, {fixed(high, 2)}]"
        of = f" of {e['states']}" if e.get("states") is not None else ""
        return f"{ratios}, {fixed(within, 0)}%{of}" + (" ok" if e["calibrated"] else "")

    lines = [
        heading,
        "",
        *([note, ""] if note else []),
        f"`safeoc check-critic` on the final checkpoint of seed 0 of each arm "
        f"({rows[0]['states']} states x {rows[0]['rollouts']} roll-outs from restored states; "
        f"`{checks_dir}/RUN/critic_check.json` and `calibration.png`): median sigma / Monte Carlo "
        "variance of the head psi acts through [interquartile range], the share of states "
        "within a factor 2 of the states whose Monte Carlo variance is not zero (ok: median in "
        "[0.67, 1.5] and at least 70% within a factor 2), the "
        "constant predictor (the mean MC variance everywhere) beside it, the median of "
        "(Q - MC mean)^2 / MC variance, and the oracle's own noise (the median relative "
        "standard error of the MC variance over the states; an ok or its absence within about "
        "10 points of the 70% bar is within the noise of the check: the share over "
        f"{rows[0]['states']} states has a binomial standard error of "
        f"{100 * np.sqrt(0.21 / rows[0]['states']):.0f} points there). A checkpoint no longer "
        "kept was made again by training the run again from its config.json; the column says "
        "so, and whether the retrained log equals the run's.",
        "",
        "| task | target | psi | step | the acting head | constant | (Q - MC mean)^2 / MC "
        "variance | MC noise | checkpoint |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['env']} | {r['target']} | {r['psi']} | {r['step']:,} | {cell(r['acting'])} | "
            f"{cell(r['constant'])} | {fixed(r['floor'], 2)} | {fixed(r.get('noise'), 2)} | "
            f"{r['checkpoint']} |"
        )
    return [*lines, ""]
