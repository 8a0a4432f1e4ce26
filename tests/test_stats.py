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
