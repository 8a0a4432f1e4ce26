"""The risky MuJoCo experiment (``safeoc reproduce risky-mujoco``): its sweeps and psi rule."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safeoc.experiments.risky_mujoco import (
    PPOC_TARGET,
    RiskySettings,
    choose_psis,
    relative_size,
    reproduce_risky,
    stage_runs,
    sweep_text,
    verdict,
    verdict_count,
    verdict_words,
)
from safeoc.experiments.sweeps import load_sweep

ROOT = Path(__file__).resolve().parents[1]


def names(path: Path, out: Path) -> list[str]:
    return [Path(r.folder).name for r in load_sweep(path, out).runs]


def test_the_committed_stage1_file_is_the_commands_stage1(tmp_path: Path) -> None:
    generated = tmp_path / "stage1.toml"
    generated.write_text(sweep_text(RiskySettings(), None))
    committed_file = ROOT / "examples" / "sweeps" / "risky_stage1.toml"
    committed = names(committed_file, tmp_path)
    assert committed == names(generated, tmp_path)
    # PPOC on 10 seeds of both tasks; 5 psi x 2 targets x 3 seeds of the sweep task.
    assert len(committed) == 2 * 10 + 5 * 2 * 3
    assert load_sweep(committed_file, tmp_path).runs[0].eval_episodes == 100


def test_stage2_adds_each_targets_psi_star_on_every_seed_of_every_task(tmp_path: Path) -> None:
    s = RiskySettings()
    stage1 = {tuple(sorted(r.items(), key=str)) for r in map(str_items, stage_runs(s, None))}
    stage2 = stage_runs(s, {"td": 0.2, "deviation": 0.7})
    added = [r for r in stage2 if tuple(sorted(str_items(r).items(), key=str)) not in stage1]
    seeds = {(r["env"], r["variance_target"]): r["seeds"] for r in added}
    # td's 0.2 is a psi of the sweep: RiskyHopper seeds 0-2 are the sweep's own runs.
    assert seeds == {
        ("safeoc/RiskyHopper-v0", "td"): list(range(3, 10)),
        ("safeoc/RiskyHalfCheetah-v0", "td"): list(range(10)),
        ("safeoc/RiskyHopper-v0", "deviation"): list(range(10)),
        ("safeoc/RiskyHalfCheetah-v0", "deviation"): list(range(10)),
    }
    assert {r["psi"] for r in added if r["variance_target"] == "td"} == {0.2}
    path = tmp_path / "stage2.toml"
    path.write_text(sweep_text(s, {"td": 0.2, "deviation": 0.7}))
    assert len(load_sweep(path, tmp_path).runs) == 50 + 7 + 10 + 10 + 10


def str_items(run: dict[str, object]) -> dict[str, str]:
    return {k: str(v) for k, v in run.items()}


def rows(means: dict[tuple[str, float], list[float]]) -> list[dict[str, object]]:
    return [
        {
            "env": "safeoc/RiskyHopper-v0",
            "psi": psi,
            "variance_target": target,
            "seed": seed,
            "final_return": value,
        }
        for (target, psi), values in means.items()
        for seed, value in enumerate(values)
    ]


def test_psi_star_is_the_largest_psi_within_the_bar_for_each_target() -> None:
    s = RiskySettings(psi_grid=(0.1, 0.5, 1.0))
    table = {
        (PPOC_TARGET, 0.0): [100.0, 100.0, 100.0],
        ("td", 0.1): [95.0, 95.0, 95.0],
        ("td", 0.5): [80.0, 100.0, 90.0],  # mean 90: at the bar
        ("td", 1.0): [50.0, 50.0, 50.0],
        ("deviation", 0.1): [89.0, 89.0, 89.0],
        ("deviation", 0.5): [10.0, 10.0, 10.0],
        ("deviation", 1.0): [89.9, 89.9, 89.9],
    }
    rule = choose_psis(rows(table), s)
    assert rule["bar"] == pytest.approx(90.0)
    assert rule["targets"]["td"]["psi_star"] == 0.5
    assert not rule["targets"]["td"]["no_psi_within_bar"]
    # No psi of deviation reaches the bar: the smallest psi, flagged.
    assert rule["targets"]["deviation"] == {
        "psi_star": 0.1,
        "mean_final_return_by_psi": {"0.1": 89.0, "0.5": 10.0, "1.0": pytest.approx(89.9)},
        "no_psi_within_bar": True,
    }
    # A missing seed stops the rule with a line saying which.
    del table["td", 1.0][2]
    with pytest.raises(ValueError, match=r"td psi 1\.0 has 2 of 3 runs"):
        choose_psis(rows(table), s)


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"targets": ("moment",)}, "targets must be some of"),
        ({"psi_grid": (0.0, 0.1)}, "psi_grid must hold psi > 0 only"),
        ({"sweep_seeds": 11}, "sweep_seeds 11 is more than seeds 10"),
        ({"sweep_env": "Hopper-v5"}, "the sweep task 'Hopper-v5' must be one of"),
    ],
)
def test_bad_settings_are_refused(kw: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RiskySettings(**kw)  # type: ignore[arg-type]


def write_run(
    runs: Path,
    psi: float,
    target: str,
    seed: int,
    level: float,
    spread: float,
    cvar: float,
    eval_level: float | None = None,
) -> None:
    """A finished run as the sweep leaves it (no checkpoint): config, result, progress, eval
    (its mean return ``eval_level``, by default the training returns' ``level``)."""
    folder = runs / f"psi={psi}_target={target}_seed={seed}"
    folder.mkdir(parents=True)
    config = {"env": "safeoc/RiskyHopper-v0", "psi": psi, "variance_target": target, "seed": seed}
    (folder / "config.json").write_text(json.dumps({**config, "n_options": 2}))
    (folder / "result.json").write_text(json.dumps(config))
    rows = ["update,global_step,episodic_return"]
    rows += [f"{k + 1},{2048 * (k + 1)},{level + (k % 3)}" for k in range(60)]
    (folder / "progress.csv").write_text("\n".join(rows) + "\n")
    (folder / "eval").mkdir()
    stochastic = {
        "mean_return": level if eval_level is None else eval_level,
        "std_return": spread,
        "cvar_10": cvar,
        "penalty_events": {"per_episode": spread / 100},
    }
    (folder / "eval" / "evaluation.json").write_text(json.dumps({"stochastic": stochastic}))


SMALL = RiskySettings(
    envs=("safeoc/RiskyHopper-v0",), psi_grid=(0.5, 1.0), seeds=4, sweep_seeds=2, steps=4096
)


def test_the_report_decides_the_claims_by_the_stated_rules(tmp_path: Path) -> None:
    # PPOC: return ~1000, spread 100. td: psi 1.0 loses too much return, so psi* = 0.5 (same
    # as PPOC); deviation: psi 1.0 keeps 95% of the return with half the spread and a higher
    # CVaR, so psi* = 1.0 and its claims against PPOC hold; against td at psi 0.5 as well.
    runs = tmp_path / "risky" / "runs"
    for seed in range(4):
        write_run(runs, 0.0, "deviation", seed, 1000 + seed, 100 + seed, 700 + seed)
        write_run(runs, 0.5, "td", seed, 1000 - seed, 100 - seed, 700 - seed)
        write_run(runs, 1.0, "deviation", seed, 950 + seed, 50 + seed, 800 + seed)
        if seed < 2:
            write_run(runs, 1.0, "td", seed, 500, 10, 300)
            write_run(runs, 0.5, "deviation", seed, 990, 90, 710)
    summary = reproduce_risky(tmp_path / "risky", SMALL, report_only=True)
    rule = summary["psi_rule"]["targets"]
    assert (rule["td"]["psi_star"], rule["deviation"]["psi_star"]) == (0.5, 1.0)
    claims = summary["tasks"]["safeoc/RiskyHopper-v0"]["claims"]
    vs_ppoc = claims["Safe-PPOC (deviation) vs PPOC"]
    assert vs_ppoc["std_ratio"] == pytest.approx(51.5 / 101.5)
    assert vs_ppoc["cvar_difference"] == pytest.approx(100.0)
    assert vs_ppoc["verdicts"] == {
        "higher CVaR_10%": "holds",
        "lower per-episode std": "holds",
        "fewer penalty events": "holds",
    }
    assert set(claims["Safe-PPOC (deviation) vs Safe-PPOC (td)"]["verdicts"].values()) == {"holds"}
    report = (tmp_path / "risky" / "report.md").read_text()
    assert "**Runs finished: 16 of 16**" in report and "- deviation: **psi* = 1.0**" in report
    assert "](risk_return.png)" in report
    # The closing paragraph, from the means worked out by hand above: CVaR 701.5 -> 801.5, std
    # 101.5 -> 51.5, evaluation return 1001.5 -> 951.5; against td (psi 0.5) 951.5 / 998.5.
    paragraph = report.split("## What the variance penalty buys\n\n")[1]
    assert paragraph.startswith(
        "On safeoc/RiskyHopper-v0, the variance penalty (the default target, psi 1.0) moves the "
        "mean return of the worst 10% of episodes from 701.5 to 801.5, the per-episode std from "
        "101.5 to 51.5 (49% smaller) and the penalty events per episode from "
    )
    assert "for a mean return that goes from 1001.5 to 951.5 (5% smaller)." in paragraph
    assert (
        "By the rules fixed in advance, the claims of higher CVaR_10%, lower per-episode std and "
        "fewer penalty events hold. Against" in paragraph
    )
    assert "Against the paper's target (psi 0.5), at 0.95 of its mean return, the" in paragraph
    assert paragraph.rstrip().endswith(
        "Over the tasks decided, against PPOC: 3 claims, of which 3 hold; against the paper's "
        "target: 3 claims, of which 3 hold. In short: on safeoc/RiskyHopper-v0 the penalty buys "
        "higher CVaR_10%, lower per-episode std and fewer penalty events, at the cost of 5% of "
        "PPOC's mean return."
    )
    assert "Seeds 0-1 of each Safe-PPOC arm on this task are runs of the psi sweep" in report
    # --report-only rebuilds the same files byte for byte.
    files = ("report.md", "summary.json", "risk_return.png", "curves_riskyhopper_v0.png")
    before = {f: (tmp_path / "risky" / f).read_bytes() for f in files}
    reproduce_risky(tmp_path / "risky", SMALL, report_only=True)
    assert before == {f: (tmp_path / "risky" / f).read_bytes() for f in files}


@pytest.mark.parametrize(
    ("ci", "below", "above", "ratio", "expected"),
    [
        ((0.5, 0.9), 1.0, None, 0.95, "holds"),
        ((0.5, 0.9), 1.0, None, 0.85, "holds at a return cost"),
        ((1.1, 1.5), 1.0, None, 0.95, "is contradicted"),
        ((0.9, 1.1), 1.0, None, 0.95, "inconclusive"),
        ((5.0, 9.0), None, 0.0, 1.0, "holds"),
        ((-9.0, -5.0), None, 0.0, 1.0, "is contradicted"),
        ((float("nan"), float("nan")), 1.0, None, 1.0, "inconclusive"),
        # "wholly on the claimed side": a CI that reaches the bound is not
        ((0.5, 1.0), 1.0, None, 0.95, "inconclusive"),
        ((0.0, 5.0), None, 0.0, 0.95, "inconclusive"),
        ((1.0, 1.5), 1.0, None, 0.95, "inconclusive"),
        # "a ratio of mean returns >= 0.9": the bar itself is within it
        ((0.5, 0.9), 1.0, None, 0.9, "holds"),
    ],
)
def test_a_claims_verdict(
    ci: tuple[float, float], below: float | None, above: float | None, ratio: float, expected: str
) -> None:
    assert verdict(ci, below, above, ratio) == expected


def test_the_claims_read_the_evaluation_and_wait_for_every_planned_seed(tmp_path: Path) -> None:
    # Training returns put Safe-PPOC (deviation, psi* 1.0 by seeds 0-1) at 0.78 of PPOC over
    # the four seeds, its final policies' evaluation at 0.95: the bar reads the evaluation. A
    # run of a seed outside the experiment (seed 4 of 4) changes nothing; a planned seed
    # without its evaluation leaves the claims unfinished.
    runs = tmp_path / "risky" / "runs"
    for seed in range(4):
        write_run(runs, 0.0, "deviation", seed, 1000 + seed, 100 + seed, 700 + seed)
        write_run(runs, 0.5, "td", seed, 1000 - seed, 100 - seed, 700 - seed)
        level = 950 + seed if seed < 2 else 600 + seed
        write_run(runs, 1.0, "deviation", seed, level, 50 + seed, 800 + seed, 950 + seed)
        if seed < 2:
            write_run(runs, 1.0, "td", seed, 500, 10, 300)
            write_run(runs, 0.5, "deviation", seed, 990, 90, 710)
    write_run(runs, 1.0, "deviation", 4, 0.0, 5000.0, -5000.0, 0.0)  # not planned
    small = RiskySettings(
        envs=("safeoc/RiskyHopper-v0",), psi_grid=(0.5, 1.0), seeds=4, sweep_seeds=2, steps=4096
    )
    summary = reproduce_risky(tmp_path / "risky", small, report_only=True)
    assert summary["runs_finished"] == summary["runs_planned"] == 16
    safe = summary["tasks"]["safeoc/RiskyHopper-v0"]["Safe-PPOC (deviation)"]
    assert safe["psi"] == 1.0 and safe["final_return"]["mean"] < 0.8 * 1002
    claims = summary["tasks"]["safeoc/RiskyHopper-v0"]["claims"]["Safe-PPOC (deviation) vs PPOC"]
    assert claims["return_ratio"] == pytest.approx(951.5 / 1001.5)
    assert claims["std_ratio"] == pytest.approx(51.5 / 101.5)
    assert set(claims["verdicts"].values()) == {"holds"}
    (runs / "psi=1.0_target=deviation_seed=3" / "eval" / "evaluation.json").unlink()
    summary = reproduce_risky(tmp_path / "risky", small, report_only=True)
    claims = summary["tasks"]["safeoc/RiskyHopper-v0"]["claims"]["Safe-PPOC (deviation) vs PPOC"]
    assert claims == {"unfinished": {"Safe-PPOC (deviation)": 3, "PPOC": 4}}


def test_the_bootstrap_count_is_the_rules(tmp_path: Path) -> None:
    import re

    from safeoc.experiments import risky_mujoco

    header = (ROOT / "examples" / "sweeps" / "risky_stage1.toml").read_text()
    stated = re.search(r"([\d,]+) resamples", header)
    assert stated is not None
    assert int(stated.group(1).replace(",", "")) == risky_mujoco.RESAMPLES


def test_a_learning_curve_is_the_mean_and_sample_std_over_seeds() -> None:
    import numpy as np

    from safeoc.experiments.risky_mujoco import RiskyRun, learning_curve

    def run(seed: int, returns: list[float]) -> RiskyRun:
        steps = np.arange(1.0, len(returns) + 1)
        nan = float("nan")
        return RiskyRun(
            "r", "e", 0.0, "td", seed, steps, np.array(returns), nan, nan, nan, nan, nan
        )

    curve = learning_curve([run(0, [1.0, 2.0, 5.0]), run(1, [3.0, 6.0]), run(2, [5.0, 7.0])])
    assert curve["steps"] == [1.0, 2.0]
    assert curve["mean"] == pytest.approx([3.0, 5.0])
    assert curve["std"] == pytest.approx([2.0, np.std([2.0, 6.0, 7.0], ddof=1)])


def test_two_runs_of_one_seed_stop_the_report_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from safeoc.cli import main

    runs = tmp_path / "risky" / "runs"
    write_run(runs, 0.0, "deviation", 0, 1000, 100, 700)
    shutil.copytree(runs / "psi=0.0_target=deviation_seed=0", runs / "other_steps")
    args = ["reproduce", "risky-mujoco", "--out", str(tmp_path / "risky"), "--report-only"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "holds two runs of safeoc/RiskyHopper-v0 psi 0.0" in err
    assert "other_steps and psi=0.0_target=deviation_seed=0" in err
    assert not (tmp_path / "risky" / "report.md").exists()


@pytest.mark.parametrize(
    ("ratio", "words"),
    [
        (0.69, "31% smaller"),
        (1.14, "14% larger"),
        (1.004, "about the same"),
        (0.996, "about the same"),
        (1.99, "99% larger"),
        (2.0, "2.0 times as large"),
        (2.14, "2.1 times as large"),
        (float("nan"), "n/a"),
    ],
)
def test_a_ratio_in_words(ratio: float, words: str) -> None:
    assert relative_size(ratio) == words


def test_the_verdicts_are_counted_over_the_tasks_in_words() -> None:
    pair = "Safe-PPOC (deviation) vs PPOC"
    tasks = {
        "A": {"claims": {pair: {"verdicts": {"x": "holds", "y": "inconclusive", "z": "holds"}}}},
        "B": {"claims": {pair: {"verdicts": {"x": "is contradicted", "y": "holds"}}}},
        "C": {"claims": {pair: {"unfinished": {}}}},
    }
    assert verdict_count({"tasks": tasks}, pair) == (
        "5 claims, of which 3 hold, 1 is contradicted and 1 is inconclusive"
    )
    assert verdict_count({"tasks": tasks}, "other") == "no claim decided yet"


def test_the_verdicts_in_words_group_the_claims_of_one_verdict() -> None:
    verdicts = {
        "higher CVaR_10%": "inconclusive",
        "lower per-episode std": "holds at a return cost",
        "fewer penalty events": "holds at a return cost",
    }
    assert verdict_words(verdicts, "PPOC's") == (
        "the claims of lower per-episode std and fewer penalty events hold at a return cost (the "
        "mean return is below 90% of PPOC's) and the claim of higher CVaR_10% is inconclusive "
        "(within the noise across seeds)"
    )
    assert verdict_words({"x": "is contradicted", "y": "holds"}, "PPOC's") == (
        "the claim of y holds and the claim of x is contradicted (the opposite lies beyond the "
        "noise across seeds)"
    )


def test_a_tasks_paragraph_names_the_arm_each_return_cost_is_against() -> None:
    from safeoc.experiments.risky_mujoco import task_paragraph

    def arm(psi: float, cvar: float, std: float, penalties: float, ret: float) -> dict:
        values = {"eval_cvar": cvar, "eval_std": std, "penalties": penalties, "eval_mean": ret}
        return {"psi": psi} | {k: {"mean": v} for k, v in values.items()}

    cost = {"higher CVaR_10%": "holds at a return cost"}
    task = {
        "PPOC": arm(0.0, 100.0, 50.0, 0.5, 1000.0),
        "Safe-PPOC (td)": arm(0.05, 110.0, 40.0, 0.4, 900.0),
        "Safe-PPOC (deviation)": arm(0.1, 120.0, 30.0, 0.3, 800.0),
        "claims": {
            "Safe-PPOC (deviation) vs PPOC": {"std_ratio": 0.6, "return_ratio": 0.8}
            | {"verdicts": cost},
            "Safe-PPOC (deviation) vs Safe-PPOC (td)": {"return_ratio": 0.89, "verdicts": cost},
        },
    }
    assert task_paragraph("T", task) == (
        "On T, the variance penalty (the default target, psi 0.1) moves the mean return of the "
        "worst 10% of episodes from 100.0 to 120.0, the per-episode std from 50.0 to 30.0 (40% "
        "smaller) and the penalty events per episode from 0.50 to 0.30, for a mean return that "
        "goes from 1000.0 to 800.0 (20% smaller). By the rules fixed in advance, the claim of "
        "higher CVaR_10% holds at a return cost (the mean return is below 90% of PPOC's). "
        "Against the paper's target (psi 0.05), at 0.89 of its mean return, the claim of higher "
        "CVaR_10% holds at a return cost (the mean return is below 90% of that arm's)."
    )


def test_in_short_says_what_the_penalty_buys_makes_worse_and_costs() -> None:
    from safeoc.experiments.risky_mujoco import in_short

    def claims(ratio: float, **verdicts: str) -> dict:
        return {"return_ratio": ratio, "verdicts": verdicts}

    assert in_short("T", claims(1.011, a="inconclusive", b="inconclusive"), 10) == (
        "on T the penalty buys nothing beyond the noise across 10 seeds, with a mean return 1% "
        "larger than PPOC's"
    )
    assert in_short("T", claims(0.82, a="holds at a return cost", b="is contradicted"), 5) == (
        "on T the penalty buys a and the opposite of b, at the cost of 18% of PPOC's mean return"
    )
    assert in_short("T", claims(0.998, a="holds"), 5) == (
        "on T the penalty buys a, with a mean return about the same as PPOC's"
    )
