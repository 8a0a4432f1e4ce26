"""Running statistics of observations and returns, and the normalisations they drive.

Compiled (Numba) because they run once or twice per environment step, where NumPy's per-call
overhead on arrays of a dozen numbers was a tenth of a rollout's time; the arithmetic is
written in the order of the NumPy formulas, so the numbers are the same.
"""

from __future__ import annotations

import numba
import numpy as np
import torch


class RunningMeanStd:
    """Running mean and variance of batches (Chan et al.'s parallel update), starting from a
    prior of weight 1e-4 at mean 0 and variance 1:

        delta = mean_b - mean,  N = count + n,  mean <- mean + delta n / N,
        var <- (var count + var_b n + delta^2 count n / N) / N,  count <- N.
    """

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.shape = shape
        size = int(np.prod(shape, dtype=np.int64))
        self.moments = np.stack([np.zeros(size), np.ones(size)])  # rows: mean, var
        self.counter = np.array([1e-4])

    @property
    def mean(self) -> np.ndarray:
        return self.moments[0].reshape(self.shape)

    @property
    def var(self) -> np.ndarray:
        return self.moments[1].reshape(self.shape)

    @property
    def count(self) -> float:
        return float(self.counter[0])

    def update(self, x: np.ndarray) -> None:
        """Add the rows of ``x`` (shape (n, *shape))."""
        _update_moments(self.moments, self.counter, np.ascontiguousarray(x, dtype=np.float64))

    def state(self) -> dict[str, torch.Tensor]:
        return {
            "mean": torch.tensor(self.mean),
            "var": torch.tensor(self.var),
            "count": torch.tensor(self.count, dtype=torch.float64),
        }

    def load(self, state: dict[str, torch.Tensor]) -> None:
        self.moments[0] = state["mean"].numpy().reshape(-1)
        self.moments[1] = state["var"].numpy().reshape(-1)
        self.counter[0] = float(state["count"])


def standardise(raw: np.ndarray, rms: RunningMeanStd, clip: float) -> np.ndarray:
    """clip((raw - mean) / sqrt(var + 1e-8), -clip, clip), row by row."""
    out = np.empty(raw.shape)
    _standardise(np.ascontiguousarray(raw, dtype=np.float64), rms.moments, clip, out)
    return out


def scale_rewards(
    reward: np.ndarray,
    done: np.ndarray,
    running_return: np.ndarray,
    rms: RunningMeanStd,
    gamma: float,
    clip: float,
) -> np.ndarray:
    """The reward divided by the running std of the discounted return, clipped to [-clip, clip]:
    ``running_return`` <- gamma running_return + reward (in place), its statistics updated, and
    zeroed where the episode ended."""
    out = np.empty(reward.shape)
    _scale_rewards(reward, done, running_return, rms.moments, rms.counter, gamma, clip, out)
    return out


@numba.njit(cache=True)
def _update_moments(moments, counter, x):  # pragma: no cover - compiled
    n, size = x.shape[0], moments.shape[1]
    flat = x.reshape(n, size)
    count = counter[0]
    total = count + n
    for j in range(size):
        if n == 1:
            batch_mean, batch_var = flat[0, j], 0.0
        else:
            batch_mean = flat[:, j].sum() / n
            batch_var = ((flat[:, j] - batch_mean) ** 2).sum() / n
        mean, var = moments[0, j], moments[1, j]
        delta = batch_mean - mean
        moments[0, j] = mean + delta * n / total
        m2 = var * count + batch_var * n + delta**2 * count * n / total
        moments[1, j] = m2 / total
    counter[0] = total


@numba.njit(cache=True)
def _standardise(raw, moments, clip, out):  # pragma: no cover - compiled
    for i in range(raw.shape[0]):
        for j in range(raw.shape[1]):
            z = (raw[i, j] - moments[0, j]) / np.sqrt(moments[1, j] + 1e-8)
            out[i, j] = min(max(z, -clip), clip)


@numba.njit(cache=True)
def _scale_rewards(
    reward, done, running_return, moments, counter, gamma, clip, out
):  # pragma: no cover - compiled
    n = reward.shape[0]
    for i in range(n):
        running_return[i] = running_return[i] * gamma + reward[i]
    _update_moments(moments, counter, running_return.reshape(n, 1))
    for i in range(n):
        if done[i]:
            running_return[i] = 0.0
        scaled = reward[i] / np.sqrt(moments[1, 0] + 1e-8)
        out[i] = min(max(scaled, -clip), clip)
