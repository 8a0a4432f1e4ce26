"""The variance-critic study: checks filed per run and step, and a report rebuilt from them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from safeoc.deep.ppoc import PPOCConfig
from safeoc.deep.training import train_deep
from safeoc.experiments.critic_study import check_study, fig5_calibration, study_report
from safeoc.experiments.engine import calibration_lines
from safeoc.io import read_json


def test_checks_are_filed_per_step_and_the_report_rebuilds_byte_for_byte(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    cfg = PPOCConfig(
        env="CartPole-v1",
        n_steps=64,
        n_minibatches=4,
        n_epochs=1,
        total_steps=128,
        compile=False,
        variance_target="deviation",
        side_variance_heads=True,
    )
    train_deep(runs / "cartpole", cfg, progress=False, tensorboard=False)
    out = tmp_path / "study"
    summary = check_study(runs, out, states=3, rollouts=4, echo=lambda _: None, progress=False)
    (check,) = summary["checks"]
    assert check["step"] == 128 and check["acting_target"] == "deviation"
    assert set(check["summary"]["variance"]) == {"deviation", "td", "dve", "moment", "constant"}
    filed = out / "runs" / "cartpole" / "step_0000128"
    files = {p.name for p in filed.iterdir()}
    assert files == {"critic_check.json", "calibration.png", "progress.csv"}
    assert (out / "runs" / "cartpole" / "config.json").is_file()
    # The check names the run, not the temporary copy it was made on.
    assert read_json(filed / "critic_check.json")["run"] == str((runs / "cartpole").resolve())
    report = (out / "report.md").read_bytes()
    assert b"| CartPole-v1 | 0.0 | 128 |" in report
    # A second pass finds nothing new to check; the report is rebuilt from the files alone.
    check_study(runs, out, states=3, rollouts=4, echo=lambda _: None, progress=False)
    (out / "report.md").unlink()
    study_report(out)
    assert (out / "report.md").read_bytes() == report


def test_fig5_report_quotes_the_calibration_of_the_papers_target(tmp_path: Path) -> None:
    summary = {"median_ratio": 8.6, "ratio_iqr": [5.4, 14.5], "within_factor_2": 0.0}
    calibration = {
        "source": "../critic_study/report.md",
        "checks": [
            {
                "env": "Hopper-v5",
                "psi": 1.0,
                "step": 300_000,
                "variance": {"td": summary, "deviation": summary, "constant": summary},
                "floor": 2.5,
                "noise": 0.21,
                "states": 30,
            }
        ],
        "note": "Not checked yet: Walker2d-v5.",
    }
    lines = calibration_lines(calibration)
    text = "\n".join(lines)
    assert "| Hopper-v5 | 1.0 | 300,000 | 8.60 [5.40, 14.50], 0% |" in text
    assert text.count("| 2.50 | 0.21 |") == 1
    # sqrt(0.7 * 0.3 / 30) = 0.0837: 8 points; over 120 states 0.0418: 4 points
    assert "over 30 states has a binomial standard error of 8 points at 70%" in text
    calibration["checks"].append(dict(calibration["checks"][0], noise=None, states=120))
    text = "\n".join(calibration_lines(calibration))
    assert "| 2.50 | - |" in text and "over 30 states" in text
    calibration["checks"] = calibration["checks"][1:]
    assert "binomial standard error of 4 points" in "\n".join(calibration_lines(calibration))
    assert lines[-2] == "Not checked yet: Walker2d-v5." and calibration_lines(None) == []
    study = tmp_path / "study"
    (study / "runs").mkdir(parents=True)
    data = fig5_calibration(study, tmp_path)
    assert data["checks"] == [] and "Hopper-v5, Walker2d-v5, HalfCheetah-v5" in data["note"]
    assert read_json(tmp_path / "critic_calibration.json") == data


def test_a_study_file_is_trained_and_checked_at_its_steps_and_resumed(tmp_path: Path) -> None:
    # An experiment file with a [study]: two runs (psi 1 and 0), each stopped at update 2 of 4
    # and at its end to be checked, the acting head and its two loss side heads side by side;
    # launched again, the run folders gone, it trains and checks nothing (every check filed),
    # and the report rebuilds from the files alone.
    from safeoc.experiments.engine import load_experiment, reproduce

    runs, out = tmp_path / "runs", tmp_path / "out"
    plan = tmp_path / "losses.toml"
    plan.write_text(
        'name = "losses"\ntitle = "The variance heads of losses"\ntasks = ["CartPole-v1"]\n'
        "seeds = 1\n[base]\ntotal_steps = 256\nn_steps = 64\nn_minibatches = 4\n"
        'n_epochs = 1\nside_variance_losses = true\n[arms."psi 1"]\npsi = 1.0\n'
        '[arms."psi 0"]\npsi = 0.0\n[study]\ncheck_at = [100, 256]\nstates = 3\n'
        f"rollouts = 4\nruns = {json.dumps(str(runs))}\n"
    )
    exp = load_experiment(str(plan))
    summary = reproduce(exp, out, echo=lambda _: None)
    steps = sorted((c["run"].split("_")[1], c["step"]) for c in summary["checks"])
    assert steps == [("psi=0.0", 128), ("psi=0.0", 256), ("psi=1.0", 128), ("psi=1.0", 256)]
    heads = set(summary["checks"][0]["summary"]["variance"])
    assert heads == {"deviation", "deviation:gamma", "deviation:beta-nll", "constant"}
    assert all(
        "target_median_ratio" in summary["checks"][0]["summary"]["variance"][h]
        for h in heads - {"constant"}
    )
    report = (out / "report.md").read_bytes()
    assert report.startswith(b"# The variance heads of losses\n")
    assert b"safeoc reproduce losses --report-only" in report
    assert b"deviation:gamma" in report and b", target " in report
    for run in runs.iterdir():
        if run.is_dir():
            assert len((run / "progress.csv").read_text().splitlines()) == 1 + 4
    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("critic_check.json")}
    shutil.rmtree(runs)  # the run folders are not kept (not committed): nothing to train again
    reproduce(exp, out, echo=lambda _: None)
    assert not runs.exists()  # no run trained again
    assert {p: p.stat().st_mtime_ns for p in out.rglob("critic_check.json")} == stamps
    assert (out / "report.md").read_bytes() == report
    reproduce(exp, out, report_only=True, echo=lambda _: None)
    assert (out / "report.md").read_bytes() == report
