"""Statistics shared by the experiments: bootstrap intervals and the interquartile mean."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import stats


def bootstrap_interval(
    samples: tuple[np.ndarray, ...], statistic: Callable[..., Any], resamples: int, seed: int
) -> tuple[float, float]:
    """95% percentile bootstrap interval of ``statistic`` (independent resampling per sample;
    NaN for samples of fewer than 2 values)."""
    if min(len(s) for s in samples) < 2:
        return (float("nan"), float("nan"))
    result = stats.bootstrap(
        samples,
        statistic,
        n_resamples=resamples,
        method="percentile",
        confidence_level=0.95,
        vectorized=True,
        paired=False,
        random_state=np.random.default_rng(seed),
    )
    return (float(result.confidence_interval.low), float(result.confidence_interval.high))


def bootstrap_band(curves: np.ndarray, resamples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """95% percentile bootstrap interval of the mean over seeds of ``curves`` (seeds, points),
    at every point (seeds resampled); the mean itself where there is a single seed."""
    curves = np.asarray(curves, dtype=float)
    if len(curves) < 2 or np.all(curves == curves[0]):
        mean = curves.mean(axis=0)
        return mean, mean
    result = stats.bootstrap(
        (curves,),
        mean_stat,
        n_resamples=resamples,
        method="percentile",
        confidence_level=0.95,
        vectorized=True,
        axis=0,
        random_state=np.random.default_rng(seed),
    )
    return result.confidence_interval.low, result.confidence_interval.high


def mean_stat(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def sample_std(x: np.ndarray, axis: int | None = None) -> Any:
    """The sample standard deviation (ddof 1) of every spread the project reports; NaN where
    fewer than two values."""
    x = np.asarray(x, dtype=float)
    n = x.size if axis is None else x.shape[axis]
    if n < 2:
        return np.full(np.delete(x.shape, axis) if axis is not None else (), np.nan)[()]
    return np.std(x, axis=axis, ddof=1)


def std_stat(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.std(x, axis=axis, ddof=1)


def mean_ratio(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):  # a resample of zeros
        return np.mean(x, axis=axis) / np.mean(y, axis=axis)


def std_ratio(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):  # a resample of equal values
        return np.std(x, axis=axis, ddof=1) / np.std(y, axis=axis, ddof=1)


def iqm_stat(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """The interquartile mean along ``axis`` (for the bootstrap)."""
    return stats.trim_mean(x, 0.25, axis=axis)


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% of the values."""
    return float(stats.trim_mean(np.asarray(x, dtype=float), 0.25))
