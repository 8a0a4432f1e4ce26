"""Fig. 5 (``safeoc reproduce mujoco``): the sweeps it runs, the psi rule, the report."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from safeoc import cli
from safeoc.cli import main
from safeoc.deep.config import PPOCConfig
from safeoc.experiments import mujoco
from safeoc.experiments.arm_check import OWN_CHECKPOINT, check_arm, first_difference
from safeoc.experiments.mujoco import (
    LAST,
    Fig5Settings,
    choose_psi,
    main_runs_psi,
    plain_paragraph,
    read_runs,
    reproduce_mujoco,
    sweep_text,
    verdicts,
)
from safeoc.experiments.sweeps import load_sweep

ROOT = Path(__file__).resolve().parents[1]


def names(path: Path, out: Path) -> list[str]:
    return [Path(r.folder).name for r in load_sweep(path, out).runs]


def test_the_committed_stage1_file_is_the_commands_stage1(tmp_path: Path) -> None:
    generated = tmp_path / "stage1.toml"
    generated.write_text(sweep_text(Fig5Settings(), None))
    committed = names(ROOT / "examples" / "sweeps" / "fig5_stage1.toml", tmp_path)
    assert committed == names(generated, tmp_path)
    assert len(committed) == 8 * 5 + 5 + 5 + 2 * (10 + 5)
    assert cli.MUJOCO_ENVS == mujoco.ENVS and cli.MUJOCO_PSI_GRID == mujoco.PSI_GRID
    # Stage 2 adds Safe-PPOC with psi* on seeds 0-9 of every task; on the sweep task seeds 0-4
    # of a psi of the grid are the sweep's own runs.
    stage2 = tmp_path / "stage2.toml"
    stage2.write_text(sweep_text(Fig5Settings(), 0.5))
    added = sorted(set(names(stage2, tmp_path)) - set(committed))
    assert len(added) == 5 + 10 + 10
    assert sum("Hopper" in n for n in added) == 5


def test_the_committed_stage2_file_is_the_commands_stage2_with_the_rules_psi(
    tmp_path: Path,
) -> None:
    """fig5_stage2.toml is stage 2 for the psi the rule gives on the committed sweep runs."""
    runs = read_runs(ROOT / "results" / "mujoco" / "runs")
    rows = [
        {"env": r.env, "n_options": r.options, "psi": r.psi, "seed": r.seed}
        | {"variance_target": r.target, "final_return": r.final_return}
        for r in runs
    ]
    psi_star = choose_psi(rows, Fig5Settings())["psi_star"]
    # Stage 2 ran with psi 1.0, the rule's choice when it averaged the last 10 logged returns;
    # with the one definition of the final return (the last 50) the rule gives 0.5, and the
    # report says both (CHANGELOG).
    assert psi_star == 0.5 and main_runs_psi(runs, Fig5Settings()) == 1.0
    generated = tmp_path / "stage2.toml"
    generated.write_text(sweep_text(Fig5Settings(), 1.0))
    committed = names(ROOT / "examples" / "sweeps" / "fig5_stage2.toml", tmp_path)
    assert committed == names(generated, tmp_path)
    report = (ROOT / "results" / "mujoco" / "report.md").read_text()
    assert "trained with psi = 1.0, not the psi* = 0.5" in report


def test_every_committed_run_is_a_run_of_the_stage2_file_with_its_settings(
    tmp_path: Path,
) -> None:
    """A relaunch of fig5_stage2.toml into results/mujoco/runs skips every committed run: each
    folder is one of the file's runs by name, and its saved settings are the requested ones
    (the paper's variance target, whatever the trainer's default is)."""
    from safeoc.deep.training import check_run_config

    runs_dir = ROOT / "results" / "mujoco" / "runs"
    sweep = load_sweep(ROOT / "examples" / "sweeps" / "fig5_stage2.toml", runs_dir)
    stage2 = {Path(r.folder).name for r in sweep.runs}
    committed = {d.name for d in runs_dir.iterdir() if d.is_dir()}
    assert stage2 <= committed
    # Any other run is of the second Safe-PPOC arm (stages 3-4).
    assert all("variance_target=deviation" in name for name in committed - stage2)
    for spec in sweep.runs:
        assert spec.config["variance_target"] == "td"
        check_run_config(Path(spec.folder), PPOCConfig(**spec.config))


def rows_with(means: dict[float, list[float]]) -> list[dict[str, object]]:
    return [
        {"env": "Hopper-v5", "n_options": 2, "psi": psi, "seed": seed, "final_return": value}
        for psi, values in means.items()
        for seed, value in enumerate(values)
    ]


def test_psi_rule_takes_the_largest_psi_within_the_bar() -> None:
    settings = Fig5Settings(psi_grid=(0.0, 0.1, 0.2, 0.5), sweep_seeds=2)
    # PPOC 100 on average: the bar is 90; psi 0.2 falls below it, psi 0.5 is back above.
    rule = choose_psi(
        rows_with({0.0: [90, 110], 0.1: [95, 95], 0.2: [80, 90], 0.5: [91, 91]}), settings
    )
    assert rule["psi_star"] == 0.5 and rule["bar"] == pytest.approx(90.0)
    assert not rule["no_psi_within_bar"]
    rule = choose_psi(
        rows_with({0.0: [100, 100], 0.1: [50, 50], 0.2: [1, 1], 0.5: [0, 0]}), settings
    )
    assert rule["psi_star"] == 0.1 and rule["no_psi_within_bar"]
    rule = choose_psi(  # "at least 90%": a mean exactly at the bar is within it
        rows_with({0.0: [100, 100], 0.1: [95, 95], 0.2: [90, 90], 0.5: [50, 50]}), settings
    )
    assert rule["bar"] == 90.0 and rule["psi_star"] == 0.2
    with pytest.raises(ValueError, match=r"psi 0\.5 has 1 of 2 runs"):
        choose_psi(rows_with({0.0: [1, 1], 0.1: [1, 1], 0.2: [1, 1], 0.5: [1]}), settings)


def test_claim_verdicts_follow_the_stated_rules() -> None:
    base = {
        "std_ratio": 0.5,
        "std_ratio_ci95": (0.3, 0.8),
        "levene_p": 0.01,
        "return_ratio": 0.95,
        "return_ratio_ci95": (0.85, 1.05),
        "eval_std_ratio": 0.7,
        "eval_std_ratio_ci95": (0.5, 0.9),
    }
    assert set(verdicts(base).values()) == {"reproduced"}
    worse = {**base, "std_ratio": 1.2, "return_ratio_ci95": (0.6, 0.85), "eval_std_ratio": 1.0}
    assert set(verdicts(worse).values()) == {"not reproduced"}
    unclear = {
        **base,
        "levene_p": 0.2,
        "return_ratio": 0.88,
        "eval_std_ratio_ci95": (0.5, 1.1),
    }
    assert set(verdicts(unclear).values()) == {"inconclusive"}


def test_the_closing_paragraph_says_each_arms_ratios_and_counts_the_reproduced_claims() -> None:
    def arm(psi: float, spread: float, seeds: float, ret: float, claims: list[str]) -> dict:
        names = ("lower variation across seeds", "comparable return", "lower per-episode spread")
        c = {"eval_std_ratio": spread, "std_ratio": seeds, "return_ratio": ret}
        return {"psi": psi, "comparison": c, "claims": dict(zip(names, claims, strict=True))}

    yes, no = "reproduced", "not reproduced"
    a = arm(1.0, 0.69, 2.14, 0.94, [no, yes, yes])
    b = arm(0.2, 1.004, 0.5, 1.3, [yes, yes, "inconclusive"])  # counted as not reproduced
    c = arm(1.0, 0.38, 1.0, 0.49, [no, no, yes])
    tasks = {
        "Hopper-v5": {"Safe-PPOC": a, "comparison": a["comparison"], "claims": a["claims"]},
        "Walker2d-v5": {
            "Safe-PPOC": c,
            "comparison": c["comparison"],
            "claims": c["claims"],
            "Safe-PPOC (deviation)": b,
            "comparison_new": b["comparison"],
            "claims_new": b["claims"],
        },
        "HalfCheetah-v5": {},
    }
    settings = {"variance_target": "td", "new_target": "deviation"}
    text = plain_paragraph({"settings": settings, "tasks": tasks})
    assert text.startswith(
        "On Hopper-v5, Safe-PPOC with the paper's target (`td`, psi 1.0) makes the per-episode "
        "spread of the final policy's return 31% smaller than PPOC's (lower per-episode spread: "
        "reproduced) and the spread of final returns across seeds 2.1 times as large as PPOC's "
        "(lower variation across seeds, the paper's claim: not reproduced), for a mean final "
        "return 6% smaller than PPOC's (comparable return: reproduced). On Walker2d-v5, "
        "Safe-PPOC with the paper's target (`td`, psi 1.0) makes the per-episode spread of the "
        "final policy's return 62% smaller than PPOC's"
    )
    assert (
        "On Walker2d-v5, Safe-PPOC with the default target (`deviation`, psi 0.2) makes the "
        "per-episode spread of the final policy's return about the same as PPOC's (lower "
        "per-episode spread: inconclusive) and the spread of final returns across seeds 50% "
        "smaller than PPOC's (lower variation across seeds, the paper's claim: reproduced), for "
        "a mean final return 30% larger than PPOC's (comparable return: reproduced)." in text
    )
    assert text.endswith(
        "Reproduced: with the paper's target, of 2 tasks, lower variation across seeds on 0, "
        "comparable return on 1, lower per-episode spread on 2; with the default target, of 1 "
        "task, lower variation across seeds on 1, comparable return on 1, lower per-episode "
        "spread on 0."
    )
    assert plain_paragraph({"settings": settings, "tasks": {"Hopper-v5": {}}}).startswith(
        "Not decided yet"
    )


def write_run(
    folder: Path,
    env: str,
    options: int,
    psi: float,
    seed: int,
    level: float,
    rng: np.random.Generator,
    target: str | None = None,
) -> np.ndarray:
    """A finished run as the sweep and the evaluation leave it (no checkpoint); ``target``:
    its variance target (None: a config of before the setting, read as td)."""
    folder.mkdir(parents=True)
    config = {"env": env, "n_options": options, "psi": psi, "seed": seed, "total_steps": 122_880}
    if target is not None:
        config["variance_target"] = target
    (folder / "config.json").write_text(json.dumps(config))
    returns = level + rng.normal(0, 20, size=60)
    with (folder / "progress.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["update", "global_step", "episodic_return", "psi_adv_ratio"])
        for k, r in enumerate(returns):
            writer.writerow([k + 1, 2048 * (k + 1), r, 0.01 * psi])
    # A result.json from another definition of the final return: nothing may read it.
    (folder / "result.json").write_text(json.dumps({**config, "final_return": -1e9}))
    (folder / "eval").mkdir()
    episodes = level + rng.normal(0, 50 if psi == 0 else 10, size=20)
    evaluation = {
        "stochastic": {
            "mean_return": float(episodes.mean()),
            "std_return": float(episodes.std(ddof=1)),
        }
    }
    (folder / "eval" / "evaluation.json").write_text(json.dumps(evaluation))
    return returns


def test_report_is_rebuilt_from_run_folders(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A small fixture of committed-style run folders: one task, the psi sweep on it. Levels
    # per seed are fixed so that psi 0.5 clears the rule's bar (mean 1005 >= 0.9 x 1025).
    rng = np.random.default_rng(0)
    runs = tmp_path / "fig5" / "runs"
    levels = {
        (2, 0.0): [700, 1300, 1000, 1100],
        (2, 0.5): [990, 1010, 1020, 1000],
        (1, 0.0): [850, 900, 950],
    }
    series: dict[tuple[int, float], list[np.ndarray]] = {}
    for (options, psi), values in levels.items():
        for seed, level in enumerate(values):
            folder = runs / f"o{options}_psi{psi}_s{seed}"
            returns = write_run(folder, "Walker2d-v5", options, psi, seed, level, rng)
            series.setdefault((options, psi), []).append(returns)
    args = ["reproduce", "mujoco", "--out", str(tmp_path / "fig5"), "--envs", "Walker2d-v5"]
    args += ["--sweep-env", "Walker2d-v5", "--psi-grid", "0,0.5", "--seeds", "4"]
    args += ["--sweep-seeds", "4", "--ppo-seeds", "3", "--report-only"]
    assert main(args) == 0
    assert "psi* = 0.5" in capsys.readouterr().out
    written = (tmp_path / "fig5" / "summary.json").read_bytes()
    # What a launch would train and check is not what the runs show: the same summary.
    assert main([*args, "--new-arm", "--check-states", "7"]) == 0
    assert (tmp_path / "fig5" / "summary.json").read_bytes() == written
    summary = json.loads(written)
    assert summary["psi_rule"]["psi_star"] == 0.5
    task = summary["tasks"]["Walker2d-v5"]
    final = {k: np.array([r[-50:].mean() for r in v]) for k, v in series.items()}
    assert LAST == 50
    by_psi = summary["psi_rule"]["mean_final_return_by_psi"]
    assert by_psi["0.5"] == pytest.approx(final[(2, 0.5)].mean())
    assert by_psi["0.0"] == pytest.approx(final[(2, 0.0)].mean())
    safe, ppoc, ppo = final[(2, 0.5)], final[(2, 0.0)], final[(1, 0.0)]
    assert task["Safe-PPOC"]["final_return_mean"] == pytest.approx(safe.mean())
    assert task["PPOC"]["std_across_seeds"] == pytest.approx(ppoc.std(ddof=1))
    assert task["PPO"]["final_return_iqm"] == pytest.approx(stats.trim_mean(ppo, 0.25))
    within = np.mean([r[-LAST:].std(ddof=1) for r in series[(2, 0.0)]])
    assert task["PPOC"]["within_run_std_last_updates"] == pytest.approx(within)
    assert task["Safe-PPOC"]["psi_adv_ratio_last_updates"] == pytest.approx(0.005)
    lo, hi = task["PPOC"]["final_return_mean_ci95"]
    assert lo < ppoc.mean() < hi
    c = task["comparison"]
    assert c["std_ratio"] == pytest.approx(safe.std(ddof=1) / ppoc.std(ddof=1))
    assert c["levene_p"] == pytest.approx(stats.levene(safe, ppoc, center="median").pvalue)
    assert task["claims"] == verdicts(c)
    assert c["eval_std_ratio"] < 0.5  # the fixture's evaluation spreads: 10 against 50
    for name in ("fig5_walker2d_v5.png", "risk_return.png", "report.md"):
        assert (tmp_path / "fig5" / name).is_file()
    report = (tmp_path / "fig5" / "report.md").read_text()
    assert "**psi* = 0.5**" in report and "Brown-Forsythe" in report
    assert "not recorded (no provenance.json)" in report
    (tmp_path / "fig5" / "provenance.json").write_text(
        json.dumps({"commit": "abc123", "resumed_by": [{"commit": "def456"}]})
    )
    assert main(args) == 0
    report = (tmp_path / "fig5" / "report.md").read_text()
    assert (
        "Trained by safeoc commit `abc123`; launched again (resuming runs or adding new ones) "
        "by `def456`." in report
    )
    # Nothing to report on is one line.
    assert main(["reproduce", "mujoco", "--out", str(tmp_path / "none"), "--report-only"]) == 2
    assert "holds no runs" in capsys.readouterr().err


def write_arms(
    runs: Path, levels: dict[tuple[int, float, str | None], list[float]], seed: int
) -> dict[str | None, list[float]]:
    """Walker2d-v5 run folders, one per (options, psi, target) and seed at the given levels;
    the final returns (mean of the last ``LAST`` logged) by target."""
    rng, finals = np.random.default_rng(seed), {}
    for (options, psi, target), values in levels.items():
        for k, level in enumerate(values):
            folder = runs / f"o{options}_psi{psi}_{target}_s{k}"
            returns = write_run(folder, "Walker2d-v5", options, psi, k, level, rng, target)
            finals.setdefault(target, []).append(float(returns[-LAST:].mean()))
    return finals


def walker_report_args(out: Path, sweep_seeds: int, ppo_seeds: int) -> list[str]:
    """``reproduce mujoco --report-only`` on Walker2d-v5 alone, 4 seeds, psi grid {0, 0.5}."""
    return [
        *("reproduce", "mujoco", "--out", str(out), "--envs", "Walker2d-v5"),
        *("--sweep-env", "Walker2d-v5", "--psi-grid", "0,0.5", "--seeds", "4"),
        *("--sweep-seeds", str(sweep_seeds), "--ppo-seeds", str(ppo_seeds), "--report-only"),
    ]


def test_the_command_prints_the_new_arms_returns_and_claims(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    levels = {
        (2, 0.0, None): [700, 1300, 1000, 1100],
        (2, 0.5, "td"): [990, 1010, 1020, 1000],
        (2, 0.5, "deviation"): [400, 420, 410, 430],
        (1, 0.0, None): [850, 900, 950],
    }
    finals = write_arms(tmp_path / "fig5" / "runs", levels, seed=1)
    assert main(walker_report_args(tmp_path / "fig5", sweep_seeds=4, ppo_seeds=3)) == 0
    out = capsys.readouterr().out.splitlines()
    # The bar is 90% of PPOC's mean; the deviation runs are far below it: the fallback psi.
    assert "psi* of deviation = 0.5" in out
    line = next(x for x in out if x.startswith("Walker2d-v5 Safe-PPOC (deviation) final"))
    assert f"{np.mean(finals['deviation']):.1f} (std across 4 seeds" in line
    assert "Walker2d-v5 comparable return, Safe-PPOC (deviation): not reproduced" in out
    assert "Walker2d-v5 comparable return: reproduced" in out


def test_an_arm_with_seeds_still_to_run_gets_no_claims(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The new arm's sweep (seeds 0-1) is done and its psi* chosen, its seeds 2-3 are not run
    # yet: its rows are shown, its claims wait for every planned seed.
    runs = tmp_path / "fig5" / "runs"
    levels = {
        (2, 0.0, None): [700, 1300, 1000, 1100],
        (2, 0.5, "td"): [990, 1010, 1020, 1000],
        (2, 0.5, "deviation"): [1000, 1020],
        (1, 0.0, None): [850, 900],
    }
    write_arms(runs, levels, seed=2)
    args = walker_report_args(tmp_path / "fig5", sweep_seeds=2, ppo_seeds=2)
    assert main(args) == 0
    assert "Safe-PPOC (deviation): " not in capsys.readouterr().out  # no claim line printed
    task = json.loads((tmp_path / "fig5" / "summary.json").read_text())["tasks"]["Walker2d-v5"]
    assert task["unfinished"] == {"Safe-PPOC (deviation)": 2}
    assert "claims_new" not in task and "comparison_new" not in task
    assert task["Safe-PPOC (deviation)"]["seeds"] == [0, 1] and "claims" in task
    report = (tmp_path / "fig5" / "report.md").read_text()
    assert "Safe-PPOC (deviation): 2 of 4 seeds finished; its claims are decided" in report
    assert "| claim, Safe-PPOC (deviation) |" not in report
    assert "with the default target" not in report  # nor in the closing paragraph
    # With a PPOC seed missing, neither arm is compared with PPOC.
    shutil.rmtree(runs / "o2_psi0.0_None_s3")
    assert main(args) == 0
    task = json.loads((tmp_path / "fig5" / "summary.json").read_text())["tasks"]["Walker2d-v5"]
    assert task["unfinished"] == {"PPOC": 3, "Safe-PPOC (deviation)": 2}
    assert "claims" not in task and "claims_new" not in task


def test_the_risk_return_figure_draws_both_arms_sweeps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from safeoc.plotting import fig5

    figures: list[object] = []
    monkeypatch.setattr(fig5, "save_png", lambda fig, path: figures.append(fig) or Path(path))

    def point(mean: float, across: float, episode: float) -> dict[str, float]:
        return {
            "final_return_mean": mean,
            "std_across_seeds": across,
            "eval_episode_std_mean": episode,
        }

    td = {"0.0": point(100, 10, 50), "0.5": point(90, 8, 30), "1.0": point(80, 9, 20)}
    deviation = {"0.1": point(95, 12, 40), "1.0": point(70, 20, 5)}
    fig5.save_psi_sweep(tmp_path / "r.png", td, "Hopper-v5", deviation, "deviation")
    across, episode = figures[0].axes  # type: ignore[attr-defined]
    for ax, key in ((across, "std_across_seeds"), (episode, "eval_episode_std_mean")):
        drawn = {line.get_label(): line for line in ax.get_lines()}
        assert set(drawn) == {"PPOC (psi 0)", "Safe-PPOC (td)", "Safe-PPOC (deviation)"}
        # PPOC is its own point; each arm's line holds its psi > 0 only, in psi order.
        arms = (
            ("PPOC (psi 0)", {"0.0": td["0.0"]}),
            ("Safe-PPOC (td)", {k: td[k] for k in ("0.5", "1.0")}),
            ("Safe-PPOC (deviation)", deviation),
        )
        for label, points in arms:
            x, y = drawn[label].get_data()
            assert list(x) == [points[p][key] for p in points]
            assert list(y) == [points[p]["final_return_mean"] for p in points]
    assert drawn["Safe-PPOC (deviation)"].get_color() == fig5.COLOURS["Safe-PPOC (deviation)"]
    # Without the second arm: PPOC and the paper's target's sweep alone.
    fig5.save_psi_sweep(tmp_path / "r.png", td, "Hopper-v5")
    labels = [line.get_label() for line in figures[1].axes[0].get_lines()]  # type: ignore[attr-defined]
    assert labels == ["PPOC (psi 0)", "Safe-PPOC (td)"]


def test_reproduce_mujoco_small_runs_both_stages_and_skips_finished_runs(tmp_path: Path) -> None:
    settings = Fig5Settings(
        envs=("CartPole-v1",),
        sweep_env="CartPole-v1",
        psi_grid=(0.0, 0.5),
        seeds=3,
        sweep_seeds=2,
        ppo_seeds=2,
        steps=512,
        eval_episodes=2,
        extra={"n_steps": 128, "n_minibatches": 4, "n_epochs": 1},
    )
    lines: list[str] = []
    summary = reproduce_mujoco(tmp_path / "fig5", settings, echo=lines.append)
    task = summary["tasks"]["CartPole-v1"]
    assert summary["psi_rule"]["psi_star"] == 0.5  # the only psi > 0 of the grid
    assert len(task["PPOC"]["seeds"]) == 3 and len(task["Safe-PPOC"]["seeds"]) == 3
    assert len(task["PPO"]["seeds"]) == 2 and "claims" in task
    assert (
        len(list((tmp_path / "fig5" / "runs").glob("*/eval/evaluation.json"))) == 2 + 2 + 1 + 2 + 1
    )
    # The runs' code is recorded: this checkout's commit (None outside a git checkout).
    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    provenance = json.loads((tmp_path / "fig5" / "provenance.json").read_text())
    if commit:
        assert provenance["commit"].startswith(commit) and len(commit) == 40
        report = (tmp_path / "fig5" / "report.md").read_text()
        assert f"Trained by safeoc commit `{commit}" in report
    else:
        assert provenance["commit"] is None
    again: list[str] = []
    reproduce_mujoco(tmp_path / "fig5", settings, echo=again.append)
    assert not any(line.startswith("[") for line in again)  # nothing trained again
    assert any("already finished, 0 to run" in line for line in again)


def test_provenance_keeps_the_first_commit_and_lists_later_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    commits = iter(["aaa", "aaa", "bbb", "bbb", "ccc"])
    monkeypatch.setattr(mujoco, "code_commit", lambda: next(commits))
    for _ in range(5):
        mujoco.record_provenance(tmp_path)
    saved = json.loads((tmp_path / "provenance.json").read_text())
    assert saved["commit"] == "aaa"
    assert [r["commit"] for r in saved["resumed_by"]] == ["bbb", "ccc"]
    assert mujoco.provenance_line(tmp_path) == (
        "Trained by safeoc commit `aaa`; launched again (resuming runs or adding new ones) by "
        "`bbb`, `ccc`."
    )


def test_stage3_adds_the_new_targets_sweep_and_keeps_every_committed_run(tmp_path: Path) -> None:
    runs_dir = ROOT / "results" / "mujoco" / "runs"
    generated = tmp_path / "stage3.toml"
    generated.write_text(sweep_text(Fig5Settings(), 1.0, new_arm=True))
    committed = names(ROOT / "examples" / "sweeps" / "fig5_stage3.toml", runs_dir)
    assert committed == names(generated, runs_dir)
    stage2 = names(ROOT / "examples" / "sweeps" / "fig5_stage2.toml", runs_dir)
    assert set(stage2) <= {d.name for d in runs_dir.iterdir() if d.is_dir()}
    added = set(committed) - set(stage2)
    assert len(added) == 7 * 5 and all("variance_target=deviation" in n for n in added)
    # Stage 4 with a psi of the grid: seeds 5-9 of Hopper-v5 and 0-9 of the other two tasks.
    stage4 = tmp_path / "stage4.toml"
    stage4.write_text(sweep_text(Fig5Settings(), 1.0, new_arm=True, new_psi_star=0.2))
    added4 = set(names(stage4, runs_dir)) - set(committed)
    assert len(added4) == 5 + 10 + 10
    assert all("variance_target=deviation" in n and "psi=0.2_" in n for n in added4)
    with pytest.raises(ValueError, match="after stage 2"):
        sweep_text(Fig5Settings(), None, new_arm=True)


def test_the_psi_rule_reads_each_targets_own_sweep() -> None:
    s = Fig5Settings(psi_grid=(0.0, 0.5, 1.0), sweep_seeds=2)
    rows = rows_with({0.0: [100.0, 100.0], 0.5: [95.0, 95.0], 1.0: [50.0, 50.0]})
    rows += [
        {**r, "variance_target": "deviation", "final_return": value}
        for r, value in zip(rows[2:], [50.0, 50.0, 92.0, 92.0], strict=True)
    ]
    assert choose_psi(rows, s)["psi_star"] == 0.5  # td, the files' [base] target
    assert choose_psi(rows, s, "deviation")["psi_star"] == 1.0
    with pytest.raises(ValueError, match="psi sweep of dve is not finished"):
        choose_psi(rows, s, "dve")


def test_reproduce_mujoco_with_the_new_arm_runs_four_stages(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Stages 3-4 add Safe-PPOC with the default target beside the paper's, psi* by its own
    # sweep; the report sets both arms against the same PPOC runs. The rule's outcome is fixed
    # per target here (td 0.5, deviation 0.25), so that the arms differ and every place that
    # must take the new arm's psi* (stage 4, the oracle's checks, the report) shows which one
    # it took.
    real_rule = mujoco.choose_psi
    asked: list[str | None] = []

    def fixed_rule(rows: list[dict[str, object]], s: Fig5Settings, target: str | None = None):
        asked.append(target)
        return {**real_rule(rows, s, target), "psi_star": 0.25 if target == "deviation" else 0.5}

    monkeypatch.setattr(mujoco, "choose_psi", fixed_rule)
    settings = Fig5Settings(
        envs=("CartPole-v1",),
        sweep_env="CartPole-v1",
        psi_grid=(0.0, 0.25, 0.5),
        seeds=3,
        sweep_seeds=2,
        ppo_seeds=2,
        steps=512,
        eval_episodes=2,
        new_arm=True,
        check_states=2,
        check_rollouts=3,
        extra={"n_steps": 128, "n_minibatches": 4, "n_epochs": 1},
    )
    lines: list[str] = []
    summary = reproduce_mujoco(tmp_path / "fig5", settings, echo=lines.append)
    assert "psi* = 0.5" in lines and "psi* of deviation = 0.25" in lines
    assert asked[:2] == [None, "deviation"]
    finals: dict[tuple[str, float, int], float] = {}
    for folder in (tmp_path / "fig5" / "runs").iterdir():
        if (
            folder.is_dir()
            and int(json.loads((folder / "config.json").read_text())["n_options"]) == 2
        ):
            cfg = json.loads((folder / "config.json").read_text())
            target = "ppoc" if cfg["psi"] == 0 else cfg["variance_target"]
            result = json.loads((folder / "result.json").read_text())
            finals[(target, cfg["psi"], cfg["seed"])] = result["final_return"]
    assert sorted(k for k in finals if k[0] == "deviation") == [
        ("deviation", 0.25, 0),
        ("deviation", 0.25, 1),
        ("deviation", 0.25, 2),  # stage 4: seed 2 at the new arm's own psi*
        ("deviation", 0.5, 0),
        ("deviation", 0.5, 1),
    ]
    # The oracle checked seed 0 of each arm at that arm's psi, at its own final checkpoint.
    checks = summary["arm_checks"]
    assert [(c["target"], c["psi"], c["step"]) for c in checks] == [
        ("td", 0.5, 512),
        ("deviation", 0.25, 512),
    ]
    assert all("seed=0" in c["run"] and c["checkpoint"] == OWN_CHECKPOINT for c in checks)
    filed = json.loads(
        (tmp_path / "fig5" / "arm_checks" / checks[0]["run"] / "critic_check.json").read_text()
    )
    assert filed["settings"]["states"] == 2 and filed["settings"]["rollouts"] == 3
    assert checks[0]["acting"] == filed["summary"]["variance"]["td"]
    task = summary["tasks"]["CartPole-v1"]
    new = task["Safe-PPOC (deviation)"]
    assert task["Safe-PPOC"]["seeds"] == new["seeds"] == [0, 1, 2] and new["psi"] == 0.25
    # Both arms against the same PPOC runs: the new arm's ratio of mean final returns.
    ppoc = [finals[("ppoc", 0.0, k)] for k in range(3)]
    deviation = [finals[("deviation", 0.25, k)] for k in range(3)]
    assert task["comparison_new"]["return_ratio"] == pytest.approx(
        np.mean(deviation) / np.mean(ppoc)
    )
    td = [finals[("td", 0.5, k)] for k in range(3)]
    assert task["comparison"]["return_ratio"] == pytest.approx(np.mean(td) / np.mean(ppoc))
    assert task["claims_new"] == verdicts(task["comparison_new"])
    # The new arm's sweep table holds its own runs only.
    for psi in (0.25, 0.5):
        assert summary["psi_sweep_new"][str(psi)]["per_seed_final_return"] == [
            finals[("deviation", psi, k)] for k in range(2)
        ]
    assert summary["psi_rule_new"]["psi_star"] == 0.25
    report = (tmp_path / "fig5" / "report.md").read_text()
    assert "| claim, Safe-PPOC (deviation) | verdict |" in report
    assert "Safe-PPOC with the default target (`deviation`, psi 0.25) makes" in report
    assert "## Each Safe-PPOC arm's variance critic against Monte Carlo (seed 0)" in report
    assert f"| CartPole-v1 | td | 0.5 | 512 | {mujoco_cell(checks[0]['acting'])} |" in report
    # Launched again, nothing is trained or checked twice.
    again: list[str] = []
    reproduce_mujoco(tmp_path / "fig5", settings, echo=again.append)
    assert not any(line.startswith(("check-critic", "checked")) for line in again)
    # With other check settings, each arm is checked again with them.
    again.clear()
    more = replace(settings, check_rollouts=4)
    summary = reproduce_mujoco(tmp_path / "fig5", more, echo=again.append)
    assert sum(line.startswith("checked") for line in again) == 2
    for check in summary["arm_checks"]:
        where = tmp_path / "fig5" / "arm_checks" / check["run"] / "critic_check.json"
        assert json.loads(where.read_text())["settings"]["rollouts"] == 4


def mujoco_cell(e: dict[str, object]) -> str:
    low, high = e["ratio_iqr"]  # type: ignore[misc]
    ok = " ok" if e["calibrated"] else ""
    return f"{e['median_ratio']:.2f} [{low:.2f}, {high:.2f}], {100 * e['within_factor_2']:.0f}%{ok}"  # type: ignore[operator]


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
        "checkpoint": "here",
        "states": 30,
        "rollouts": 50,
    }
    line = arm_check_lines([row])[-2]
    assert line == (
        "| Hopper-v5 | td | 1.0 | 1,000,000 | n/a [n/a, n/a], n/a% | 1.23 [0.50, 2.00], 75% ok | "
        "n/a | here |"
    )


def test_two_runs_of_one_setting_stop_the_fig5_report_but_ppo_and_ppoc_do_not(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # PPO and PPOC share psi 0 and a seed; they are told apart by their options. A second
    # folder of the same PPOC run (another setting, e.g. steps) is refused by name.
    rng = np.random.default_rng(0)
    runs = tmp_path / "fig5" / "runs"
    for options in (1, 2):
        write_run(runs / f"o{options}", "Walker2d-v5", options, 0.0, 0, 1000.0, rng)
    assert len(mujoco.read_runs(runs)) == 2
    shutil.copytree(runs / "o2", runs / "o2_again")
    with pytest.raises(ValueError, match=r"two runs of Walker2d-v5 options 2 psi 0\.0 td seed 0"):
        mujoco.read_runs(runs)
    args = ["reproduce", "mujoco", "--out", str(tmp_path / "fig5"), "--report-only"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "o2 and o2_again" in err


def test_the_commit_is_marked_only_when_the_package_has_uncommitted_changes(
    tmp_path: Path,
) -> None:
    import shutil
    import subprocess

    from safeoc.experiments.mujoco import code_commit

    if shutil.which("git") is None:
        pytest.skip("needs git")

    def git(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=tmp_path, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        return done.stdout.strip()

    package = tmp_path / "src" / "safeoc"
    package.mkdir(parents=True)
    (package / "agent.py").write_text("x = 1\n")
    (tmp_path / "report.md").write_text("old\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    head = git("rev-parse", "HEAD")
    assert code_commit(package) == head
    (tmp_path / "report.md").write_text("new\n")  # a result, outside the package
    (package / "new.py").write_text("y = 2\n")  # untracked
    assert code_commit(package) == head
    (package / "agent.py").write_text("x = 2\n")
    assert code_commit(package) == f"{head} (with uncommitted changes)"
    assert code_commit(tmp_path / "elsewhere") is None
