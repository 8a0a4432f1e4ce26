"""The MinAtar experiment (``safeoc reproduce minatar``): its sweep files, rules and report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from safeoc.cli import main
from safeoc.experiments.minatar import (
    MinatarSettings,
    choose_tuning,
    reproduce_minatar,
    stage_runs,
    stage_text,
    tuning_text,
)
from safeoc.experiments.sweeps import load_sweep

ROOT = Path(__file__).resolve().parents[1]


def names(path: Path, out: Path) -> list[str]:
    return [Path(r.folder).name for r in load_sweep(path, out).runs]


def test_the_committed_tuning_file_is_the_commands_stage_0(tmp_path: Path) -> None:
    generated = tmp_path / "tuning.toml"
    generated.write_text(tuning_text(MinatarSettings()))
    committed = ROOT / "examples" / "sweeps" / "minatar_tuning.toml"
    assert names(committed, tmp_path) == names(generated, tmp_path)
    assert len(names(committed, tmp_path)) == 3 * 2 * 2


def test_the_stages_hold_the_planned_runs(tmp_path: Path) -> None:
    # Stage 1: PPOC and 5 psi on seeds 0-2 of Breakout (18 runs). Stage 2 adds PPO on 5 seeds of
    # each game, PPOC and Safe-PPOC on the seeds they lack: 15 + 12 + 12 = 39 (the plan's table).
    s = MinatarSettings()
    stage1 = tmp_path / "s1.toml"
    stage1.write_text(stage_text(s, (3e-4, 0.01), None))
    assert len(load_sweep(stage1, tmp_path).runs) == 18
    stage2 = tmp_path / "s2.toml"
    stage2.write_text(stage_text(s, (3e-4, 0.01), 0.2))
    runs = load_sweep(stage2, tmp_path).runs
    assert len(runs) == 18 + 39
    config = runs[-1].config
    assert config["network"] == "cnn" and config["variance_target"] == "deviation"
    assert (config["num_envs"], config["n_steps"], config["n_epochs"]) == (8, 128, 3)
    assert (config["learning_rate"], config["ent_coef"], config["total_steps"]) == (
        3e-4,
        0.01,
        2_000_000,
    )
    ppo = [r for r in runs if r.config["n_options"] == 1]
    assert len(ppo) == 15 and {r.config["psi"] for r in ppo} == {0.0}
    # A psi* outside the grid (the grid's smallest when none reaches the bar is inside it) would
    # need all 5 seeds of the sweep game too.
    outside = stage_runs(s, 0.3)
    assert {tuple(r["seeds"]) for r in outside if r["psi"] == 0.3} == {(0, 1, 2, 3, 4)}


def tuning_row(lr: float, ent: float, seed: int, value: float) -> dict[str, float]:
    return {"learning_rate": lr, "ent_coef": ent, "seed": seed, "final_return": value}


def test_the_tuning_rule_takes_the_best_mean_and_breaks_ties_towards_pgx() -> None:
    s = MinatarSettings()
    rows = [
        tuning_row(lr, ent, seed, 10.0)
        for lr in s.learning_rates
        for ent in s.ent_coefs
        for seed in range(2)
    ]
    assert choose_tuning(rows, s)["learning_rate"] == 3e-4  # all tied: Pgx's pair
    assert choose_tuning(rows, s)["ent_coef"] == 0.01
    rows[0] = tuning_row(1e-4, 0.003, 0, 30.0)  # mean 20 for (1e-4, 0.003)
    assert (choose_tuning(rows, s)["learning_rate"], choose_tuning(rows, s)["ent_coef"]) == (
        1e-4,
        0.003,
    )
    with pytest.raises(ValueError, match="the tuning is not finished"):
        choose_tuning(rows[1:], s)


SMALL = MinatarSettings(
    games=("MinAtar/Breakout-v1", "MinAtar/Asterix-v1"),
    psi_grid=(0.5, 1.0),
    seeds=3,
    sweep_seeds=2,
    steps=4096,
    learning_rates=(1e-3,),
    ent_coefs=(0.01,),
    tuning_seeds=1,
)


def write_run(
    runs: Path, game: str, options: int, psi: float, seed: int, level: float, spread: float
) -> None:
    """A finished run as the sweep leaves it: config, result, progress, evaluation."""
    folder = runs / f"{game.split('/')[-1]}_o{options}_psi={psi}_seed={seed}"
    folder.mkdir(parents=True)
    config = {"env": game, "psi": psi, "n_options": options, "seed": seed}
    config |= {"variance_target": "deviation", "learning_rate": 1e-3, "ent_coef": 0.01}
    (folder / "config.json").write_text(json.dumps(config))
    (folder / "result.json").write_text(json.dumps(config))
    rows = ["update,global_step,episodic_return"]
    rows += [f"{k + 1},{1024 * (k + 1)},{level + (k % 3)}" for k in range(60)]
    (folder / "progress.csv").write_text("\n".join(rows) + "\n")
    (folder / "eval").mkdir()
    stochastic = {"mean_return": level, "std_return": spread, "cvar_10": level - 2 * spread}
    (folder / "eval" / "evaluation.json").write_text(json.dumps({"stochastic": stochastic}))


def write_small_experiment(out: Path) -> None:
    """SMALL's runs, finished: PPOC ~40 with spread 10, Safe-PPOC at psi 1.0 95% of its return
    with half the spread, at psi 0.5 (seeds 0-1 of Breakout) PPOC's, PPO ~30; one tuning run."""
    write_run(out / "tuning", "MinAtar/Breakout-v1", 2, 0.0, 0, 40.0, 10.0)
    for game in SMALL.games:
        for seed in range(3):
            write_run(out / "runs", game, 2, 0.0, seed, 40.0 + seed, 10.0 + seed)
            write_run(out / "runs", game, 2, 1.0, seed, 38.0 + seed, 5.0 + seed)
            write_run(out / "runs", game, 1, 0.0, seed, 30.0 + seed, 12.0)
            if game == SMALL.sweep_game and seed < 2:
                write_run(out / "runs", game, 2, 0.5, seed, 40.0, 10.0)


