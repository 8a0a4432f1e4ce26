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


# -- power analysis ------------------------------------------------------------------------------


def percentile_intervals(
    x: np.ndarray, y: np.ndarray, statistic: Callable[..., Any], resamples: int, rng: Any
) -> np.ndarray:
    """95% percentile bootstrap intervals of ``statistic(x, y)`` for many experiments at once:
    ``x`` (E, n) and ``y`` (E, m), each experiment's seeds resampled within each arm; (E, 2)."""
    experiments, n = x.shape
    m = y.shape[1]
    rows = np.arange(experiments)[:, None, None]
    xs = x[rows, rng.integers(n, size=(experiments, resamples, n))]
    ys = y[rows, rng.integers(m, size=(experiments, resamples, m))]
    values = statistic(xs, ys, axis=-1)
    # NaN where any resample's statistic is (0 / 0), as SciPy's bootstrap gives the experiment
    return np.percentile(values, [2.5, 97.5], axis=1).T


def decided_share(
    a: np.ndarray,
    b: np.ndarray,
    n: int,
    statistic: Callable[..., Any],
    side: str,
    bound: float,
    experiments: int,
    resamples: int,
    seed: int,
) -> float:
    """The share of simulated experiments, ``n`` seeds per arm drawn with replacement from the
    values ``a`` and ``b``, whose 95% percentile bootstrap interval of ``statistic`` lies wholly
    ``side`` ("below" or "above") ``bound``: the power of that test where ``a`` and ``b`` carry
    an effect, its false-positive rate where they carry none."""
    decides = (
        (lambda v, low, high: high < bound)
        if side == "below"
        else (lambda v, low, high: low > bound)
    )
    return share_decided(a, b, n, statistic, decides, experiments, resamples, seed)


