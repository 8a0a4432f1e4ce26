"""The oracle's checks of an experiment's runs (``experiments/arm_check.py``): a run whose
checkpoint is gone is trained again and its log compared, check sets are filed apart, and an
undefined value is shown as n/a."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from safeoc.deep.config import PPOCConfig
from safeoc.experiments.arm_check import check_arm, first_difference


def test_a_run_without_its_checkpoint_is_retrained_and_its_log_compared(tmp_path: Path) -> None:
    # The committed run keeps only its small files: the check trains it again from its config
    # and says whether the log is the run's own; a log that differs is reported with its update.
    from safeoc.deep.training import TRAINER
    from safeoc.experiments.sweeps import train_deep_run
    from safeoc.runs import RunFolder

    cfg = PPOCConfig(env="CartPole-v1", total_steps=384, n_steps=128, n_minibatches=4)
    run = tmp_path / "runs" / "cartpole"
    train_deep_run(run, cfg)
    RunFolder(run).checkpoint_file(TRAINER).unlink()
    scratch = tmp_path / "retrained"
    found = check_arm(run, tmp_path, scratch, states=2, rollouts=2)
    assert found["checkpoint"] == "a retrained copy, its log equal to the run's bit for bit"
    assert found["global_step"] == 384
    assert first_difference(run, scratch / "cartpole") is None
    progress = run / "progress.csv"
    rows = progress.read_text().splitlines()
    header = rows[0].split(",")
    cells = rows[2].split(",")
    column = header.index("value")
    cells[column] = repr(float(cells[column]) * (1 + 1e-12))
    progress.write_text("\n".join([*rows[:2], ",".join(cells), *rows[3:]]) + "\n")
    update, gap = first_difference(run, scratch / "cartpole")  # type: ignore[misc]
    assert update == 2 and gap == pytest.approx(1e-12, rel=0.01)
    found = check_arm(run, tmp_path, scratch, states=2, rollouts=2)  # the copy is not retrained
    assert found["checkpoint"] == (
        "a retrained copy, whose log differs from the run's from update 2 (by up to 1e-12 of a "
        "value there)"
    )
    cells = rows[2].split(",")  # the clock's columns are not compared
    cells[header.index("update_seconds")] = "12345.0"
    progress.write_text("\n".join([*rows[:2], ",".join(cells), *rows[3:]]) + "\n")
    assert first_difference(run, scratch / "cartpole") is None
    shutil.rmtree(tmp_path / "arm_checks")
    (scratch / "cartpole" / "progress.csv").write_text("\n".join(rows[:3]) + "\n")
    RunFolder(scratch / "cartpole").checkpoint_file(TRAINER).unlink()
    found = check_arm(run, tmp_path, scratch, states=2, rollouts=2)
    assert found["checkpoint"] == "a retrained copy, its log equal to the run's bit for bit"


def test_a_second_set_of_checks_is_filed_apart_and_leaves_the_first_alone(tmp_path: Path) -> None:
    # The MinAtar preset checks its runs twice (50, then more roll-outs per state): each set in
    # its own folder with its own settings, the same states, and neither redone when filed.
    from safeoc.experiments.arm_check import check_arms, read_arm_checks
    from safeoc.experiments.sweeps import train_deep_run

    cfg = PPOCConfig(env="CartPole-v1", total_steps=256, n_steps=128, n_minibatches=4)
    run = tmp_path / "runs" / "cartpole"
    train_deep_run(run, cfg)
    scratch, quiet = tmp_path / "retrained", lambda line: None
    first = check_arms([run], tmp_path, scratch, 3, 2, echo=quiet)
    before = (tmp_path / "arm_checks" / "cartpole" / "critic_check.json").read_bytes()
    lines: list[str] = []
    second = check_arms([run], tmp_path, scratch, 3, 4, echo=lines.append, checks_dir="again")
    assert sum(line.startswith("checked") for line in lines) == 1
    assert (tmp_path / "arm_checks" / "cartpole" / "critic_check.json").read_bytes() == before
    assert [c["settings"]["rollouts"] for c in read_arm_checks(tmp_path)] == [2]
    assert [c["settings"]["rollouts"] for c in read_arm_checks(tmp_path, "again")] == [4]
    assert (first[0]["settings"]["rollouts"], second[0]["settings"]["rollouts"]) == (2, 4)
    assert [r["step"] for r in first[0]["rows"]] == [r["step"] for r in second[0]["rows"]]
    lines.clear()
    check_arms([run], tmp_path, scratch, 3, 4, echo=lines.append, checks_dir="again")
    check_arms([run], tmp_path, scratch, 3, 2, echo=lines.append)
    assert lines == []


def test_a_log_of_an_older_trainer_is_compared_on_the_columns_both_logs_have(
    tmp_path: Path,
) -> None:
    # A committed run trained before some diagnostics were logged lacks their columns: the
    # retrained copy's log is compared on the shared ones, and the report names the others.
    import pandas as pd

    from safeoc.experiments.arm_check import comparison_text
    from safeoc.experiments.sweeps import train_deep_run

    cfg = PPOCConfig(env="CartPole-v1", total_steps=256, n_steps=128, n_minibatches=4)
    run, copy = tmp_path / "run", tmp_path / "copy"
    train_deep_run(run, cfg)
    shutil.copytree(run, copy)
    old = pd.read_csv(run / "progress.csv")
    old.drop(columns=["side_variance_raw", "sigma_mean"]).to_csv(run / "progress.csv", index=False)
    assert first_difference(run, copy) is None
    assert comparison_text(run, copy) == (
        "a retrained copy, its log equal to the run's bit for bit in the columns both logs have "
        "(not in both: side_variance_raw, sigma_mean)"
    )
    changed = old.drop(columns=["side_variance_raw"])
    changed.loc[1, "value"] *= 1 + 1e-9  # a shared column still counts
    changed.to_csv(run / "progress.csv", index=False)
    update, gap = first_difference(run, copy)  # type: ignore[misc]
    assert update == 2 and gap == pytest.approx(1e-9, rel=0.01)
    assert comparison_text(run, copy).endswith("(not in both: side_variance_raw)")


def test_an_arm_check_with_undefined_values_is_a_row_of_na() -> None:
    # A check whose estimator had no valid state files null (JSON's NaN) for its ratios.
    from safeoc.experiments.arm_check import arm_check_lines

    empty = {"median_ratio": None, "ratio_iqr": [None, None], "within_factor_2": None}
    good = {"median_ratio": 1.234, "ratio_iqr": [0.5, 2.0], "within_factor_2": 0.75}
    row = {
        "env": "Hopper-v5",
        "target": "td",
        "psi": 1.0,
        "step": 1_000_000,
        "acting": {**empty, "calibrated": False},
        "constant": {**good, "calibrated": True},
        "floor": float("nan"),
        "noise": 0.214,
        "checkpoint": "here",
        "states": 30,
        "rollouts": 50,
    }
    line = arm_check_lines([row])[-2]
    assert line == (
        "| Hopper-v5 | td | 1.0 | 1,000,000 | n/a [n/a, n/a], n/a% | 1.23 [0.50, 2.00], 75% ok | "
        "n/a | 0.21 | here |"
    )
    # A check filed before the oracle's noise was kept: "n/a"; 30 states give a binomial
    # standard error of sqrt(0.7 x 0.3 / 30) = 8 points at the 70% bar.
    lines = arm_check_lines([{k: v for k, v in row.items() if k != "noise"}])
    assert lines[-2].endswith("| n/a | n/a | here |")
    assert "a binomial standard error of 8 points" in "\n".join(lines)