def test_the_report_applies_the_stated_rules(tmp_path: Path) -> None:
    # PPOC ~40 with spread 10; Safe-PPOC at psi 1.0 keeps 95% of the return with half the
    # spread (psi* = 1.0, its claims hold), at 0.5 it is PPOC's; PPO is reported beside them.
    out = tmp_path / "minatar"
    write_small_experiment(out)
    summary = reproduce_minatar(out, SMALL, report_only=True)
    assert summary["tuning"]["learning_rate"] == 1e-3
    assert summary["psi_rule"]["targets"]["deviation"]["psi_star"] == 1.0
    breakout = summary["games"]["MinAtar/Breakout-v1"]
    assert set(breakout["arms"]) == {"PPO", "PPOC", "Safe-PPOC"}
    assert breakout["arms"]["PPO"]["final_return"]["mean"] == pytest.approx(32.0, abs=0.1)
    assert breakout["arms"]["PPOC"]["final_return"]["seed_std"] == pytest.approx(1.0)
    claims = breakout["claims"]
    assert claims["std_ratio"] == pytest.approx(6.0 / 11.0)
    assert claims["cvar_difference"] == pytest.approx((39 - 12) - (41 - 22))
    assert claims["verdicts"] == {"higher CVaR_10%": "holds", "lower per-episode std": "holds"}
    report = (out / "report.md").read_text()
    assert "**Runs finished: 21 of 21**" in report and "**psi* = 1.0**" in report
    assert "Chosen: learning rate **0.001**" in report and "](risk_return.png)" in report
    assert "## psi* (MinAtar/Breakout-v1, seeds 0-1)" in report
    assert "tuned on PPOC over seed 0 of this game" in report
    assert "## Risk and return on each game" in report and "](risk_return_games.png)" in report
    files = ("report.md", "summary.json", "risk_return.png", "curves_breakout_v1.png")
    files += ("risk_return_games.png",)
    before = {f: (out / f).read_bytes() for f in files}
    assert main(["reproduce", "minatar", "--out", str(out), "--report-only", "--seeds", "3"]) == 0
    # The command's defaults are the full experiment (other settings): it reports on the same
    # runs, and the small settings' report is rebuilt byte for byte.
    reproduce_minatar(out, SMALL, report_only=True)
    assert before == {f: (out / f).read_bytes() for f in files}


