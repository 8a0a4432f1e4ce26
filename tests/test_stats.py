"""The experiments' statistics against naive loops."""

from __future__ import annotations

import numpy as np
import pytest

from safeoc.experiments.stats import bootstrap_interval, mean_ratio


def naive_percentile_interval(
    x: np.ndarray, y: np.ndarray, resamples: int, seed: int
) -> tuple[float, float]:
    """The 95% percentile bootstrap of mean(x) / mean(y), each sample resampled on its own."""
    rng = np.random.default_rng(seed)
    values = [
        x[rng.integers(0, len(x), len(x))].mean() / y[rng.integers(0, len(y), len(y))].mean()
        for _ in range(resamples)
    ]
    low, high = np.percentile(values, [2.5, 97.5])
    return float(low), float(high)


def test_bootstrap_interval_is_the_percentile_bootstrap_resampling_each_arm_apart() -> None:
    # Skewed returns (so the "basic" interval, the percentile one reflected about the
    # estimate, is far from it) and a second arm that follows the first seed by seed (so
    # resampling the seeds of both arms together, "paired", would give a much narrower one).
    rng = np.random.default_rng(7)
    x = rng.exponential(1.0, 8) + 1.0
    y = 1.1 * x + rng.normal(0.0, 0.05, 8)
    low, high = naive_percentile_interval(x, y, 40_000, seed=1)
    width = high - low
    got = bootstrap_interval((x, y), mean_ratio, 10_000, seed=0)
    # Monte Carlo error of the endpoints at these resample counts: ~2% of the width.
    assert got == pytest.approx((low, high), abs=0.06 * width)
    assert np.isnan(bootstrap_interval((x[:1], y), mean_ratio, 100, seed=0)).all()


def test_the_ratios_and_spreads_against_hand_computed_values() -> None:
    from safeoc.experiments.stats import iqm, iqm_stat, sample_std, std_ratio

    # Samples of unequal sizes, so a wrong ddof does not cancel in the ratio of spreads:
    # x = (1, 3): sample variance 2; y = (0, 3, 6): sample variance 9.
    x, y = np.array([1.0, 3.0]), np.array([0.0, 3.0, 6.0])
    assert std_ratio(x, y) == pytest.approx(np.sqrt(2.0) / 3.0)
    assert mean_ratio(x, y) == pytest.approx(2.0 / 3.0)
    assert sample_std(y) == pytest.approx(3.0)
    assert np.isnan(sample_std(np.array([5.0])))
    assert np.isnan(sample_std(np.ones((1, 3)), axis=0)).all()
    # The interquartile mean of 8 values: the mean of the middle four, (3 + 4 + 100 + 200) / 4.
    values = np.array([400.0, 1.0, 300.0, 2.0, 200.0, 3.0, 100.0, 4.0])
    assert iqm(values) == pytest.approx(76.75)
    assert iqm_stat(np.stack([values, values + 1.0]), axis=-1) == pytest.approx([76.75, 77.75])


# -- aggregates across tasks ---------------------------------------------------------------------


def test_the_interquartile_mean_across_tasks_pools_every_run() -> None:
    from safeoc.experiments.stats import iqm_across_tasks

    # 1..8 pooled: the middle half is 3, 4, 5, 6.
    assert iqm_across_tasks([np.array([1.0, 8.0, 2.0, 7.0]), np.array([3.0, 6.0, 4.0, 5.0])]) == 4.5


def test_the_probability_of_improvement_solved_by_hand() -> None:
    from safeoc.experiments.stats import probability_of_improvement

    # Task 1: x = 1, 2, 3 against y = 2, 2: pairs 0, 0, 1/2, 1/2, 1, 1 -> 1/2. Task 2: x = 5
    # against y = 1, 9: 1 and 0 -> 1/2. Task 3: x = 4 against y = 3: 1. Mean over tasks: 2/3.
    x = [np.array([1.0, 2.0, 3.0]), np.array([5.0]), np.array([4.0])]
    y = [np.array([2.0, 2.0]), np.array([1.0, 9.0]), np.array([3.0])]
    assert probability_of_improvement(x, y) == pytest.approx(2 / 3)
    assert probability_of_improvement(y, x) == pytest.approx(1 / 3)


def test_the_stratified_bootstrap_resamples_within_each_task() -> None:
    from safeoc.experiments.stats import iqm_across_tasks, stratified_interval

    # Task 1's runs all score 0, task 2's all 1: resampling within tasks keeps four of each,
    # so every resample's IQM is the same (an unstratified bootstrap would move it).
    tasks = [np.zeros(4), np.ones(4)]
    low, high = stratified_interval([tasks], iqm_across_tasks, 200, 0)
    assert low == high == iqm_across_tasks(tasks) == 0.5
    # With spread, the interval holds the estimate and has width.
    rng = np.random.default_rng(3)
    spread = [rng.normal(0, 1, 10), rng.normal(2, 1, 10)]
    low, high = stratified_interval([spread], iqm_across_tasks, 500, 0)
    assert low < iqm_across_tasks(spread) < high


def test_the_stratified_draws_are_independent_across_tasks_and_groups() -> None:
    # Two groups of two equal tasks, values 0-9: shared indices would make the resampled means
    # equal (correlation 1); independent draws are uncorrelated (2,000 resamples: s.e. 0.022).
    from safeoc.experiments.stats import stratified_draws

    task = np.arange(10.0)
    drawn = stratified_draws([[task, task], [task, task]], 2000, np.random.default_rng(0))
    means = [d.mean(axis=1) for group in drawn for d in group]
    assert all(d.shape == (2000, 10) for group in drawn for d in group)
    correlation = np.corrcoef(means)
    assert np.abs(correlation[np.triu_indices(4, 1)]).max() < 0.1, correlation


def test_the_performance_profile_counts_runs_above_each_threshold() -> None:
    from safeoc.experiments.stats import performance_profile

    scores = [np.array([0.1, 0.5]), np.array([0.9, 1.5])]
    np.testing.assert_allclose(
        performance_profile(scores, np.array([0.0, 0.5, 1.0, 2.0])), [1, 0.5, 0.25, 0]
    )
