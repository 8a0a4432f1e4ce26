"""The field's aggregate measures of a deep report (experiments/aggregates.py), against cases
solved by hand and SciPy's bootstrap."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy import stats as scipy_stats

from safeoc.experiments import aggregates
from safeoc.experiments.engine import load_experiment
from safeoc.experiments.stats import (
    iqm_across_tasks,
    performance_profile,
    probability_of_improvement,
    profile_band,
    stratified_interval,
)

A, B, C = "Safe-PPOC (deviation)", "PPOC", "Safe-PPOC (td)"
METRICS = ("eval_cvar", "eval_std", "penalties", "eval_mean")


def test_the_metrics_and_their_directions_come_from_the_claims() -> None:
    # risky_mujoco: CVaR "above" 0 (a difference), the std ratio and the penalty difference
    # "below", and the claims' return condition (the ratio of mean evaluation returns).
    assert aggregates.aggregated_metrics(load_experiment("risky_mujoco")) == {
        "eval_cvar": "higher",
        "eval_std": "lower",
        "penalties": "lower",
        "eval_mean": "higher",
    }
    # mujoco: the spread across seeds is a std ratio, not a mean: not aggregated per run.
    assert aggregates.aggregated_metrics(load_experiment("mujoco")) == {
        "eval_std": "lower",
        "final_return": "higher",
    }


def test_scores_are_normalised_by_the_reference_mean_by_hand() -> None:
    np.testing.assert_allclose(aggregates.normalised([2.0, 4.0], [2.0, 2.0]), [1.0, 2.0])
    # A negative reference mean -2: -1 is half its size larger (1.5), -4 one size smaller (0).
    np.testing.assert_allclose(aggregates.normalised([-1.0, -4.0], [-2.0, -2.0]), [1.5, 0.0])
    assert aggregates.normalised([1.0], [0.0, 0.0]) is None


def fake_summary(values: dict[str, dict[str, dict[str, list[float]]]]) -> dict[str, Any]:
    """A summary of finished pairs: task -> arm -> metric -> per-seed values."""
    tasks = {}
    for task, arms in values.items():
        tasks[task] = {
            "arms": {arm: {m: {"per_seed": v} for m, v in ms.items()} for arm, ms in arms.items()},
            "pairs": {f"{A} vs {B}": {"verdicts": {}}, f"{A} vs {C}": {"verdicts": {}}},
        }
    return {"tasks": tasks}


def arm(scale: float) -> dict[str, list[float]]:
    return {m: [scale * x for x in (1.0, 2.0, 3.0, 4.0)] for m in METRICS}


def test_the_aggregates_of_a_pair_solved_by_hand() -> None:
    exp = load_experiment("risky_mujoco")
    # Task 1: PPOC's values 1-4 (mean 2.5), a's twice them: scores 0.8, 1.6, 2.4, 3.2. Task 2:
    # PPOC's the same, a's equal to them: scores 0.4, 0.8, 1.2, 1.6. Pooled, the middle half is
    # 0.8, 1.2, 1.6, 1.6 (IQM 1.3).
    summary = fake_summary(
        {
            "t1": {A: arm(2.0), B: arm(1.0), C: arm(1.0)},
            "t2": {A: arm(1.0), B: arm(1.0), C: arm(1.0)},
        }
    )
    found = aggregates.summarise_aggregates(exp, summary)
    ret = found[f"{A} vs {B}"]["eval_mean"]
    assert ret["better"] == "higher"
    assert ret["across"]["iqm"] == pytest.approx(1.3)
    # Task 1, a's 2, 4, 6, 8 against 1, 2, 3, 4: 2 beats 1 and ties 2 (1.5), 4 beats 1-3 and
    # ties 4 (3.5), 6 and 8 beat all (4 + 4): 13 / 16. Task 2, equal arms: 1/2.
    assert ret["across"]["poi"] == pytest.approx((13 / 16 + 0.5) / 2)
    assert ret["tasks"]["t1"]["iqm"] == pytest.approx(2.0)  # middle half 1.6, 2.4
    # Lower is better for the std: on task 1, 2 is below 3 and 4 and ties 2 (2.5), 4 ties 4
    # (0.5): 3 / 16.
    std = found[f"{A} vs {B}"]["eval_std"]
    assert std["better"] == "lower"
    assert std["across"]["poi"] == pytest.approx((3 / 16 + 0.5) / 2)
    for m in (ret, std):
        for agg in (m["across"], m["tasks"]["t1"]):
            for key in ("iqm", "poi"):
                low, high = agg[key + "_ci95"]
                assert low <= agg[key] <= high


def test_a_pair_with_a_zero_reference_mean_or_unfinished_is_not_aggregated() -> None:
    exp = load_experiment("risky_mujoco")
    no_penalties = {**arm(1.0), "penalties": [0.0] * 4}
    summary = fake_summary(
        {
            "t1": {A: arm(2.0), B: arm(1.0), C: arm(1.0)},
            "t2": {A: arm(1.0), B: no_penalties, C: arm(1.0)},
        }
    )
    summary["tasks"]["t2"]["pairs"][f"{A} vs {C}"] = {"unfinished": {A: 4, C: 2}}
    found = aggregates.summarise_aggregates(exp, summary)
    penalties = found[f"{A} vs {B}"]["penalties"]
    assert penalties["tasks"]["t2"] is None and penalties["across"] is None
    assert penalties["tasks"]["t1"] is not None
    assert found[f"{A} vs {C}"]["eval_mean"]["tasks"]["t2"] is None
    assert aggregates.profile_scores(exp, summary, "eval_mean") == {}
    text = "\n".join(aggregates.aggregate_lines(exp, found, str, figure=False))
    assert "| penalties (lower) | t2 | n/a | n/a |" in text


def test_the_stratified_interval_of_one_task_is_scipys_percentile_bootstrap() -> None:
    # One task: the stratified bootstrap is the ordinary one. Both with 20,000 resamples:
    # their percentile bounds agree to Monte Carlo error (a few hundredths of the std here).
    x = np.random.default_rng(1).normal(3.0, 1.0, 15)
    low, high = stratified_interval([[x]], iqm_across_tasks, 20_000, 0)
    ref = scipy_stats.bootstrap(
        (x,),
        lambda s, axis: scipy_stats.trim_mean(s, 0.25, axis=axis),
        n_resamples=20_000,
        method="percentile",
        random_state=np.random.default_rng(9),
    ).confidence_interval
    assert low == pytest.approx(ref.low, abs=0.03)
    assert high == pytest.approx(ref.high, abs=0.03)


def test_the_vectorised_statistics_equal_them_resample_by_resample() -> None:
    rng = np.random.default_rng(2)
    x = [rng.normal(size=(6, 5)), rng.normal(size=(6, 3))]
    y = [rng.normal(size=(6, 4)), rng.normal(size=(6, 2))]
    poi = probability_of_improvement(x, y)
    iqm = iqm_across_tasks(x)
    taus = np.array([-1.0, 0.0, 0.5])
    profile = performance_profile(x, taus)
    for k in range(6):
        assert poi[k] == pytest.approx(
            probability_of_improvement([t[k] for t in x], [t[k] for t in y])
        )
        assert iqm[k] == pytest.approx(iqm_across_tasks([t[k] for t in x]))
        np.testing.assert_allclose(profile[k], performance_profile([t[k] for t in x], taus))


def test_the_profile_band_holds_the_profile_and_is_tight_without_spread() -> None:
    taus = np.linspace(0, 2, 11)
    constant = [np.full(4, 0.5), np.full(4, 1.5)]
    low, high = profile_band(constant, taus, 300, 0)
    np.testing.assert_array_equal(low, performance_profile(constant, taus))
    np.testing.assert_array_equal(high, low)
    spread = [np.random.default_rng(4).normal(1, 0.5, 10)]
    low, high = profile_band(spread, taus, 500, 0)
    profile = performance_profile(spread, taus)
    assert np.all(low <= profile) and np.all(profile <= high) and np.any(low < high)


def test_a_higher_profile_is_better_in_every_panel(monkeypatch: pytest.MonkeyPatch) -> None:
    # One task, per-seed values 1, 2, 3, 4 for arm b (the reference, mean 2.5) and twice that
    # for arm a: normalised, b's scores are 0.4, 0.8, 1.2, 1.6 and a's 0.8, 1.6, 2.4, 3.2. At
    # the threshold 1.0, "higher is better" counts the share above it (b 1/2, a 3/4);
    # "lower is better" the share at or below it (b 1/2, a 1/4): b's curve is the higher.
    import safeoc.plotting.experiments as plots

    panels: dict[str, Any] = {}
    monkeypatch.setattr(plots, "save_performance_profiles", lambda path, p, *a: panels.update(p))
    exp = load_experiment("risky_mujoco")
    summary = fake_summary({"t1": {A: arm(2.0), B: arm(1.0), C: arm(1.0)}})
    assert aggregates.save_profiles(exp, summary, "unused.png")
    for metric, better in (("eval_cvar", "higher"), ("eval_std", "lower")):
        side, taus, curves = panels[metric]
        assert side == better
        at_one = np.argmin(np.abs(taus - 1.0))
        tau = taus[at_one]
        a_scores, b_scores = np.array([0.8, 1.6, 2.4, 3.2]), np.array([0.4, 0.8, 1.2, 1.6])
        for arm_name, scores in ((A, a_scores), (B, b_scores)):
            share = np.mean(scores > tau) if better == "higher" else np.mean(scores <= tau)
            profile, low, high = curves[arm_name]
            assert profile[at_one] == pytest.approx(share)
            assert low[at_one] <= profile[at_one] <= high[at_one]
