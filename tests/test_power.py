"""The power analysis (``safeoc power``): against Welch's closed form on normal data, a case
solved by hand, and the command on a committed experiment's summary."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from safeoc.cli import main
from safeoc.experiments.stats import (
    as_population,
    bootstrap_interval,
    decided_share,
    mean_ratio,
    sample_std,
    seeds_for_power,
    std_ratio,
    with_effect,
)

ROOT = Path(__file__).parents[1]


def difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis) - np.mean(y, axis)


def test_the_power_of_the_bootstrap_test_is_welchs_on_normal_data() -> None:
    # Two arms N(10, 2^2), arm a shifted by -1 (10% of arm b's mean): Welch's test (normal
    # approximation) has 80% power at n = 2 (z_0.975 + z_0.8)^2 sigma^2 / delta^2 = 62.8 seeds
    # per arm; the simulated test with n = 63 must be within sampling error of it (800
    # experiments: a standard error of 0.014), and its false-positive rate near 2.5%.
    rng = np.random.default_rng(1)
    a, b = rng.normal(10, 2, 4000), rng.normal(10, 2, 4000)
    shifted = with_effect(a, b, "mean_difference", "below", 0.1)
    assert shifted.mean() - b.mean() == pytest.approx(-0.1 * abs(b.mean()))
    n = 2 * (stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) ** 2 * 4 / (0.1 * b.mean()) ** 2
    assert 61 < n < 65
    power = decided_share(shifted, b, round(n), difference, "below", 0.0, 800, 500, 0)
    assert 0.74 <= power <= 0.86, power
    false_positives = decided_share(b, b, round(n), difference, "below", 0.0, 800, 500, 1)
    assert 0.005 <= false_positives <= 0.042, false_positives
    # Half the seeds: Welch's power 1 - Phi(1.96 - delta / (sigma sqrt(2 / n))) = 0.51.
    half = decided_share(shifted, b, round(n / 2), difference, "below", 0.0, 800, 500, 2)
    assert abs(half - 0.51) < 0.07, half


def test_a_pilot_is_drawn_from_with_its_sample_variance() -> None:
    # Two values 0 and 1: sample variance 1/2 (ddof 1), but draws from {0, 1} vary by 1/4.
    # Scaled by sqrt(2), the deviations +-1/2 become +-sqrt(2)/2, whose variance is 1/2.
    expected = 0.5 + np.array([-1.0, 1.0]) / 2**0.5
    np.testing.assert_allclose(as_population(np.array([0.0, 1.0])), expected)
    rng = np.random.default_rng(3)
    pilot = rng.gamma(2.0, 3.0, 7)
    population = as_population(pilot)
    assert population.var() == pytest.approx(pilot.var(ddof=1))
    assert population.mean() == pytest.approx(pilot.mean())
    np.testing.assert_array_equal(np.argsort(population), np.argsort(pilot))  # shape kept
    np.testing.assert_array_equal(as_population(np.array([4.0])), [4.0])


def test_a_small_pilots_power_is_welchs_at_its_sample_variance() -> None:
    # A 3-seed pilot per arm, sample std 2 (values 10 - 2, 10, 10 + 2), arm a 1 lower: Welch's
    # test (normal approximation) at the pilot's sample variance has 80% power at 63 seeds
    # per arm, as on the large sample above. Seeds drawn from the three values themselves would
    # vary by 2/3 of it and give power 1 - Phi(1.96 - 1 / sqrt(2 (8/3) / 63)) = 0.93.
    b = np.array([8.0, 10.0, 12.0])
    a = with_effect(b, b, "mean_difference", "below", 0.1)
    power = decided_share(a, b, 63, difference, "below", 0.0, 800, 500, 0)
    assert 0.74 <= power <= 0.86, power


def test_a_case_solved_by_hand() -> None:
    # Arms without spread: arm a at 8, arm b at 10. Every interval of the mean ratio is the
    # point 0.8 (below 1: decided in every experiment, so 2 seeds suffice); drawn from arm b
    # alone it is the point 1 (never below 1: no false positives).
    a, b = np.full(6, 8.0), np.full(6, 10.0)
    shifted = with_effect(a, b, "mean_ratio", "below", 0.2)
    np.testing.assert_allclose(shifted, 8.0)
    assert decided_share(shifted, b, 2, mean_ratio, "below", 1.0, 50, 200, 0) == 1.0
    assert decided_share(b, b, 30, mean_ratio, "below", 1.0, 50, 200, 0) == 0.0
    assert decided_share(shifted, b, 5, mean_ratio, "above", 1.0, 50, 200, 0) == 0.0
    power_at = lambda n: decided_share(shifted, b, n, mean_ratio, "below", 1.0, 50, 200, 0)  # noqa: E731
    assert seeds_for_power(power_at, 0.8, 40) == (2, 1.0)


def test_the_fewest_seeds_with_the_power_are_found() -> None:
    assert seeds_for_power(lambda n: n / 100, 0.8, 100) == (80, 0.8)
    assert seeds_for_power(lambda n: n / 100, 0.8, 50) == (None, 0.5)
    assert seeds_for_power(lambda n: 0.9, 0.8, 30) == (2, 0.9)
    # The power from which it stays at the target: not 2 seeds, where a too narrow interval
    # decides, when 3 fall short (as the percentile bootstrap does); nor below a dip.
    early = {2: 0.83, 3: 0.76}
    assert seeds_for_power(lambda n: early.get(n, 0.8 + n / 1000), 0.8, 20) == (4, 0.804)
    assert seeds_for_power(lambda n: 0.7 if n == 10 else 0.9, 0.8, 30) == (11, 0.9)


def test_an_experiment_with_a_resample_of_zero_over_zero_is_not_decided() -> None:
    # Arm a without spread, arm b of two values: the std ratio of a resample is 0 / s or, where
    # b's resample is one value, 0 / 0. SciPy's bootstrap (the experiment's interval) is then
    # NaN and decides nothing; so must the simulation, which would otherwise read [0, 0].
    a, b = np.full(3, 5.0), np.array([0.0, 1.0, 0.0])
    assert np.isnan(bootstrap_interval((a, b), std_ratio, 200, 0)).all()
    assert decided_share(a, b, 3, std_ratio, "below", 1.0, 50, 200, 0) == 0.0


def test_the_effect_changes_arm_as_statistic_by_the_stated_amount() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.gamma(2.0, 3.0, 40), rng.gamma(2.0, 5.0, 40)
    assert mean_ratio(with_effect(a, b, "mean_ratio", "below", 0.2), b) == pytest.approx(0.8)
    assert mean_ratio(with_effect(a, b, "mean_ratio", "above", 0.3), b) == pytest.approx(1.3)
    spread = with_effect(a, b, "std_ratio", "below", 0.25)
    assert std_ratio(spread, b) == pytest.approx(0.75)
    assert spread.mean() == pytest.approx(a.mean())
    assert sample_std(spread) == pytest.approx(0.75 * sample_std(b))
    few = with_effect(a[:10], b, "std_ratio", "below", 0.25)  # sample stds, whatever the sizes
    assert np.std(few, ddof=1) / np.std(b, ddof=1) == pytest.approx(0.75)
    # A difference of 20% of the size of a negative mean: -10 -> -12 below, -8 above.
    lower = with_effect(-a, -b, "mean_difference", "below", 0.2)
    assert lower.mean() - (-b).mean() == pytest.approx(-0.2 * b.mean())
    higher = with_effect(-a, -b, "mean_difference", "above", 0.2)
    assert higher.mean() - (-b).mean() == pytest.approx(0.2 * b.mean())
    with pytest.raises(ValueError, match="no effect size"):
        with_effect(a, b, "first_mean", "below", 0.2)


def test_a_claims_power_and_false_positives_are_of_its_own_arms_and_side() -> None:
    # Arm a's pilot lies far below arm b's (ratio 0.5) with little spread: the claim is given
    # the stated effect (a ratio of 0.8 below 1, 1.2 above), which every experiment decides;
    # the false-positive rate draws both arms from arm b (ratio 1): rarely decided, where
    # arm a's own pilot, or the shifted one, would be decided every time.
    from safeoc.experiments.power import PowerSettings, claim_power

    rng = np.random.default_rng(5)
    a, b = rng.normal(5.0, 0.1, 8), rng.normal(10.0, 0.2, 8)
    s = PowerSettings(max_seeds=6, experiments=50, resamples=200)
    for side in ("below", "above"):
        claim = {"task": "t", "pair": "A vs B", "claim": "c", "statistic": "mean_ratio"}
        claim |= {"side": side, "bound": 1.0, "rule": "holds", "pilot": [a, b]}
        row = claim_power(claim, s)
        assert row["power_at_pilot"] == 1.0 and row["seeds_needed"] == 2, row
        assert row["false_positive_rate"] < 0.4, row
    # A p-value named by a claim is a condition of the "reproduced" rule alone.
    assert "p_value_not_simulated" not in claim_power(claim | {"test": "levene_p"}, s)
    marked = claim_power(claim | {"test": "levene_p", "rule": "reproduced"}, s)
    assert marked["p_value_not_simulated"] == "levene_p"
    claim["bound"] = 0.9  # an effect from 1 says nothing of a bound elsewhere
    assert "bound 0.9" in claim_power(claim, s)["why"]
    # Pilots of 3 and 8 seeds: the power "at the pilot's seeds" is at the smaller count.
    noisy_a, noisy_b = rng.normal(10.0, 3.0, 3), rng.normal(10.0, 3.0, 8)
    claim |= {"side": "below", "bound": 1.0, "pilot": [noisy_a, noisy_b]}
    shifted = with_effect(noisy_a, noisy_b, "mean_ratio", "below", 0.2)
    at = [decided_share(shifted, noisy_b, n, mean_ratio, "below", 1.0, 50, 200, 0) for n in (3, 8)]
    assert at[0] != at[1] and claim_power(claim, s)["power_at_pilot"] == at[0], at


def test_the_command_analyses_a_committed_experiments_undecided_claims(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shutil.copy(ROOT / "results" / "fourrooms_deep" / "summary.json", tmp_path)
    args = ["power", "fourrooms_deep", "--out", str(tmp_path), "--experiments", "20"]
    assert main([*args, "--resamples", "100", "--max-seeds", "8"]) == 0
    said = capsys.readouterr().out
    result = json.loads((tmp_path / "power.json").read_text())
    summary = json.loads((tmp_path / "summary.json").read_text())
    inconclusive = [
        (task, pair, claim)
        for task, t in summary["tasks"].items()
        for pair, c in t["pairs"].items()
        for claim, verdict in c["verdicts"].items()
        if verdict == "inconclusive"
    ]
    assert [(r["task"], r["pair"], r["claim"]) for r in result["claims"]] == inconclusive
    assert result["settings"]["effect"] == 0.2 and (tmp_path / "power.md").is_file()
    lines = said.splitlines()  # one line per claim as it is analysed, then the files
    assert len(lines) == len(result["claims"]) + 1 and lines[-1].startswith("wrote ")
    for k, r in enumerate(result["claims"]):
        text = r.get("why") or r["reading"]
        assert (
            lines[k] == f"[{k + 1}/{len(lines) - 1}] {r['task']} {r['pair']}: {r['claim']}: {text}"
        )
        if r.get("why") is None:
            assert r["pilot_seeds"] == [20, 20] and 0 <= r["power_at_pilot"] <= 1
            assert r.get("equivalence") or 0 <= r["false_positive_rate"] <= 1


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--effect", "1.5"], "--effect must be in (0, 1), got 1.5"),
        (["--max-seeds", "1"], "--max-seeds must be >= 2"),
        ([], "holds no summary.json"),
    ],
)
def test_bad_power_options_are_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    assert main(["power", "fourrooms_deep", "--out", str(tmp_path), *extra]) != 0
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "power.json").exists()


def test_an_experiment_with_unfinished_pairs_is_refused_and_its_analysis_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    summary = json.loads((ROOT / "results" / "fourrooms_deep" / "summary.json").read_text())
    pair = next(iter(summary["tasks"]["safeoc/FrozenFourRooms-v0"]["pairs"]))
    summary["tasks"]["safeoc/FrozenFourRooms-v0"]["pairs"][pair] = {"unfinished": {"PPOC": 3}}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    (tmp_path / "power.md").write_text("the pilot's analysis")
    assert main(["power", "fourrooms_deep", "--out", str(tmp_path)]) != 0
    err = capsys.readouterr().err.strip()
    assert "has unfinished pairs (safeoc/FrozenFourRooms-v0: " + pair in err
    assert len(err.splitlines()) == 1
    assert (tmp_path / "power.md").read_text() == "the pilot's analysis"
    assert not (tmp_path / "power.json").exists()


def test_each_claims_reading_follows_from_its_power() -> None:
    from safeoc.experiments.power import PowerSettings, reading

    s = PowerSettings(effect=0.2, power=0.8, max_seeds=50)
    assert reading(0.85, 4, s) == (
        "its seeds had 80% power for a 20% effect (a smaller one is not excluded)"
    )
    assert reading(0.3, 30, s) == "undecidable below 30 seeds per arm"
    assert reading(0.3, None, s) == "undecidable with up to 50 seeds per arm"
    # Power at the pilot's seeds that is lost at max_seeds (see seeds_for_power) is no power.
    assert reading(0.85, None, s) == "undecidable with up to 50 seeds per arm"


def test_every_claim_ends_with_a_reading_by_the_plans_rules() -> None:
    from safeoc.experiments.power import PowerSettings, every_claim, final_reading

    s = PowerSettings(effect=0.2, power=0.8, max_seeds=50)
    analysed = {"power_at_pilot": 0.3, "seeds_needed": 30}
    assert final_reading("holds", None, s) == "holds"
    assert final_reading("holds at a return cost", None, s) == "holds at a return cost"
    assert final_reading("reproduced", None, s) == "holds"
    assert final_reading("is contradicted", None, s) == "does not hold"
    assert final_reading("not reproduced", None, s) == "does not hold"
    assert final_reading("inconclusive", analysed, s) == "undecidable below 30 seeds per arm"
    unreachable = {"power_at_pilot": 0.3, "seeds_needed": None}
    assert final_reading("inconclusive", unreachable, s) == (
        "undecidable with up to 50 seeds per arm"
    )
    powered = {"power_at_pilot": 0.85, "seeds_needed": 4}
    assert final_reading("inconclusive", powered, s) == "does not hold at a 20% effect"
    at_target = {"power_at_pilot": 0.8, "seeds_needed": 30}  # "at least" the target power
    assert final_reading("inconclusive", at_target, s) == "does not hold at a 20% effect"
    # A comparable claim's power is of its rule deciding, not of an effect: never "does not hold".
    equivalence = {"power_at_pilot": 0.9, "seeds_needed": 3, "equivalence": True}
    assert final_reading("inconclusive", equivalence, s) == "undecidable below 3 seeds per arm"
    reaching = powered | {"interval_reaches_effect": True}
    assert final_reading("inconclusive", reaching, s) == (
        "does not hold at a 20% effect (its 95% interval still reaches a 20% effect)"
    )
    # Where the rule asks for a p-value too, the simulated power bounds the rule's from above.
    with_test = powered | {"p_value_not_simulated": "levene_p"}
    assert final_reading("inconclusive", with_test, s) == (
        "undecided (its power for a 20% effect is at most the interval's: its levene_p "
        "condition is not simulated)"
    )
    lost = {"power_at_pilot": 0.85, "seeds_needed": None}
    assert final_reading("inconclusive", lost, s) == "undecidable with up to 50 seeds per arm"
    why = {"seeds_needed": None, "why": "the comparable rule is not analysed"}
    assert (
        final_reading("inconclusive", why, s) == "undecided (the comparable rule is not analysed)"
    )
    # The committed four-rooms experiment: every claim of every pair, decided ones included.
    summary = json.loads((ROOT / "results" / "fourrooms_deep" / "summary.json").read_text())
    task = "safeoc/FrozenFourRooms-v0"
    rows = [{"task": task, "pair": "Safe-PPOC vs PPOC", "claim": "lower variance of return"}]
    readings = every_claim(summary, [rows[0] | powered], s)
    pairs = summary["tasks"][task]["pairs"]
    assert len(readings) == sum(len(c["verdicts"]) for c in pairs.values())
    for r in readings:
        verdict = pairs[r["pair"]]["verdicts"][r["claim"]]
        assert r["verdict"] == verdict and r["seeds"] == [20, 20]
        if verdict == "reproduced":
            assert r["reading"] == "holds"


def test_a_comparable_claim_is_analysed_only_where_more_seeds_can_decide_it() -> None:
    from safeoc.experiments.power import PowerSettings, claim_power

    s = PowerSettings(experiments=100, resamples=200, max_seeds=40)
    rng = np.random.default_rng(0)
    b = rng.normal(100.0, 10.0, 10)
    base = {"task": "t", "pair": "a vs b", "claim": "comparable return", "side": "above"}
    base |= {"statistic": "mean_ratio", "bound": 0.9, "rule": "comparable"}
    # A ratio of 0.95, between the bound and 1: narrower intervals reach 1 less often.
    between = claim_power(base | {"value": 0.95, "pilot": [0.95 * b, b]}, s)
    assert between["seeds_needed"] is None and "more seeds do not" in between["why"]
    # A ratio of 0.6 (arm a's values 60% of b's, with b's spread): the interval falls wholly
    # below 0.9 within a few seeds, so the rule decides ("not reproduced") early.
    below = claim_power(base | {"value": 0.6, "pilot": [0.6 * b, b]}, s)
    assert below["equivalence"] and below["seeds_needed"] is not None
    assert below["seeds_needed"] <= 5 and below["power_at_needed"] >= 0.8


def test_the_comparable_rule_decides_by_hand_on_constant_arms() -> None:
    from safeoc.experiments.engine import STATISTICS
    from safeoc.experiments.stats import comparable_decided_share

    ratio = STATISTICS["mean_ratio"][0]
    b = np.full(6, 10.0)  # every resample's ratio is exactly a / b

    def share(a: np.ndarray, below: bool) -> float:
        return comparable_decided_share(a, b, 4, ratio, 0.9, 50, 100, 0, below)

    # Only the decision the truth calls for counts: "reproduced" where the true ratio is at
    # least the bound, "not reproduced" where it is below.
    assert share(np.full(6, 10.0), False) == 1.0  # ratio 1, at least 0.9 and reaching 1
    assert share(np.full(6, 10.0), True) == 0.0  # reproduced: wrong where the truth is below
    assert share(np.full(6, 5.0), True) == 1.0  # ratio 0.5, wholly below 0.9: not reproduced
    assert share(np.full(6, 5.0), False) == 0.0
    assert share(np.full(6, 9.5), False) == 0.0  # ratio 0.95: above 0.9, never reaching 1
    # A ratio of 0.88 whose interval (n = 40) reaches about 0.905: decided ("not reproduced")
    # only in the experiments whose whole interval falls below 0.9, about a third; an interval
    # merely starting below 0.9 decides nothing.
    mixed = np.array([8.0, 9.6] * 3)
    found = comparable_decided_share(mixed, b, 40, ratio, 0.9, 200, 400, 0, True)
    assert 0.1 < found < 0.7


def test_the_effect_and_whether_an_interval_still_reaches_it() -> None:
    from safeoc.experiments.power import effect_value, reaches

    b = np.array([-10.0, -20.0])  # a difference's effect is sized by |mean(b)| = 15
    assert effect_value("mean_ratio", "below", 0.2, b) == pytest.approx(0.8)
    assert effect_value("std_ratio", "above", 0.2, b) == pytest.approx(1.2)
    assert effect_value("mean_difference", "above", 0.2, b) == pytest.approx(3.0)
    assert effect_value("mean_difference", "below", 0.2, b) == pytest.approx(-3.0)
    # RiskyHopper's CVaR claim: +85 [-54, 219] against a 20% effect of 214.6: still reached.
    assert reaches([-53.7, 218.9], "above", 214.6) is True
    assert reaches([-53.7, 200.0], "above", 214.6) is False
    assert reaches([0.47, 1.05], "below", 0.8) is True
    assert reaches([0.85, 1.05], "below", 0.8) is False
    assert reaches(None, "below", 0.8) is None
