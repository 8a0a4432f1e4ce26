"""The experiment engine (``experiments/engine.py``): experiment files, their stages and rules,
the statistics and verdicts, and the committed experiments' reports rebuilt from their runs."""

from __future__ import annotations

import gzip
import json
import math
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats

from safeoc.cli import main
from safeoc.experiments import engine
from safeoc.experiments.engine import Claim, ExperimentError, load_experiment, reproduce
from safeoc.experiments.sweeps import SweepOutcome, load_sweep
from safeoc.runs import RunFolder

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ("mujoco", "risky_mujoco", "minatar")
FOUR_ROOMS = ("fourrooms_deep", "pointfourrooms_deep")
# Experiments whose seeds grow by results/power_plan.md, and each one's pilot: its file's text
# before the extension (the old text, the pilot's), for the numbers the engine must keep.
GROWING = {
    "risky_mujoco": ("seeds = 15\n", "seeds = 10\n"),
    "minatar": ('seeds = { "MinAtar/Breakout-v1" = 45 }\n', ""),
}  # written by the engine from the start: nothing "before" it
STUDIES = ("critic_study", "critic_loss_study")
BEFORE = ROOT / "tests" / "data" / "summary_numbers_before.json.gz"
FILED = ("arm_checks", "arm_rechecks", "critic_calibration.json", "provenance.json")


# -- the committed experiments -----------------------------------------------------------------


def rebuild(name: str, experiment: str, out: Path) -> dict[str, Any]:
    """The committed experiment ``name``'s report rebuilt by the engine, with the experiment
    file ``experiment``, from its committed run folders (linked, not copied) and filed checks,
    into the fresh folder ``out``."""
    committed = ROOT / "results" / name
    tabular = out.parent / "fourrooms"  # the tabular report the four-rooms ones stand beside
    if not tabular.exists():
        tabular.symlink_to(ROOT / "results" / "fourrooms")
    for folder in ("runs", "tuning"):
        if (committed / folder).is_dir():
            (out / folder).symlink_to(committed / folder)
    for filed in FILED:
        source = committed / filed
        if source.is_dir():
            shutil.copytree(source, out / filed)
        elif source.is_file():
            shutil.copy(source, out / filed)
    return reproduce(load_experiment(experiment), out, report_only=True, echo=lambda line: None)


@pytest.fixture(scope="module")
def rebuilt(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict[str, Any]]]:
    """Each committed experiment's report rebuilt from its committed runs; for a growing one
    also its pilot's (``NAME pilot``: the file before the extension, over the same runs)."""
    found = {}
    for name in COMMITTED + FOUR_ROOMS + STUDIES:
        out = tmp_path_factory.mktemp(name)
        found[name] = (out, rebuild(name, name, out))
        if name in GROWING:
            old, new = GROWING[name]
            text = engine.experiment_path(name).read_text()
            assert old in text, f"{name}'s file no longer grows by {old!r}"
            pilot = tmp_path_factory.mktemp("pilots") / f"{name}.toml"
            pilot.write_text(text.replace(old, new))
            out = tmp_path_factory.mktemp(name + "_pilot")
            found[name + " pilot"] = (out, rebuild(name, str(pilot), out))
    return found


def numbers(value: Any, out: set[float]) -> set[float]:
    """Every finite number in a JSON value, to 9 significant digits."""
    if isinstance(value, dict):
        for v in value.values():
            numbers(v, out)
    elif isinstance(value, list | tuple):
        for v in value:
            numbers(v, out)
    elif isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        out.add(float(f"{value:.9g}"))
    return out


# The claim tables' keys before the engine, by the engine's pair names.
OLD_PAIRS = {
    "claims": "Safe-PPOC vs PPOC",
    "claims_new": "Safe-PPOC (deviation) vs PPOC",
}


@pytest.mark.parametrize("name", COMMITTED)
def test_every_number_and_verdict_of_the_reports_before_the_engine_is_kept(
    rebuilt: dict[str, tuple[Path, dict[str, Any]]], name: str
) -> None:
    # BEFORE holds every number and verdict of the three summary.json files as the experiments'
    # own modules wrote them (commit fc53cd7), before one engine replaced them; a growing
    # experiment's are its pilot's.
    before = json.loads(gzip.decompress(BEFORE.read_bytes()))["experiments"][name]
    out, _ = rebuilt[name + " pilot" if name in GROWING else name]
    summary = json.loads((out / "summary.json").read_text())
    found = numbers(summary, set())
    missing = [x for x in before["numbers"] if x not in found]
    assert not missing, f"{len(missing)} numbers of {name}'s summary are gone, e.g. {missing[:5]}"
    verdicts = {}
    for key, old in before["verdicts"].items():
        task, pair = key.split(" | ")
        verdicts[key] = summary["tasks"][task]["pairs"][OLD_PAIRS.get(pair, pair)]["verdicts"]
        assert verdicts[key] == old, key
    assert len(verdicts) == sum(
        "verdicts" in c for t in summary["tasks"].values() for c in t["pairs"].values()
    )


@pytest.mark.parametrize("name", COMMITTED + FOUR_ROOMS + STUDIES)
def test_report_only_rebuilds_the_committed_report_byte_for_byte(
    rebuilt: dict[str, tuple[Path, dict[str, Any]]], name: str
) -> None:
    out, _ = rebuilt[name]
    for file in ("report.md", "summary.json"):
        assert (out / file).read_bytes() == (ROOT / "results" / name / file).read_bytes(), file


@pytest.mark.parametrize("name", COMMITTED + FOUR_ROOMS)
def test_the_plan_is_exactly_the_committed_runs(
    rebuilt: dict[str, tuple[Path, dict[str, Any]]], name: str
) -> None:
    # Every run folder committed is a run of the file's plan (with the psi its rules give), each
    # finished one with the settings the plan names; every planned run is there, finished,
    # unless the experiment is growing (results/power_plan.md), when the report counts the rest.
    out, summary = rebuilt[name]
    exp = load_experiment(name)
    tuned = engine.tuned_settings(summary["tuning"], exp)
    base = engine.stage_base(exp, tuned)
    psi = engine.psi_used(summary["psi_rule"])
    plan = {}
    for run in engine.planned(exp, psi):
        entry = dict(run.entry)
        plan[engine.run_folder(out / "runs", base, entry, run.seed).name] = {
            **entry,
            "seed": run.seed,
        }
    committed = sorted(p.name for p in (out / "runs").iterdir() if p.is_dir())
    assert set(committed) <= set(plan)
    finished = [f for f in committed if RunFolder(out / "runs" / f).is_finished()]
    for folder in finished:
        config = RunFolder(out / "runs" / folder).read_settings()
        assert {k: config[k] for k in plan[folder]} == plan[folder]
        assert config["total_steps"] == base["total_steps"]
    if summary["runs_finished"] < summary["runs_planned"]:
        assert name in GROWING, f"{name} has unfinished runs but is not growing"
    else:
        assert finished == sorted(plan)
    assert summary["unplanned"] == []