def test_the_tables_show_each_seeds_final_return_in_the_order_of_the_seeds(
    tmp_path: Path,
) -> None:
    # write_run's final return is its level + 1.02; a collapsed seed is shown as it is, and the
    # runs are put in seed order whatever order they are read in.
    from safeoc.experiments.minatar import read_runs, render_report, summarise, tuning_rows

    out = tmp_path / "minatar"
    write_small_experiment(out)
    write_run(out / "runs", SMALL.sweep_game, 2, 0.25, 0, 0.0, 1.0)  # collapsed
    write_run(out / "runs", SMALL.sweep_game, 2, 0.25, 1, 40.0, 10.0)
    runs = read_runs(out / "runs")
    settings = MinatarSettings(**{**SMALL.__dict__, "psi_grid": (0.25, 0.5, 1.0)})
    summary = summarise(list(reversed(runs)), tuning_rows(out / "tuning"), settings)
    report = render_report(summary)
    assert "| its std over seeds | per seed | eval return |" in report
    assert "| Safe-PPOC | 0.25 | 2 | 21.0 | 28.3 | 1.0, 41.0 | 20.0 | 5.5 | 9.0 |" in report
    assert "| PPOC | 0.0 | 3 | 42.0 | 1.0 | 41.0, 42.0, 43.0 | 41.0 | 11.0 | 19.0 |" in report


def file_check(
    out: Path,
    run: str,
    median: float,
    within: float,
    states: int = 30,
    rollouts: int = 50,
    folder: str = "arm_checks",
) -> None:
    """A check of ``run`` filed as ``arm_check.check_arm`` files it."""
    where = out / folder / run
    where.mkdir(parents=True)
    head = {"median_ratio": median, "ratio_iqr": [median / 2, median * 2]}
    head |= {"within_factor_2": within, "calibrated": 0.67 <= median <= 1.5 and within >= 0.7}
    check = {
        "global_step": 4096,
        "settings": {"states": states, "rollouts": rollouts},
        "summary": {
            "variance": {"deviation": head, "constant": {**head, "calibrated": False}},
            "q_squared_error_over_variance_median": 0.02,
        },
    }
    (where / "critic_check.json").write_text(json.dumps(check))
    (where / "source.json").write_text(json.dumps({"run": run, "checkpoint": "its own"}))


