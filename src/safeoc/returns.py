"""Return and advantage estimators as pure functions of time-indexed arrays.

Arrays are indexed by time on axis 0 (shape (T, ...)); ``discount_t`` is gamma times
(1 - terminated_t), so a terminal transition cuts every recursion. Truncation is not
termination: a truncated transition keeps its discount and bootstraps from the value of the
final observation, which the caller puts in ``v_t``; ``cut_t`` marks the end of a trajectory
segment (terminated or truncated) so that the recursion does not flow into the next episode.
"""

from __future__ import annotations

import numpy as np


def td_errors(
    r_t: np.ndarray, discount_t: np.ndarray, v_tm1: np.ndarray, v_t: np.ndarray
) -> np.ndarray:
    """delta_t = r_t + discount_t v_t - v_tm1 (v_tm1: value of the state acted in)."""
    return r_t + discount_t * v_t - v_tm1


def gae(
    delta_t: np.ndarray, discount_t: np.ndarray, lambda_: float, cut_t: np.ndarray
) -> np.ndarray:
    """Generalised advantage estimation: A_t = delta_t + discount_t lambda (1 - cut_t) A_{t+1}.

    Args:
        delta_t: one-step TD errors, shape (T, ...).
        discount_t: per-step discount (0 after termination), shape (T, ...).
        lambda_: the GAE lambda in [0, 1].
        cut_t: 1 where the trajectory ends at step t (terminated or truncated), shape (T, ...).
    """
    if delta_t.shape != discount_t.shape or delta_t.shape != cut_t.shape:
        raise ValueError(f"shapes differ: {delta_t.shape}, {discount_t.shape}, {cut_t.shape}")
    advantages = np.zeros_like(delta_t, dtype=np.float64)
    running = np.zeros(delta_t.shape[1:], dtype=np.float64)
    for t in range(delta_t.shape[0] - 1, -1, -1):
        running = delta_t[t] + discount_t[t] * lambda_ * (1.0 - cut_t[t]) * running
        advantages[t] = running
    return advantages


def variance_rewards(delta_t: np.ndarray) -> np.ndarray:
    """The reward of the variance Bellman equation: delta_t^2 (discount gamma^2)."""
    return delta_t * delta_t