@pytest.mark.parametrize("name", STUDIES)
def test_every_filed_check_of_a_study_is_of_a_planned_run_at_a_planned_step_or_said(
    rebuilt: dict[str, tuple[Path, dict[str, Any]]], name: str
) -> None:
    # A study's checks are its results (its runs are not kept): each is of a run of the file's
    # plan, with the plan's settings, and each planned run is checked at every step of check_at
    # once its study has got there.
    out, summary = rebuilt[name]
    exp = load_experiment(name)
    plan = {
        engine.run_folder(out / "runs", exp.base, dict(r.entry), r.seed).name: dict(r.entry)
        for r in engine.planned(exp, None)
    }
    checked: dict[str, set[int]] = {}
    for check in summary["checks"]:
        assert check["run"] in plan
        config = json.loads((out / "runs" / check["run"] / "config.json").read_text())
        assert {k: config[k] for k in plan[check["run"]]} == plan[check["run"]]
        assert (check["states"], check["rollouts"]) == (exp.study.states, exp.study.rollouts)
        checked.setdefault(check["run"], set()).add(check["step"])
    assert exp.study is not None
    if name == "critic_study":  # finished: every run checked at its final step
        assert set(checked) == set(plan)
        assert all(set(exp.study.check_at) <= steps for steps in checked.values())


# -- a small experiment, trained by a stand-in for the sweep runner ----------------------------

SMALL = """
name = "small"
title = "A small experiment"
tasks = ["CartPole-v1", "Acrobot-v1"]
seeds = 3
eval_episodes = 4
resamples = 500
columns = ["final_return:mean_ci", "final_return:seed_std", "eval_std:mean"]
pairs = [["Safe", "PPOC"]]

[base]
total_steps = 4096
n_steps = 128

[arms.PPO]
n_options = 1
psi = 0.0
seeds = 2

[arms.PPOC]
n_options = 2
psi = 0.0

[arms.Safe]
n_options = 2

[tuning]
task = "CartPole-v1"
arm = "PPOC"
grid = { learning_rate = [0.0001, 0.001], ent_coef = [0.003, 0.01] }
seeds = 2
steps = 2048
reference = { learning_rate = 0.0003, ent_coef = 0.01 }

[psi_rule]
task = "CartPole-v1"
seeds = 2
grid = [0.5, 1.0, 2.0]
baseline = "PPOC"
tolerance = 0.9

[comparisons]
std_ratio = { metric = "eval_std", statistic = "mean_ratio" }
return_ratio = { metric = "eval_mean", statistic = "mean_ratio" }

[[claims]]
name = "lower per-episode std"
comparison = "std_ratio"
below = 1.0
rule = "holds"

[[checks]]
arms = ["Safe"]
states = 3
rollouts = 2
folder = "arm_checks"
"""

# The stand-in's returns: PPOC 100, Safe-PPOC 95 at psi 0.5, 92 at psi 1 (both within 90%), 50 at
# psi 2; PPO 80; the tuning's best pair (1e-3, 0.003), the tie (1e-4, 0.01) nearer Pgx's below it.
LEVEL = {0.0: 100.0, 0.5: 95.0, 1.0: 92.0, 2.0: 50.0}
TUNING = {(1e-4, 0.003): 10.0, (1e-4, 0.01): 30.0, (1e-3, 0.003): 30.0, (1e-3, 0.01): 20.0}


def write_finished(spec: Any) -> None:
    """A finished run as the sweep runner leaves it (config, progress, evaluation, result)."""
    cfg, folder = dict(spec.config), Path(spec.folder)
    if cfg["total_steps"] == 2048:
        level = TUNING[cfg["learning_rate"], cfg["ent_coef"]]
    else:
        level = 80.0 if cfg["n_options"] == 1 else LEVEL[cfg["psi"]]
    level += cfg["seed"]
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(cfg))
    rows = ["update,global_step,episodic_return"]
    rows += [f"{k + 1},{128 * (k + 1)},{level}" for k in range(60)]
    (folder / "progress.csv").write_text("\n".join(rows) + "\n")
    if spec.eval_episodes:
        spread = 10.0 / (1 + cfg["psi"]) + cfg["seed"]
        (folder / "eval").mkdir()
        stochastic = {"mean_return": level, "std_return": spread, "cvar_10": level - 2 * spread}
        (folder / "eval" / "evaluation.json").write_text(json.dumps({"stochastic": stochastic}))
    (folder / "result.json").write_text(json.dumps({"final_return": level}))


def fake_sweeps(calls: list[tuple[str, list]], budget: list[int]) -> Any:
    """``run_sweep`` that writes each unfinished run as finished, and stops like Ctrl-C when
    ``budget`` runs are spent (-1: never)."""

    def run_sweep(path: Path, out: Path, *args: object, **kwargs: object) -> SweepOutcome:
        sweep = load_sweep(path, out)
        calls.append((Path(path).name, list(sweep.runs)))
        for spec in sweep.runs:
            if RunFolder(spec.folder).is_finished():
                continue
            if budget[0] == 0:
                raise KeyboardInterrupt
            budget[0] -= 1
            write_finished(spec)
        return SweepOutcome([], [], 0)

    return run_sweep


@pytest.fixture
def small(tmp_path: Path) -> Path:
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    return path