def comparable_decided_share(
    a: np.ndarray,
    b: np.ndarray,
    n: int,
    statistic: Callable[..., Any],
    bound: float,
    experiments: int,
    resamples: int,
    seed: int,
    below: bool,
) -> float:
    """The share of simulated experiments (as ``decided_share``) that the comparable rule
    decides the way the truth is: where the true ratio lies ``below`` ``bound``, its 95%
    interval wholly below it ("not reproduced"); else the ratio at least ``bound`` with its
    interval reaching 1 ("reproduced"). A decision the other way is an error, not power."""

    def decides(value: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        return high < bound if below else (value >= bound) & (high >= 1)

    return share_decided(a, b, n, statistic, decides, experiments, resamples, seed)


def share_decided(
    a: np.ndarray,
    b: np.ndarray,
    n: int,
    statistic: Callable[..., Any],
    decides: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
    experiments: int,
    resamples: int,
    seed: int,
) -> float:
    """The share of ``experiments`` simulated experiments, ``n`` seeds per arm drawn with
    replacement from ``a`` and ``b`` (each as ``as_population``), for which
    ``decides(value, low, high)`` (the statistic and its 95% percentile bootstrap interval) is
    true."""
    rng = np.random.default_rng(seed)
    x = rng.choice(as_population(a), size=(experiments, n))
    y = rng.choice(as_population(b), size=(experiments, n))
    chunk = max(1, SIMULATED_VALUES // (resamples * n))  # experiments resampled at once
    decided = 0
    for start in range(0, experiments, chunk):
        part = slice(start, start + chunk)
        low, high = percentile_intervals(x[part], y[part], statistic, resamples, rng).T
        value = statistic(x[part], y[part], axis=-1)
        decided += int(np.sum(decides(value, low, high)))
    return decided / experiments


SIMULATED_VALUES = 4_000_000  # resampled values per arm held at once (32 MB)


def as_population(values: np.ndarray) -> np.ndarray:
    """A pilot's k values as a population to draw seeds from: their deviations from their mean
    scaled by sqrt(k / (k - 1)), so that the population's variance (over its k values) is the
    pilot's sample variance s^2 (ddof 1), the unbiased estimate of the seeds' variance. Drawn
    from the values themselves, seeds would vary by (k - 1)/k s^2, and the seeds a claim needs
    would come out too few by about that factor (20% for a 5-seed pilot). The mean and the
    shape are kept; fewer than 2 values are returned as they are."""
    values = np.asarray(values, dtype=float)
    if values.size < 2:
        return values
    k = values.size
    return values.mean() + (values - values.mean()) * np.sqrt(k / (k - 1))


def with_effect(
    a: np.ndarray, b: np.ndarray, statistic: str, side: str, effect: float
) -> np.ndarray:
    """Arm a's pilot values changed so that the statistic against arm b's equals the stated
    effect, a relative change ``effect`` in the claimed direction (``side`` of 1 for a ratio, of
    0 for a difference): for ``mean_ratio`` a scaled to mean (1 -/+ effect) mean(b); for
    ``mean_difference`` a shifted to mean mean(b) -/+ effect |mean(b)|; for ``std_ratio`` a's
    deviations from its mean scaled to sample std (1 -/+ effect) std(b). Arm a's own shape is
    kept (for ``mean_ratio`` where a's and b's means differ in sign, a's values are mirrored:
    its spread kept, its skew reversed)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    sign = -1.0 if side == "below" else 1.0
    if statistic == "mean_ratio":
        return a * ((1 + sign * effect) * b.mean() / a.mean())
    if statistic == "mean_difference":
        return a + (b.mean() + sign * effect * abs(b.mean()) - a.mean())
    if statistic == "std_ratio":
        return a.mean() + (a - a.mean()) * ((1 + sign * effect) * sample_std(b) / sample_std(a))
    raise ValueError(f"no effect size for the statistic {statistic!r}")


def seeds_for_power(
    power_at: Callable[[int], float], target: float, max_seeds: int
) -> tuple[int | None, float]:
    """The fewest seeds n in [2, ``max_seeds``] from which ``power_at`` stays at or above
    ``target`` up to ``max_seeds`` (every n checked, from ``max_seeds`` down), and the power at
    n; (None, power at ``max_seeds``) when even that falls short. The bootstrap test's power
    need not grow with n: at two or three seeds its percentile interval is too narrow (its
    false-positive rate several times its level) and decides more often than at four, and
    where a small pilot's values are mostly one value, draws of that value alone give
    degenerate intervals that decide; a power reached at few seeds and lost at more is not
    counted."""
    top = power_at(max_seeds)
    if top < target:
        return None, top
    n, at = max_seeds, top
    while n > 2:
        below = power_at(n - 1)
        if below < target:
            break
        n, at = n - 1, below
    return n, at


# -- aggregates across tasks (Agarwal et al., 2021: rliable's definitions) -----------------------
# Each function takes one array of per-run scores per task; an array may carry leading axes (the
# stratified bootstrap's resamples), the runs being the last axis.


def iqm_across_tasks(scores: list[np.ndarray]) -> Any:
    """The interquartile mean of every run's score of every task, pooled: rliable's IQM of a
    (runs x tasks) score matrix, ``scipy.stats.trim_mean(scores, 0.25)`` over all of it."""
    pooled = np.concatenate([np.asarray(s, dtype=float) for s in scores], axis=-1)
    return stats.trim_mean(pooled, 0.25, axis=-1)[()]


def probability_of_improvement(x: list[np.ndarray], y: list[np.ndarray]) -> Any:
    """P(X > Y) averaged over tasks: per task, over every pair of a run of x and a run of y,
    1 where x's score is larger, 1/2 where they tie (the Mann-Whitney U over n m), then the
    mean over tasks; rliable's ``probability_of_improvement``."""
    per_task = []
    for xt, yt in zip(x, y, strict=True):
        xt = np.asarray(xt, dtype=float)[..., :, None]
        yt = np.asarray(yt, dtype=float)[..., None, :]
        per_task.append(np.mean((xt > yt) + 0.5 * (xt == yt), axis=(-2, -1)))
    return np.mean(per_task, axis=0)[()]


def stratified_draws(
    groups: list[list[np.ndarray]], resamples: int, rng: np.random.Generator
) -> list[list[np.ndarray]]:
    """``resamples`` stratified bootstrap samples of each group (an algorithm: one array of
    per-run scores per task): each task's runs drawn with replacement within that task,
    independently per group and task; each array (resamples, runs)."""
    out = []
    for group in groups:
        drawn = []
        for task in group:
            task = np.asarray(task, dtype=float)
            drawn.append(task[rng.integers(len(task), size=(resamples, len(task)))])
        out.append(drawn)
    return out


def stratified_interval(
    groups: list[list[np.ndarray]],
    statistic: Callable[..., Any],
    resamples: int,
    seed: int,
) -> tuple[float, float]:
    """95% percentile interval of ``statistic(*groups)`` by the stratified bootstrap
    (``stratified_draws``; ``statistic`` maps arrays (resamples, runs) to (resamples,))."""
    values = statistic(*stratified_draws(groups, resamples, np.random.default_rng(seed)))
    low, high = np.percentile(values, [2.5, 97.5])
    return float(low), float(high)


def performance_profile(scores: list[np.ndarray], taus: np.ndarray) -> np.ndarray:
    """The share of all runs of all tasks whose score exceeds each threshold of ``taus``: the
    run-score distribution of rliable's performance profiles (every task weighted by its runs,
    equal when every task has the same number); leading axes of the scores are kept."""
    pooled = np.concatenate([np.asarray(s, dtype=float) for s in scores], axis=-1)
    taus = np.asarray(taus, dtype=float)
    return np.mean(pooled[..., None, :] > taus[:, None], axis=-1)


def profile_band(
    scores: list[np.ndarray], taus: np.ndarray, resamples: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """95% stratified bootstrap band of ``performance_profile`` at every threshold."""
    (drawn,) = stratified_draws([scores], resamples, np.random.default_rng(seed))
    low, high = np.percentile(performance_profile(drawn, taus), [2.5, 97.5], axis=0)
    return low, high