def test_the_report_shows_the_oracles_check_of_safe_ppocs_seed_0_per_game(tmp_path: Path) -> None:
    # psi* = 1.0 in SMALL: the checks of seed 0 at psi 1.0 are reported, in the games' order;
    # a check of another run (PPOC, another psi, another seed) is not.
    out = tmp_path / "minatar"
    write_small_experiment(out)
    assert reproduce_minatar(out, SMALL, report_only=True)["arm_checks"] == []
    assert "variance critic against Monte Carlo" not in (out / "report.md").read_text()
    file_check(out, "Asterix-v1_o2_psi=1.0_seed=0", 1.2, 0.8)
    file_check(out, "Breakout-v1_o2_psi=1.0_seed=0", 0.9, 0.75)
    for other in (
        "Breakout-v1_o2_psi=0.0_seed=0",
        "Breakout-v1_o2_psi=0.5_seed=0",
        "Breakout-v1_o2_psi=1.0_seed=1",
    ):
        file_check(out, other, 7.0, 0.1)
    summary = reproduce_minatar(out, SMALL, report_only=True)
    rows = summary["arm_checks"]
    assert [(r["env"], r["psi"], r["run"].split("_")[-1]) for r in rows] == [
        ("MinAtar/Breakout-v1", 1.0, "seed=0"),
        ("MinAtar/Asterix-v1", 1.0, "seed=0"),
    ]
    report = (out / "report.md").read_text()
    section = report[report.index("variance critic against Monte Carlo") :]
    assert "30 states x 50 roll-outs" in section
    lines = [line for line in section.splitlines() if line.startswith("| MinAtar/")]
    assert lines == [
        "| MinAtar/Breakout-v1 | deviation | 1.0 | 4,096 | 0.90 [0.45, 1.80], 75% ok | "
        "0.90 [0.45, 1.80], 75% | 0.02 | its own |",
        "| MinAtar/Asterix-v1 | deviation | 1.0 | 4,096 | 1.20 [0.60, 2.40], 80% ok | "
        "1.20 [0.60, 2.40], 80% | 0.02 | its own |",
    ]
    assert summary["arm_rechecks"] == [] and "again with" not in report
    # The same checks with more roll-outs, filed apart: a section of their own, after the first.
    file_check(out, "Breakout-v1_o2_psi=1.0_seed=0", 1.0, 0.9, rollouts=200, folder="arm_rechecks")
    file_check(out, "Breakout-v1_o2_psi=0.0_seed=0", 7.0, 0.1, rollouts=200, folder="arm_rechecks")
    summary = reproduce_minatar(out, SMALL, report_only=True)
    assert [r["run"] for r in summary["arm_rechecks"]] == ["Breakout-v1_o2_psi=1.0_seed=0"]
    assert [r["run"] for r in summary["arm_checks"]] == [r["run"] for r in rows]
    report = (out / "report.md").read_text()
    again = report[report.index("again with 200 roll-outs per state") :]
    assert "The same checks on the same states" in again
    assert "30 states x 200 roll-outs" in again and "`arm_rechecks/RUN/critic_check.json`" in again
    assert [line for line in again.splitlines() if line.startswith("| MinAtar/")] == [
        "| MinAtar/Breakout-v1 | deviation | 1.0 | 4,096 | 1.00 [0.50, 2.00], 90% ok | "
        "1.00 [0.50, 2.00], 90% | 0.02 | its own |",
    ]
    first = report[: report.index("again with 200")]
    assert first.count("| MinAtar/") == 2 and "`arm_checks/RUN/critic_check.json`" in first


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"tuning_seeds": 0}, "tuning_seeds must be >= 1"),
        ({"learning_rates": ()}, "learning_rates must hold positive numbers"),
        ({"ent_coefs": (-0.1,)}, "ent_coefs must hold positive numbers"),
        ({"sweep_game": "MinAtar/Freeway-v1"}, "the sweep task 'MinAtar/Freeway-v1' must be"),
        ({"psi_grid": (0.0,)}, "psi_grid must hold psi > 0 only"),
        ({"check_states": 1}, "check_states must be >= 2"),
        ({"check_rollouts": 0}, "check_rollouts must be >= 2"),
        ({"recheck_rollouts": 1}, "recheck_rollouts must be 0 or >= 2, got 1"),
        ({"recheck_rollouts": -5}, "recheck_rollouts must be 0 or >= 2, got -5"),
    ],
)
def test_bad_settings_are_refused(kw: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MinatarSettings(**kw)  # type: ignore[arg-type]


def test_report_only_without_runs_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["reproduce", "minatar", "--out", str(tmp_path / "none"), "--report-only"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no runs to report on" in err[0]


def test_two_runs_of_one_setting_are_refused_but_ppo_beside_ppoc_is_not(tmp_path: Path) -> None:
    import shutil

    from safeoc.experiments.minatar import read_runs

    runs = tmp_path / "runs"
    write_run(runs, "MinAtar/Breakout-v1", 1, 0.0, 0, 30.0, 12.0)
    write_run(runs, "MinAtar/Breakout-v1", 2, 0.0, 0, 40.0, 10.0)
    assert sorted(r.n_options for r in read_runs(runs)) == [1, 2]
    shutil.copytree(runs / "Breakout-v1_o2_psi=0.0_seed=0", runs / "again")
    with pytest.raises(ValueError, match=r"two runs of MinAtar/Breakout-v1 options 2 psi 0\.0"):
        read_runs(runs)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"games": ("MinAtar/Astrix-v1",), "sweep_game": "MinAtar/Astrix-v1"}, "not a MinAtar"),
        ({"games": ("MinAtar/Breakout-v1",) * 2}, "games must be distinct"),
        ({"psi_grid": (0.5, 0.5)}, "psi_grid must not hold a psi twice"),
    ],
)
def test_bad_games_and_grids_are_refused(kw: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MinatarSettings(**kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("args", "stage_file", "message"),
    [
        (["--steps", "100"], "minatar_stage1.toml", "total_steps"),
        (["--eval-episodes", "200000"], "minatar_stage1.toml", "eval_episodes"),
        (["--psi-grid", "0.5,2e6"], "minatar_stage1.toml", "psi"),
        (["--tuning-steps", "100"], "minatar_tuning.toml", "total_steps"),
    ],
)
def test_a_setting_no_run_accepts_stops_the_command_before_any_run(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    args: list[str],
    stage_file: str,
    message: str,
) -> None:
    import safeoc.experiments.sweeps as sweeps

    def no_training(*args: object, **kwargs: object) -> None:
        raise AssertionError("a run was started")

    monkeypatch.setattr(sweeps, "run_sweep", no_training)
    out = tmp_path / "m"
    assert main(["reproduce", "minatar", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {stage_file}: ") and message in err[0]
    assert not out.exists()


def test_the_commands_defaults_are_the_planned_experiment(monkeypatch: pytest.MonkeyPatch) -> None:
    import safeoc.experiments.minatar as minatar

    seen: list[MinatarSettings] = []

    def capture(out: object, settings: MinatarSettings, **kwargs: object) -> dict:
        seen.append(settings)
        return {"runs_finished": 0, "runs_planned": 0, "games": {}}

    monkeypatch.setattr(minatar, "reproduce_minatar", capture)
    assert main(["reproduce", "minatar", "--out", "/nonexistent"]) == 0
    assert seen == [MinatarSettings()]
    args = ["--check-states", "4", "--check-rollouts", "6", "--recheck-rollouts", "0"]
    assert main(["reproduce", "minatar", "--out", "/nonexistent", *args]) == 0
    assert (seen[1].check_states, seen[1].check_rollouts, seen[1].recheck_rollouts) == (4, 6, 0)


PIPELINE = MinatarSettings(
    games=("MinAtar/Breakout-v1", "MinAtar/Asterix-v1"),
    psi_grid=(0.2, 0.5, 1.0),
    seeds=3,
    sweep_seeds=2,
    steps=4096,
    eval_episodes=7,
    learning_rates=(1e-4, 1e-3),
    ent_coefs=(0.003, 0.01),
    tuning_seeds=2,
    tuning_steps=2048,
)
# Made-up final returns: the tuning's best pair is (1e-3, 0.003); psi 0.5 is the largest psi
# within 90% of PPOC (an interior psi*); PPO is far below PPOC, so that its runs, were they read
# as PPOC's, would lower the bar and make psi* 1.0.
TUNING_LEVEL = {(1e-4, 0.003): 10, (1e-4, 0.01): 12, (1e-3, 0.003): 25, (1e-3, 0.01): 20}
STAGE_LEVEL = {0.0: 100.0, 0.2: 97.0, 0.5: 92.0, 1.0: 60.0}


def fake_training(calls: list[tuple[str, list]], budget: list[int]):
    """A stand-in for the sweep runner: writes each unfinished run of the sweep file as a
    finished one (its return from its settings), and stops like Ctrl-C when ``budget`` runs
    are spent."""
    from safeoc.experiments.sweeps import SweepOutcome, load_sweep
    from safeoc.runs import RunFolder

    def run_sweep(path: Path, out: Path, *args: object, **kwargs: object) -> SweepOutcome:
        sweep = load_sweep(path, out)
        calls.append((Path(path).name, list(sweep.runs)))
        for spec in sweep.runs:
            run = RunFolder(Path(spec.folder))
            if run.is_finished():
                continue
            if budget[0] == 0:
                raise KeyboardInterrupt
            budget[0] -= 1
            cfg = dict(spec.config)
            if cfg["total_steps"] == PIPELINE.tuning_steps:
                level = TUNING_LEVEL[cfg["learning_rate"], cfg["ent_coef"]]
            else:
                level = 10.0 if cfg["n_options"] == 1 else STAGE_LEVEL[cfg["psi"]]
            level += cfg["seed"]
            run.path.mkdir(parents=True)
            (run.path / "config.json").write_text(json.dumps(cfg))
            rows = ["update,global_step,episodic_return"]
            rows += [f"{k + 1},{1024 * (k + 1)},{level}" for k in range(60)]
            (run.path / "progress.csv").write_text("\n".join(rows) + "\n")
            if spec.eval_episodes:
                spread = 10.0 / (1 + 10 * cfg["psi"]) + cfg["seed"]
                cvar = level - 2 * spread
                stochastic = {"mean_return": level, "std_return": spread, "cvar_10": cvar}
                (run.path / "eval").mkdir()
                (run.path / "eval" / "evaluation.json").write_text(
                    json.dumps({"stochastic": stochastic})
                )
            (run.path / "result.json").write_text(json.dumps({"final_return": level}))
        return SweepOutcome([], [], 0)

    return run_sweep


def test_the_stages_follow_the_rules_through_an_interruption(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safeoc.experiments.minatar as minatar
    import safeoc.experiments.sweeps as sweeps

    calls: list[tuple[str, list]] = []
    budget = [8 + 8 + 2]  # the tuning, stage 1 and two of stage 2's runs (PPO on Breakout)
    monkeypatch.setattr(sweeps, "run_sweep", fake_training(calls, budget))
    checked: list[tuple[list[str], int, int, object]] = []

    def record_checks(
        runs: list[Path], out: Path, scratch: Path, states: int, rollouts: int, *args: object
    ) -> list:
        folder = args[2] if len(args) > 2 else "arm_checks"
        checked.append(([r.name for r in runs], states, rollouts, folder))
        return []

    monkeypatch.setattr(minatar, "check_arms", record_checks)
    out = tmp_path / "m"
    with pytest.raises(KeyboardInterrupt):
        reproduce_minatar(out, PIPELINE, echo=lambda line: None)
    budget[0] = -1  # no limit
    summary = reproduce_minatar(out, PIPELINE, echo=lambda line: None)
    assert [name for name, _ in calls] == [
        "minatar_tuning.toml",
        "minatar_stage1.toml",
        "minatar_stage2.toml",
        "minatar_tuning.toml",
        "minatar_stage1.toml",
        "minatar_stage2.toml",
    ]
    tuning, stage1, stage2 = (specs for _, specs in calls[3:])
    assert len(tuning) == 8 and {s.eval_episodes for s in tuning} == {0}
    assert {(s.config["n_options"], s.config["psi"]) for s in tuning} == {(2, 0.0)}
    # The tuned pair (1e-3, 0.003) and the evaluation reach every run of stages 1 and 2.
    for specs in (stage1, stage2):
        assert {(s.config["learning_rate"], s.config["ent_coef"]) for s in specs} == {(1e-3, 0.003)}
        assert {s.eval_episodes for s in specs} == {7}
        assert {s.config["total_steps"] for s in specs} == {4096}
    assert len(stage1) == 8 and len(stage2) == 8 + 14
    # psi* = 0.5 with PPO's runs on disk at the relaunch: PPO does not enter PPOC's mean.
    assert summary["psi_rule"]["targets"]["deviation"]["psi_star"] == 0.5
    assert {s.config["psi"] for s in stage2[8:] if s.config["n_options"] == 2} == {0.0, 0.5}
    assert summary["tuning"]["learning_rate"] == 1e-3 and summary["tuning"]["ent_coef"] == 0.003
    assert (summary["runs_finished"], summary["runs_planned"]) == (30, 30)
    for game in PIPELINE.games:
        arms = summary["games"][game]["arms"]
        assert {n: (a["psi"], a["seeds"]) for n, a in arms.items()} == {
            "PPO": (0.0, [0, 1, 2]),
            "PPOC": (0.0, [0, 1, 2]),
            "Safe-PPOC": (0.5, [0, 1, 2]),
        }
        claims = summary["games"][game]["claims"]
        assert claims["return_ratio"] == pytest.approx(93.0 / 101.0)
        assert claims["verdicts"] == {
            "higher CVaR_10%": "holds",
            "lower per-episode std": "holds",
        }
    report = (out / "report.md").read_text()
    assert "The runs of PPOC and Safe-PPOC on seeds 0-1 of this game are the psi sweep's" in report
    assert report.count("are the psi sweep's") == 1  # the sweep game only
    # The oracle is asked once (the first launch stopped in stage 2) for seed 0 of Safe-PPOC at
    # psi* on each game, in the games' order, and again for the same runs with more roll-outs.
    assert len(checked) == 2
    names, states, rollouts, folder = checked[0]
    assert (states, rollouts, folder) == (30, 50, "arm_checks")
    assert checked[1] == (names, 30, 200, "arm_rechecks")
    settings = [json.loads((out / "runs" / n / "config.json").read_text()) for n in names]
    assert [(c["env"], c["n_options"], c["psi"], c["seed"]) for c in settings] == [
        (game, 2, 0.5, 0) for game in PIPELINE.games
    ]


def test_the_report_counts_only_planned_evaluated_seeds(tmp_path: Path) -> None:
    # SMALL: psi* 1.0 from seeds 0-1 of Breakout; seeds 0-2 per arm. A seed outside the plan
    # (seed 3) enters no table, count or figure; a planned seed without its evaluation leaves
    # the claims unfinished.
    out = tmp_path / "minatar"
    write_small_experiment(out)
    for game in SMALL.games:
        write_run(out / "runs", game, 2, 1.0, 3, 0.0, 500.0)  # not planned
    write_run(out / "runs", SMALL.sweep_game, 2, 0.5, 2, -100.0, 500.0)  # not the sweep's seed
    evaluation = out / "runs" / "Breakout-v1_o2_psi=0.0_seed=2" / "eval" / "evaluation.json"
    stochastic = json.loads(evaluation.read_text())["stochastic"] | {"mean_return": 50.0}
    evaluation.write_text(json.dumps({"stochastic": stochastic}))  # PPOC's evaluations 40, 41, 50
    summary = reproduce_minatar(out, SMALL, report_only=True)
    assert (summary["runs_finished"], summary["runs_planned"]) == (21, 21)
    sweep = summary["psi_sweep"]["deviation"]["0.5"]
    # write_run logs level + (k % 3) over 60 updates: the last 50 average level + 1.02.
    assert sweep["seeds"] == [0, 1] and sweep["final_return"]["mean"] == pytest.approx(41.02)
    breakout = summary["games"]["MinAtar/Breakout-v1"]
    assert breakout["arms"]["Safe-PPOC"]["seeds"] == [0, 1, 2]
    assert breakout["arms"]["PPOC"]["eval_mean"]["seed_std"] == pytest.approx(
        float(np.std([40.0, 41.0, 50.0], ddof=1))
    )
    assert breakout["arms"]["PPOC"]["final_return"]["seed_std"] == pytest.approx(1.0)
    assert breakout["claims"]["return_ratio"] == pytest.approx(39.0 / (131.0 / 3))
    folder = out / "runs" / "Asterix-v1_o2_psi=1.0_seed=2"
    (folder / "eval" / "evaluation.json").unlink()
    summary = reproduce_minatar(out, SMALL, report_only=True)
    assert summary["games"]["MinAtar/Asterix-v1"]["claims"] == {
        "unfinished": {"Safe-PPOC": 2, "PPOC": 3}
    }
    assert "verdicts" in summary["games"]["MinAtar/Breakout-v1"]["claims"]
    (out / "runs" / "Breakout-v1_o2_psi=0.0_seed=1" / "eval" / "evaluation.json").unlink()
    summary = reproduce_minatar(out, SMALL, report_only=True)
    assert summary["games"]["MinAtar/Breakout-v1"]["claims"] == {
        "unfinished": {"Safe-PPOC": 3, "PPOC": 2}
    }


def test_the_tuning_rule_reads_each_pair_once_on_the_tuning_seeds(tmp_path: Path) -> None:
    from safeoc.experiments.minatar import tuning_rows

    s = MinatarSettings(learning_rates=(3e-4, 1e-3), ent_coefs=(0.003, 0.01))
    rows = [
        tuning_row(lr, ent, seed, 10.0)
        for lr in s.learning_rates
        for ent in s.ent_coefs
        for seed in range(2)
    ]
    rows.remove(tuning_row(3e-4, 0.01, 0, 10.0))
    rows.append(tuning_row(3e-4, 0.01, 2, 50.0))  # seed 2 is not a tuning seed
    with pytest.raises(ValueError, match=r"lr 0\.0003, entropy 0\.01 has seeds \[1\] of \[0, 1\]"):
        choose_tuning(rows, s)
    rows.append(tuning_row(3e-4, 0.01, 1, 10.0))  # seed 1 twice, seed 0 still missing
    with pytest.raises(ValueError, match=r"entropy 0\.01 has seeds \[1, 1\] of \[0, 1\]"):
        choose_tuning(rows, s)
    # (3e-4, 0.003) and (1e-3, 0.01) are equally near Pgx's pair: the smaller learning rate.
    tied = [
        tuning_row(lr, ent, seed, 10.0)
        for lr, ent in ((3e-4, 0.003), (1e-3, 0.01))
        for seed in (0, 1)
    ]
    tied += [
        tuning_row(lr, ent, seed, 0.0)
        for lr, ent in ((3e-4, 0.01), (1e-3, 0.003))
        for seed in (0, 1)
    ]
    chosen = choose_tuning(tied, s)
    assert (chosen["learning_rate"], chosen["ent_coef"]) == (3e-4, 0.003)
    # The folder: an unfinished run is no row, and two runs of one pair and seed stop it.
    folder = tmp_path / "tuning"
    write_run(folder, "MinAtar/Breakout-v1", 2, 0.0, 0, 40.0, 10.0)
    write_run(folder, "MinAtar/Breakout-v1", 2, 0.0, 1, 40.0, 10.0)
    (folder / "Breakout-v1_o2_psi=0.0_seed=1" / "result.json").unlink()
    (row,) = tuning_rows(folder)
    # write_run logs 40 + (k % 3) over 60 updates: the final return averages the last 50.
    assert (row["seed"], row["final_return"]) == (0, pytest.approx(41.02))
    import shutil

    shutil.copytree(folder / "Breakout-v1_o2_psi=0.0_seed=0", folder / "again")
    with pytest.raises(ValueError, match=r"two runs of lr 0\.001 entropy 0\.01 seed 0"):
        tuning_rows(folder)


def test_the_defaults_are_the_written_plan() -> None:
    # docs/deep.md ("MinAtar's games") and examples/sweeps/minatar_tuning.toml.
    s = MinatarSettings()
    assert s.games == ("MinAtar/Breakout-v1", "MinAtar/Asterix-v1", "MinAtar/Seaquest-v1")
    assert (s.sweep_game, s.psi_grid) == ("MinAtar/Breakout-v1", (0.05, 0.1, 0.2, 0.5, 1.0))
    assert (s.seeds, s.sweep_seeds, s.steps, s.tolerance, s.eval_episodes) == (
        5,
        3,
        2_000_000,
        0.9,
        100,
    )
    assert (s.learning_rates, s.ent_coefs) == ((1e-4, 3e-4, 1e-3), (0.003, 0.01))
    assert (s.tuning_seeds, s.tuning_steps) == (2, 1_000_000)


def test_the_games_figure_shows_each_seeds_policy_and_each_arms_means(tmp_path: Path) -> None:
    from safeoc.experiments.minatar import read_runs, summarise, tuning_rows
    from safeoc.plotting.risky import arms_risk_return_figure

    out = tmp_path / "minatar"
    write_small_experiment(out)
    summary = summarise(read_runs(out / "runs"), tuning_rows(out / "tuning"), SMALL)
    games = {game: entry["arms"] for game, entry in summary["games"].items()}
    games["MinAtar/Seaquest-v1"] = {}  # no finished run: no panel
    fig = arms_risk_return_figure(games)
    panels = [ax for ax in fig.axes if ax.lines]
    assert [ax.get_title() for ax in panels] == list(SMALL.games)
    lines = {line.get_label(): line for line in panels[0].lines if line.get_label() != "_seeds"}
    assert set(lines) == {"PPO", "PPOC", "Safe-PPOC"}
    # write_run: per seed, evaluation mean level and per-episode std spread; PPOC 40+s, 10+s.
    seeds = [line for line in panels[0].lines if line.get_label() == "_seeds"]
    ppoc = next(line for line in seeds if line.get_color() == lines["PPOC"].get_color())
    assert list(ppoc.get_xdata()) == [10.0, 11.0, 12.0]
    assert list(ppoc.get_ydata()) == [40.0, 41.0, 42.0]
    assert (lines["PPOC"].get_xdata()[0], lines["PPOC"].get_ydata()[0]) == (11.0, 41.0)
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_each_arm_of_the_curves_has_its_own_colour() -> None:
    from safeoc.plotting.risky import COLOURS

    arms = ("PPO", "PPOC", "Safe-PPOC", "Safe-PPOC (td)")
    assert len({COLOURS[arm] for arm in arms}) == len(arms)