def test_the_stages_follow_the_rules_through_an_interruption(
    small: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safeoc.experiments.arm_check as arm_check
    import safeoc.experiments.sweeps as sweeps

    calls: list[tuple[str, list]] = []
    budget = [8 + 10]  # the tuning (4 pairs x 2 seeds) and 10 of stage 1's runs
    monkeypatch.setattr(sweeps, "run_sweep", fake_sweeps(calls, budget))
    checked: list[tuple[list[str], int, int, str]] = []

    def record(runs: list[Path], out: Path, scratch: Path, states: int, rollouts: int, *a: Any):
        checked.append(([r.name for r in runs], states, rollouts, a[2]))
        return []

    monkeypatch.setattr(arm_check, "check_arms", record)
    exp, out = load_experiment(str(small)), tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        reproduce(exp, out, echo=lambda line: None)
    budget[0] = -1
    lines: list[str] = []
    summary = reproduce(exp, out, echo=lines.append)
    assert [name for name, _ in calls] == [
        "small_stage0.toml",
        "small_stage1.toml",
        "small_stage0.toml",
        "small_stage1.toml",
        "small_stage2.toml",
    ]
    tuning, stage1, stage2 = (specs for _, specs in calls[2:])
    # The tuning: PPOC on CartPole over the grid, unevaluated; the best mean (30) is tied by
    # (1e-4, 0.01), one decade nearer Pgx's (3e-4, 0.01) than (1e-3, 0.003) is: it wins.
    assert len(tuning) == 8 and {s.eval_episodes for s in tuning} == {0}
    assert {(s.config["env"], s.config["n_options"], s.config["psi"]) for s in tuning} == {
        ("CartPole-v1", 2, 0.0)
    }
    assert (summary["tuning"]["learning_rate"], summary["tuning"]["ent_coef"]) == (1e-4, 0.01)
    for specs in (stage1, stage2):
        assert {(s.config["learning_rate"], s.config["ent_coef"]) for s in specs} == {(1e-4, 0.01)}
        assert {s.eval_episodes for s in specs} == {4}
    # Stage 1: PPOC on the sweep's 2 seeds, 3 psi x 2 seeds, then PPO (2 x 2 tasks) and PPOC on
    # the seeds it lacks (1 + 3); stage 2 adds Safe-PPOC at psi* = 1.0 (the largest within 90%
    # of PPOC), seed 2 on CartPole and seeds 0-2 on Acrobot.
    sweep = [(s.config["psi"], s.config["seed"]) for s in stage1[:8]]
    assert sweep == [(0.0, 0), (0.0, 1), (0.5, 0), (0.5, 1), (1.0, 0), (1.0, 1), (2.0, 0), (2.0, 1)]
    assert len(stage1) == 8 + 4 + 4 and len(stage2) == len(stage1) + 4
    assert [(s.config["env"], s.config["psi"], s.config["seed"]) for s in stage2[-4:]] == [
        ("CartPole-v1", 1.0, 2),
        ("Acrobot-v1", 1.0, 0),
        ("Acrobot-v1", 1.0, 1),
        ("Acrobot-v1", 1.0, 2),
    ]
    rule = summary["psi_rule"]
    assert rule["baseline_mean_final_return"] == 100.5 and rule["bar"] == pytest.approx(90.45)
    assert rule["arms"]["Safe"]["psi_star"] == 1.0
    assert rule["arms"]["Safe"]["mean_final_return_by_psi"] == {
        "0.5": 95.5,
        "1.0": 92.5,
        "2.0": 50.5,
    }
    assert "psi* = {'Safe': 1.0}" in lines
    assert (summary["runs_finished"], summary["runs_planned"]) == (8 + 20, 8 + 20)
    for task in ("CartPole-v1", "Acrobot-v1"):
        t = summary["tasks"][task]
        assert {n: (g["psi"], g["seeds"]) for n, g in t["arms"].items()} == {
            "PPO": (0.0, [0, 1]),
            "PPOC": (0.0, [0, 1, 2]),
            "Safe": (1.0, [0, 1, 2]),
        }
        c = t["pairs"]["Safe vs PPOC"]
        # per-episode std 10/2 + seed against 10 + seed: (5+6+7)/(10+11+12) = 18/33.
        assert c["std_ratio"] == pytest.approx(18 / 33) and c["return_ratio"] == pytest.approx(
            93 / 101
        )
        assert c["verdicts"] == {"lower per-episode std": "holds"}
    # The oracle checked seed 0 of Safe-PPOC at psi* on each task, on both launches' ends only.
    assert len(checked) == 1
    names, states, rollouts, folder = checked[0]
    assert (states, rollouts, folder) == (3, 2, "arm_checks")
    configs = [json.loads((out / "runs" / n / "config.json").read_text()) for n in names]
    assert [(c["env"], c["psi"], c["seed"]) for c in configs] == [
        ("CartPole-v1", 1.0, 0),
        ("Acrobot-v1", 1.0, 0),
    ]
    report = (out / "report.md").read_text()
    assert "- Safe: **psi* = 1.0**" in report and "Runs finished: 28 of 28" in report
    # Launched again, nothing is trained and the report is the same.
    calls.clear()
    reproduce(exp, out, echo=lambda line: None)
    assert (out / "report.md").read_text() == report


def test_a_psi_the_main_runs_were_trained_with_is_used_and_said(
    small: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safeoc.experiments.sweeps as sweeps

    text = small.read_text().replace(
        "tolerance = 0.9", 'tolerance = 0.9\ntrained_with = { Safe = 0.5 }\ntrained_with_why = "X."'
    )
    small.write_text(text)
    monkeypatch.setattr(sweeps, "run_sweep", fake_sweeps([], [-1]))
    monkeypatch.setattr("safeoc.experiments.arm_check.check_arms", lambda *a, **k: [])
    summary = reproduce(load_experiment(str(small)), tmp_path / "o", echo=lambda line: None)
    assert summary["psi_rule"]["arms"]["Safe"] | {"mean_final_return_by_psi": None} == {
        "psi_star": 1.0,
        "trained_with": 0.5,
        "no_psi_within_bar": False,
        "mean_final_return_by_psi": None,
    }
    assert summary["tasks"]["Acrobot-v1"]["arms"]["Safe"]["psi"] == 0.5
    report = (tmp_path / "o" / "report.md").read_text()
    assert "**psi* = 1.0**; **its main runs were trained with psi = 0.5**: X." in report


def test_a_folder_outside_the_plan_is_named_not_counted(
    small: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safeoc.experiments.sweeps as sweeps

    monkeypatch.setattr(sweeps, "run_sweep", fake_sweeps([], [-1]))
    monkeypatch.setattr("safeoc.experiments.arm_check.check_arms", lambda *a, **k: [])
    exp, out = load_experiment(str(small)), tmp_path / "o"
    before = reproduce(exp, out, echo=lambda line: None)
    ppoc = next(
        p for p in (out / "runs").iterdir() if "psi=0.0" in p.name and "n_options=2" in p.name
    )
    shutil.copytree(ppoc, out / "runs" / "another_ppoc")
    after = engine.report(exp, out)
    assert after["unplanned"] == ["another_ppoc"]
    assert after["tasks"] == before["tasks"]
    assert (
        "1 folder of runs/ is not a run of this plan: another_ppoc"
        in (out / "report.md").read_text()
    )


def test_an_arm_may_have_more_seeds_on_one_task(
    small: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import safeoc.experiments.sweeps as sweeps

    text = small.read_text().replace(
        "[arms.PPOC]\nn_options = 2\n",
        '[arms.PPOC]\nn_options = 2\nseeds = { "Acrobot-v1" = 5 }\n',
    )
    text = text.replace("[arms.Safe]\n", '[arms.Safe]\nseeds = { "Acrobot-v1" = 5 }\n')
    small.write_text(text)
    exp = load_experiment(str(small))
    assert exp.arms["PPOC"].seeds_on("Acrobot-v1") == 5
    assert exp.arms["PPOC"].seeds_on("CartPole-v1") == 3
    monkeypatch.setattr(sweeps, "run_sweep", fake_sweeps([], [-1]))
    monkeypatch.setattr("safeoc.experiments.arm_check.check_arms", lambda *a, **k: [])
    out = tmp_path / "o"
    summary = reproduce(exp, out, echo=lambda line: None)
    plan = {}
    for run in engine.planned(exp, engine.psi_used(summary["psi_rule"])):
        if run.psi == 0.0 or run.arm == "Safe":
            plan.setdefault((run.arm, run.task), []).append(run.seed)
    assert plan[("PPOC", "Acrobot-v1")] == [0, 1, 2, 3, 4]
    assert plan[("PPOC", "CartPole-v1")][-1] == 2
    assert plan[("Safe", "Acrobot-v1")] == [0, 1, 2, 3, 4]
    for task, n in (("Acrobot-v1", 5), ("CartPole-v1", 3)):
        t = summary["tasks"][task]
        assert t["arms"]["Safe"]["seeds"] == list(range(n))
        assert "verdicts" in t["pairs"]["Safe vs PPOC"]
    assert "on 3 (5 on Acrobot-v1) seeds" in (out / "report.md").read_text()
    ppoc_4 = "env=Acrobot-v1_n_options=2_psi=0.0_seed=4_"
    shutil.rmtree(next(p for p in (out / "runs").iterdir() if p.name.startswith(ppoc_4)))
    engine.report(exp, out)  # one run of the five gone: the pair waits, and says for what
    report = (out / "report.md").read_text()
    assert "unfinished (Safe 5 of its 5 seeds, PPOC 4 of its 5 seeds)" in report
    small.write_text(text.replace('"Acrobot-v1" = 5', '"Pendulum-v1" = 5', 1))
    with pytest.raises(ExperimentError, match=r"seeds names tasks \['Pendulum-v1'\]"):
        load_experiment(str(small))
    small.write_text(text.replace('"Acrobot-v1" = 5', '"Acrobot-v1" = 0', 1))
    with pytest.raises(ExperimentError, match="seeds: Acrobot-v1 must be >= 1, got 0"):
        load_experiment(str(small))


# -- verdicts and statistics -------------------------------------------------------------------


def claim(rule: str, side: str = "below", bound: float = 1.0, test: str | None = None) -> Claim:
    return Claim("c", "x", side, bound, rule, test)


@pytest.mark.parametrize(
    ("rule", "side", "value", "ci", "extra", "verdict"),
    [
        ("holds", "below", 0.8, [0.7, 0.9], {"return_ratio": 0.95}, "holds"),
        ("holds", "below", 0.8, [0.7, 0.9], {"return_ratio": 0.85}, "holds at a return cost"),
        ("holds", "below", 1.2, [1.1, 1.3], {"return_ratio": 1.0}, "is contradicted"),
        ("holds", "below", 0.9, [0.7, 1.1], {"return_ratio": 1.0}, "inconclusive"),
        ("holds", "above", 5.0, [1.0, 9.0], {"return_ratio": 1.0}, "holds"),
        ("holds", "above", 5.0, [math.nan, math.nan], {"return_ratio": 1.0}, "inconclusive"),
        ("reproduced", "below", 1.1, [0.5, 0.95], {}, "not reproduced"),  # the value decides
        ("reproduced", "below", 0.8, [0.7, 0.9], {}, "reproduced"),
        ("reproduced", "below", 0.8, [0.7, 1.1], {}, "inconclusive"),
        ("reproduced", "below", 0.8, [0.7, 0.9], {"p": 0.2}, "inconclusive"),  # the test fails
        ("reproduced", "below", 0.8, [0.7, 0.9], {"p": 0.01}, "reproduced"),
        # At the edges: a CI touching the bound decides nothing; a return ratio of exactly the
        # bar holds; a value at the bound is not on its side; p = 0.05 is not below 0.05.
        ("holds", "below", 0.8, [0.7, 1.0], {"return_ratio": 1.0}, "inconclusive"),
        ("holds", "above", 5.0, [0.0, 9.0], {"return_ratio": 1.0}, "inconclusive"),
        ("holds", "below", 1.2, [1.0, 1.3], {"return_ratio": 1.0}, "inconclusive"),
        ("holds", "below", 0.8, [0.7, 0.9], {"return_ratio": 0.9}, "holds"),
        ("reproduced", "below", 1.0, [0.5, 0.95], {}, "not reproduced"),
        ("reproduced", "below", 0.8, [0.7, 0.9], {"p": 0.05}, "inconclusive"),
    ],
)
def test_a_verdict_follows_its_stated_rule(
    rule: str, side: str, value: float, ci: list[float], extra: dict, verdict: str
) -> None:
    c = {"x": value, "x_ci95": ci, **extra}
    bound = 0.0 if side == "above" else 1.0
    assert (
        engine.VERDICTS[rule](c, claim(rule, side, bound, "p" if "p" in extra else None)) == verdict
    )


@pytest.mark.parametrize(
    ("value", "high", "verdict"),
    [
        (0.95, 1.05, "reproduced"),
        (0.95, 0.99, "inconclusive"),
        (0.85, 1.1, "inconclusive"),
        (0.8, 0.89, "not reproduced"),
        (0.9, 1.0, "reproduced"),  # at the bound, reaching 1 exactly: both "at least"
        (0.85, 0.9, "inconclusive"),  # a CI ending at the bound is not below it
    ],
)
def test_comparable_return_needs_the_ratio_at_the_bound_and_its_ci_reaching_one(
    value: float, high: float, verdict: str
) -> None:
    c = {"x": value, "x_ci95": [0.5, high]}
    assert engine.comparable_verdict(c, claim("comparable", "above", 0.9)) == verdict


def test_the_comparisons_are_the_stated_statistics_with_bootstrap_intervals(small: Path) -> None:
    # Each statistic against its definition computed here, the Brown-Forsythe test against the
    # one-way ANOVA of absolute deviations from the medians it is, and each CI against a plain
    # percentile bootstrap loop (20,000 resamples; the engine's is scipy's with 500).
    exp = load_experiment(str(small))
    comparisons = {
        "ratio": ("eval_std", "mean_ratio", "r"),
        "difference": ("eval_std", "mean_difference", "d"),
        "spread": ("eval_std", "std_ratio", "s"),
        "p": ("eval_std", "brown_forsythe_p", "p"),
    }
    exp = replace(exp, comparisons=comparisons, claims=(), resamples=20_000)
    rng = np.random.default_rng(3)
    x, y = rng.lognormal(1.0, 0.4, 10), rng.lognormal(1.3, 0.5, 12)
    c = engine.compare(exp, [{"eval_std": v} for v in x], [{"eval_std": v} for v in y], seed=0)
    assert c["ratio"] == pytest.approx(x.sum() / 10 / (y.sum() / 12), rel=1e-12)
    assert c["difference"] == pytest.approx(x.mean() - y.mean(), rel=1e-12)
    assert c["spread"] == pytest.approx(
        math.sqrt(((x - x.mean()) ** 2).sum() / 9) / math.sqrt(((y - y.mean()) ** 2).sum() / 11)
    )
    deviations = (np.abs(x - np.median(x)), np.abs(y - np.median(y)))
    assert c["p"] == pytest.approx(stats.f_oneway(*deviations).pvalue, rel=1e-9)
    assert "p_ci95" not in c
    draws = np.random.default_rng(1)
    for name, statistic in (
        ("ratio", lambda a, b: a.mean() / b.mean()),
        ("difference", lambda a, b: a.mean() - b.mean()),
    ):
        values = [statistic(draws.choice(x, 10), draws.choice(y, 12)) for _ in range(20_000)]
        low, high = np.percentile(values, [2.5, 97.5])
        width = high - low
        assert c[name + "_ci95"][0] == pytest.approx(low, abs=0.03 * width)
        assert c[name + "_ci95"][1] == pytest.approx(high, abs=0.03 * width)


def test_a_groups_statistics_are_the_stated_ones(small: Path) -> None:
    exp = load_experiment(str(small))
    values = [3.0, 1.0, 8.0, 5.0, 2.0, 9.0, 4.0, 7.0]
    runs = [
        {"seed": k, "psi": 0.0, **{m: math.nan for m in engine.RUN_METRICS}, "final_return": v}
        for k, v in enumerate(values)
    ]
    g = engine.group_stats(exp, runs, seed=0)
    assert set(g) == {"seeds", "psi", "final_return"}  # a metric no run has is left out
    f = g["final_return"]
    assert f["per_seed"] == values and f["mean"] == pytest.approx(39 / 8)
    assert f["seed_std"] == pytest.approx(math.sqrt(sum((v - 39 / 8) ** 2 for v in values) / 7))
    assert f["iqm"] == pytest.approx((3 + 4 + 5 + 7) / 4)  # the middle half of 8 sorted values
    assert f["mean_ci95"][0] < f["mean"] < f["mean_ci95"][1]
    one = engine.group_stats(exp, runs[:1], seed=0)["final_return"]
    assert math.isnan(one["seed_std"]) and all(math.isnan(v) for v in one["mean_ci95"])


def test_a_curve_is_the_mean_and_sample_std_over_seeds_on_the_shortest_run() -> None:
    runs = [
        {"seed": 0, "steps": np.array([1.0, 2.0, 3.0]), "returns": np.array([1.0, 2.0, 9.0])},
        {"seed": 1, "steps": np.array([1.0, 2.0]), "returns": np.array([3.0, np.nan])},
    ]
    c = engine.curve(runs)
    assert c["steps"] == [1.0, 2.0] and c["mean"] == [2.0, 2.0] and c["seeds"] == [0, 1]
    assert c["std"] == pytest.approx([math.sqrt(2.0), 0.0])


# -- bad experiment files ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('name = "small"', 'name = "small"\nrunz = 1', r"unknown keys \['runz'\]"),
        ("seeds = 3\n", "seeds = 0\n", "seeds must be >= 1, got 0"),
        ('rule = "holds"', 'rule = "maybe"', "rule 'maybe' is not one of"),
        ("below = 1.0", "below = 1.0\nabove = 2.0", "exactly one of 'below' and 'above'"),
        ('comparison = "std_ratio"', 'comparison = "nope"', "'nope' is not a comparison"),
        ("grid = [0.5, 1.0, 2.0]", "grid = [0.0, 1.0]", r"grid must hold distinct psi > 0"),
        ('baseline = "PPOC"', 'baseline = "Safe"', "baseline must be an arm with a psi"),
        (
            'task = "CartPole-v1"\nseeds = 2\ngrid',
            'task = "Pong"\nseeds = 2\ngrid',
            "'Pong' is not",
        ),
        ('"eval_std:mean"]', '"eval_std:median"]', "column 'eval_std:median' must be"),
        ('metric = "eval_std"', 'metric = "eval_sd"', "metric 'eval_sd' is not one of"),
        ('arms = ["Safe"]', 'arms = ["Unsafe"]', "arms must name arms"),
        ("n_steps = 128", "n_steps = -5", "a stage: the run .* is invalid"),
        ("tolerance = 0.9", "tolerance = 1.5", r"tolerance must be in \(0, 1\]"),
        (
            "tolerance = 0.9",
            "tolerance = 0.9\nfirst_seed = 1",
            "seeds from 1 overlap the main seeds 0-2: start them at 0",
        ),
        ("tolerance = 0.9", "tolerance = 0.9\nfirst_seed = -1", "first_seed must be an integer"),
        (
            "[arms.Safe]",
            "[arms.PPOC2]\nn_options = 2\npsi = 0.0\n\n[arms.Safe]",
            "arms PPOC and PPOC2 have the same settings: they would read the same runs",
        ),
    ],
)
def test_a_bad_experiment_file_is_one_clear_error(
    small: Path, old: str, new: str, message: str
) -> None:
    text = small.read_text()
    assert old in text
    small.write_text(text.replace(old, new, 1))
    with pytest.raises(ExperimentError, match=message):
        load_experiment(str(small))


def test_the_psi_rules_sweep_may_start_at_0_or_after_the_main_seeds(small: Path) -> None:
    text = small.read_text()
    for first in (0, 3):
        small.write_text(text.replace("tolerance = 0.9", f"tolerance = 0.9\nfirst_seed = {first}"))
        rule = load_experiment(str(small)).psi_rule
        assert rule is not None and rule.first_seed == first


def test_psi_star_is_the_largest_psi_at_the_bar_or_above_else_the_smallest() -> None:
    assert engine.psi_bar(100.0, 0.9) == pytest.approx(90.0)
    assert engine.psi_bar(-100.0, 0.9) == pytest.approx(-110.0)  # 10% of its size below it
    means = {0.1: 95.0, 0.3: 92.0, 1.0: 50.0}
    assert engine.psi_star(means, 90.0) == (0.3, False)  # the largest within the bar
    assert engine.psi_star({0.1: 95.0, 0.3: 90.0, 1.0: 89.9}, 90.0) == (0.3, False)  # at it
    assert engine.psi_star({0.3: 80.0, 0.1: 70.0}, 90.0) == (0.1, True)  # none: the smallest


def test_the_command_says_a_bad_file_or_name_in_one_line(
    small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    small.write_text(small.read_text().replace("seeds = 3\n", "seeds = -1\n"))
    for args in (
        ["reproduce", str(small)],
        ["reproduce", "no_such_experiment"],
        ["reproduce", str(tmp_path / "missing.toml")],
        ["reproduce", "mujoco", "--out", str(tmp_path / "empty"), "--report-only"],
        ["reproduce", "mujoco", "--workers", "0"],
    ):
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    assert not (tmp_path / "empty").exists()


def test_the_list_names_every_shipped_experiment(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in listed] == engine.experiment_names()
    assert set(COMMITTED) <= set(engine.experiment_names())


# -- provenance --------------------------------------------------------------------------------


def test_provenance_keeps_the_first_commit_and_lists_later_ones(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    commits = iter(["aaa", "aaa", "bbb", "bbb", "ccc"])
    monkeypatch.setattr(engine, "code_commit", lambda: next(commits))
    for _ in range(5):
        engine.record_provenance(tmp_path)
    saved = json.loads((tmp_path / "provenance.json").read_text())
    assert saved["commit"] == "aaa"
    assert [r["commit"] for r in saved["resumed_by"]] == ["bbb", "ccc"]
    assert engine.provenance_line(tmp_path) == (
        "Trained by safeoc commit `aaa`; launched again (resuming runs or adding new ones) by "
        "`bbb`, `ccc`."
    )


def test_runs_finished_before_the_first_record_are_said_to_be_of_an_unknown_commit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(engine, "code_commit", lambda: "bbb")
    (tmp_path / "runs" / "a_run").mkdir(parents=True)
    (tmp_path / "runs" / "a_run" / "result.json").write_text("{}")
    engine.record_provenance(tmp_path)
    saved = json.loads((tmp_path / "provenance.json").read_text())
    assert saved["commit"] is None and [r["commit"] for r in saved["resumed_by"]] == ["bbb"]
    assert engine.provenance_line(tmp_path) == (
        "The commit that trained the first runs is not recorded; launched again (resuming runs "
        "or adding new ones) by `bbb`."
    )


def test_the_commit_is_marked_only_when_the_package_has_uncommitted_changes(
    tmp_path: Path,
) -> None:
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
    assert engine.code_commit(package) == head
    (tmp_path / "report.md").write_text("new\n")  # a result, outside the package
    (package / "new.py").write_text("y = 2\n")  # untracked
    assert engine.code_commit(package) == head
    (package / "agent.py").write_text("x = 2\n")
    assert engine.code_commit(package) == f"{head} (with uncommitted changes)"
    assert engine.code_commit(tmp_path / "elsewhere") is None


# -- one real experiment, trained ---------------------------------------------------------------


def test_a_small_experiment_trains_every_stage_and_skips_finished_runs(
    small: Path, tmp_path: Path
) -> None:
    text = small.read_text()
    text = text[: text.index("[tuning]")] + text[text.index("[psi_rule]") :]  # no tuning
    text = text.replace("total_steps = 4096", "total_steps = 256\nn_minibatches = 4\nn_epochs = 1")
    text = text.replace("grid = [0.5, 1.0, 2.0]", "grid = [0.5]").replace(
        "seeds = 3\n", "seeds = 2\n"
    )
    text = text.replace('tasks = ["CartPole-v1", "Acrobot-v1"]', 'tasks = ["CartPole-v1"]')
    small.write_text(text.replace("states = 3\nrollouts = 2", "states = 2\nrollouts = 2"))
    exp, out = load_experiment(str(small)), tmp_path / "out"
    summary = reproduce(exp, out, echo=lambda line: None)
    t = summary["tasks"]["CartPole-v1"]
    assert summary["psi_rule"]["arms"]["Safe"]["psi_star"] == 0.5  # the grid's only psi
    assert {n: g["seeds"] for n, g in t["arms"].items()} == {
        "PPO": [0, 1],
        "PPOC": [0, 1],
        "Safe": [0, 1],
    }
    assert set(t["pairs"]["Safe vs PPOC"]["verdicts"]) == {"lower per-episode std"}
    assert len(list((out / "runs").glob("*/eval/evaluation.json"))) == 6
    assert len(summary["checks"][0]["rows"]) == 1  # seed 0 of Safe-PPOC, checked
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    if commit.returncode == 0:
        recorded = json.loads((out / "provenance.json").read_text())["commit"]
        assert recorded.startswith(commit.stdout.strip())
    again: list[str] = []
    reproduce(exp, out, echo=again.append)
    assert any("already finished, 0 to run" in line for line in again)
    assert not any(line.startswith("checked") for line in again)


EXACT = """
name = "tiny_exact"
title = "A tiny exact experiment"
tasks = ["safeoc/FrozenFourRooms-v0"]
seeds = 2
eval_episodes = 0
resamples = 200
exact = true
columns = ["exact_mean:mean", "exact_variance:mean", "frozen_steps:mean", "sigma_error:mean"]
pairs = [["Safe", "PPOC"]]

[base]
n_options = 2
total_steps = 256
num_envs = 2
n_steps = 128
n_minibatches = 4
n_epochs = 1
normalize_obs = false
compile = false

[arms.PPOC]
psi = 0.0

[arms.Safe]

[psi_rule]
task = "safeoc/FrozenFourRooms-v0"
first_seed = 100
seeds = 2
grid = [0.5]
baseline = "PPOC"
tolerance = 0.9

[comparisons]
variance_ratio = { metric = "exact_variance", statistic = "mean_ratio" }
return_ratio = { metric = "exact_mean", statistic = "mean_ratio" }
sigma_error = { metric = "sigma_error", statistic = "first_mean" }

[[claims]]
name = "lower variance"
comparison = "variance_ratio"
below = 1.0
rule = "holds"
[figures.fourrooms]
"""


def test_an_exact_experiment_tunes_on_its_own_seeds_and_reads_every_runs_exact_evaluation(
    tmp_path: Path,
) -> None:
    # The psi sweep on seeds 100-101 (first_seed), the comparison on seeds 0-1; every run
    # evaluated exactly after training; the exact metrics and the first arm's own mean are
    # those of the runs' exact.json files, read here on their own.
    path = tmp_path / "tiny_exact.toml"
    path.write_text(EXACT)
    exp, out = load_experiment(str(path)), tmp_path / "out"
    summary = reproduce(exp, out, echo=lambda line: None)
    seeds = {}
    for folder in (p for p in (out / "runs").iterdir() if p.is_dir()):
        cfg = json.loads((folder / "config.json").read_text())
        seeds.setdefault(cfg["psi"], set()).add(cfg["seed"])
        assert (folder / "eval_exact" / "exact.json").is_file()
    assert seeds == {0.0: {0, 1, 100, 101}, 0.5: {0, 1, 100, 101}}

    def exact_of(arm_psi: float, seed: int) -> dict[str, Any]:
        for folder in (p for p in (out / "runs").iterdir() if p.is_dir()):
            cfg = json.loads((folder / "config.json").read_text())
            if (cfg["psi"], cfg["seed"]) == (arm_psi, seed):
                return json.loads((folder / "eval_exact" / "exact.json").read_text())
        raise AssertionError

    t = summary["tasks"]["safeoc/FrozenFourRooms-v0"]
    safe = [exact_of(0.5, s) for s in (0, 1)]
    ppoc = [exact_of(0.0, s) for s in (0, 1)]
    assert t["arms"]["Safe"]["seeds"] == [0, 1]
    assert t["arms"]["Safe"]["exact_variance"]["per_seed"] == [
        e["variance_of_return"] for e in safe
    ]
    assert t["arms"]["PPOC"]["frozen_steps"]["per_seed"] == [
        e["frozen_steps_per_episode"] for e in ppoc
    ]
    errors = [e["critic_relative_error"]["deviation"] for e in safe]
    assert t["arms"]["Safe"]["sigma_error"]["per_seed"] == errors
    pair = t["pairs"]["Safe vs PPOC"]
    assert pair["sigma_error"] == pytest.approx(np.mean(errors))
    ratio = np.mean([e["variance_of_return"] for e in safe]) / np.mean(
        [e["variance_of_return"] for e in ppoc]
    )
    assert pair["variance_ratio"] == pytest.approx(ratio)
    assert "seeds 100-101" in (out / "report.md").read_text()
    for figure in ("fig2_return", "fig2_td_error", "fig3_trajectories", "fig4_variance"):
        assert (out / f"deep_{figure}.png").stat().st_size > 10_000
    again: list[str] = []
    reproduce(exp, out, echo=again.append)
    assert not any(line.startswith("evaluated exactly") for line in again)
    # An exact evaluation lost with its checkpoint (a fresh clone) comes from a retrained copy.
    run = next(p for p in (out / "runs").iterdir() if p.is_dir())
    before = json.loads((run / "eval_exact" / "exact.json").read_text())
    shutil.rmtree(run / "eval_exact")
    (run / "checkpoint.pt").unlink()
    reproduce(exp, out, echo=again.append)
    after = json.loads((run / "eval_exact" / "exact.json").read_text())
    assert after["variance_of_return"] == before["variance_of_return"]
    assert any(x.startswith("evaluated exactly (a retrained copy") for x in again)


def test_the_tabular_four_rooms_claims_stand_beside_the_deep_ones(tmp_path: Path) -> None:
    claims = engine.read_tabular_fourrooms(ROOT / "results" / "fourrooms_deep")
    committed = json.loads((ROOT / "results" / "fourrooms" / "summary.json").read_text())
    assert claims == committed["claims"]
    text = "\n".join(engine.tabular_fourrooms_lines(claims))
    exact = committed["claims"]["lower_variance_exact"]
    low, high = exact["ratio_ci95"]
    row = f"{exact['ratio_safe_over_oc']:.3f} [{low:.3f}, {high:.3f}] | True |"
    assert row in text and text.count("| True |") == len(claims)
    assert "not beside" in "\n".join(
        engine.tabular_fourrooms_lines(engine.read_tabular_fourrooms(tmp_path / "deep"))
    )


POINT = """
name = "tiny_point"
title = "A tiny continuous four rooms"
tasks = ["safeoc/PointFourRooms-v0"]
seeds = 1
eval_episodes = 3
resamples = 200
columns = ["eval_discounted_variance:mean", "eval_frozen_steps:mean"]
pairs = [["Safe", "PPOC"]]

[base]
n_options = 2
total_steps = 256
num_envs = 2
n_steps = 128
n_minibatches = 4
n_epochs = 1
compile = false
env_kwargs = { max_episode_steps = 40 }

[arms.PPOC]
psi = 0.0

[arms.Safe]
psi = 0.5

[figures.point_fourrooms]
episodes = 3
"""


def test_a_continuous_four_rooms_experiment_files_its_maps_and_draws_them(tmp_path: Path) -> None:
    # Seed 0 of each arm: the Monte Carlo map from every free cell's centre but the goal's and
    # three paths from cell (2, 2), filed once in the run's eval/ and drawn from there.
    from safeoc.checkpoint import load_arrays

    path = tmp_path / "tiny_point.toml"
    path.write_text(POINT)
    exp, out = load_experiment(str(path)), tmp_path / "out"
    reproduce(exp, out, echo=lambda line: None)
    files = sorted((out / "runs").glob("*/eval/point_fourrooms.npz"))
    assert len(files) == 2
    keys = ("mean", "variance", "positions", "options")
    a = load_arrays(files[0], "safeoc-point-fourrooms-v1", keys)
    free = ~np.isnan(a["variance"])
    assert free.sum() == 103 and np.isnan(a["variance"][7, 9])  # every start cell; not the goal
    assert not free[0, 0] and (a["variance"][free] >= 0).all()
    first = a["positions"][:, 0]
    assert np.allclose(first, 2.5)  # the paths start at the centre of cell (2, 2)
    steps = (a["options"] >= 0).sum(axis=1)
    assert (steps >= 1).all() and (steps <= 40).all()  # the time limit of env_kwargs
    figures = ("deep_fig2_return.png", "deep_fig2_td_error.png", "deep_fig3_paths.png")
    for figure in (*figures, "deep_fig4_variance.png"):
        assert (out / figure).stat().st_size > 10_000
        assert f"]({figure})" in (out / "report.md").read_text()
    stamp = files[0].stat().st_mtime_ns
    again: list[str] = []
    reproduce(exp, out, echo=again.append)
    assert files[0].stat().st_mtime_ns == stamp and not any("Monte Carlo maps" in x for x in again)
    # A run whose checkpoint is gone (a fresh clone) is trained again, its maps filed in it.
    run = files[1].parents[1]
    (run / "checkpoint.pt").unlink()
    files[1].unlink()
    reproduce(exp, out, echo=again.append)
    assert files[1].is_file() and (out / "retrained" / run.name / "checkpoint.pt").is_file()
    assert any("Monte Carlo maps" in x and "equal to the run's bit for bit" in x for x in again)


def test_a_stage_file_writes_every_setting_as_toml_reads_it_back() -> None:
    import tomllib

    table = {
        "env_kwargs": {"max_episode_steps": 40, "start cells": [[6, 9], [8, 9]]},
        "psi": 0.5,
        "compile": False,
        "env": 'safeoc/Frozen"FourRooms-v0',
        "grid": [1e-4, 3],
    }
    assert tomllib.loads("\n".join(engine.toml_lines(table))) == table


def test_an_experiments_stages_pack_seeds_only_when_its_file_says_so(tmp_path: Path) -> None:
    for extra, packed in (("", 0), ("pack_seeds = 2\n", 2), ("pack_seeds = true\n", 100_000)):
        path = tmp_path / f"small{packed}.toml"
        path.write_text(extra + SMALL)
        exp = engine.load_experiment(str(path))
        tuned, psi = engine.some_choice(exp)
        base = engine.stage_base(exp, tuned)
        texts = [engine.tuning_text(exp), engine.stage_text(exp, 2, engine.planned(exp, psi), base)]
        for k, text in enumerate(texts):
            stage = tmp_path / f"stage{packed}_{k}.toml"
            stage.write_text(text)
            assert load_sweep(stage, tmp_path / "runs").pack_seeds == packed


def test_status_says_where_each_stage_stands_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A launch of mujoco with stage 1 planned: one run finished, one under way, the rest not
    # started; stage 2 waits for psi*.
    out = tmp_path / "out"
    out.mkdir()
    stage1 = out / "fig5_stage1.toml"
    shutil.copy(ROOT / "results" / "mujoco" / "fig5_stage1.toml", stage1)
    runs = load_sweep(stage1, out / "runs").runs
    done, going = Path(runs[0].folder), Path(runs[1].folder)
    done.mkdir(parents=True)
    (done / "result.json").write_text("{}")
    going.mkdir(parents=True)
    (going / "progress.csv").write_text("global_step,update\n4096,1\n8192,2\n")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    assert main(["reproduce", "mujoco", "--status", "--out", str(out)]) == 0
    total = runs[1].config["total_steps"]
    assert capsys.readouterr().out.splitlines() == [
        "stage 1 (fig5_stage1.toml):",
        f"  sweep fig5: {len(runs)} runs: 1 finished, 1 under way, {len(runs) - 2} not started",
        f"    under way {going.name}: step 8,192 of {total:,} ({8192 / total:.0%})",
        "stage 2: not planned yet (it needs psi*)",
    ]
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    (tmp_path / "notes.txt").write_text("mine")
    empty = tmp_path / "empty"
    empty.mkdir()
    for args, message in (
        (["--out", str(tmp_path / "none")], "holds no launch of mujoco"),
        (["--out", str(tmp_path)], "holds files that are not the runs and report of"),
        (["--out", str(empty)], "holds no launch of mujoco"),
        (["--out", str(tmp_path / "notes.txt")], "notes.txt is a file, not a folder"),
        (["--out", str(out), "--report-only"], "give one of --status and --report-only"),
        (["--out", str(ROOT / "results" / "minatar")], "holds experiment 'minatar', not"),
    ):
        assert main(["reproduce", "mujoco", "--status", *args]) == 2
        assert message in capsys.readouterr().err
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before


def test_a_studys_status_counts_a_run_finished_once_its_checks_are_filed(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # The committed critic loss study: every run's two checks filed (its runs are not in the
    # repository); the committed critic study: no stage file, its checks alone.
    assert main(["reproduce", "critic_loss_study", "--status"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "20 checks filed under results/critic_loss_study/runs, its report written",
        "stage 1 (critic_loss_study_stage1.toml), a run finished once each of its checks is filed:",
        "  sweep critic_loss_study: 10 runs: 10 finished, 0 under way, 0 not started",
    ]
    assert main(["reproduce", "critic_study", "--status"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "15 checks filed under results/critic_study/runs, its report written",
        "no stage file in results/critic_study: its runs are not counted",
    ]
