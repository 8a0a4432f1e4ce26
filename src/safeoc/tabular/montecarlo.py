"""Monte Carlo estimates of the per-start-state mean and variance of return (compiled).

For every start state s, ``n_rollouts`` episodes start in s with the first option drawn from
mu(.|s) and follow the fixed policies pi, beta, mu on the exact model (the paper's Fig. 4 uses 100
roll-outs per start state). The return is the discounted sum of rewards up to termination or the
horizon. Standard errors: se(mean) = sqrt(s^2 / n); se(s^2) = sqrt((m4 - s^4 (n-3)/(n-1)) / n)
with m4 the sample fourth central moment.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np

from safeoc.envs.model import TabularModel
from safeoc.returns import sample_moments
from safeoc.tabular.engine import cdf_index, draw_reward
from safeoc.tabular.exact import OptionPolicy
from safeoc.tabular.soc import draw


@dataclass(frozen=True)
class MonteCarloEstimate:
    """Per-start-state estimates, shapes (trials, S); NaN where no roll-out started.

    Attributes:
        mean: the sample mean of the discounted return.
        var: its unbiased sample variance.
        se_mean: the standard error of ``mean``, sqrt(s^2 / n).
        se_var: the standard error of ``var`` (module docstring).
        n_rollouts: the number of roll-outs n per start state.
    """

    mean: np.ndarray
    var: np.ndarray
    se_mean: np.ndarray
    se_var: np.ndarray
    n_rollouts: int


def default_horizon(gamma: float, tolerance: float = 1e-12) -> int:
    """Steps after which gamma^t < tolerance: the discounted tail is negligible.

    Args:
        gamma: the discount gamma.
        tolerance: the weight gamma^t below which the tail is dropped.

    Returns:
        The horizon in steps (1 for gamma <= 0).

    Raises:
        ValueError: where ``gamma`` >= 1.
    """
    if gamma <= 0.0:
        return 1
    if gamma >= 1.0:
        raise ValueError("gamma = 1 needs an explicit horizon")
    return math.ceil(math.log(tolerance) / math.log(gamma))


@numba.njit(cache=True, nogil=True)
def rollout_returns(
    rng,
    pi_cdf,
    beta,
    mu_cdf,
    next_cdf,
    reward_values,
    reward_cdf,
    reward_count,
    reward_std,
    terminal,
    starts,
    n_rollouts,
    gamma,
    horizon,
    out,
):
    """Fill ``out[i, k]`` with the discounted return of roll-out k from ``starts[i]``.

    Args:
        rng (numpy.random.Generator): the trial's generator.
        pi_cdf (numpy.ndarray): cumulative pi(. | s, w), shape (S, W, A).
        beta (numpy.ndarray): beta(s, w), shape (S, W).
        mu_cdf (numpy.ndarray): cumulative mu(. | s), shape (S, W).
        next_cdf (numpy.ndarray): cumulative P(. | s, a), shape (S, A, S).
        reward_values (numpy.ndarray): reward outcome values (``TabularModel.reward_draws``),
            shape (S, A, S, K).
        reward_cdf (numpy.ndarray): their cumulative probabilities, shape (S, A, S, K).
        reward_count (numpy.ndarray): the number of outcomes, shape (S, A, S).
        reward_std (numpy.ndarray): the std of the Normal noise added, shape (S, A, S).
        terminal (numpy.ndarray): True where an episode ends on arrival, shape (S,).
        starts (numpy.ndarray): the start states, int64, shape (n_starts,).
        n_rollouts (int): the roll-outs per start state.
        gamma (float): the discount gamma.
        horizon (int): the maximum steps per roll-out.
        out (numpy.ndarray): the returns, shape (n_starts, n_rollouts), written in place.
    """
    for i in range(starts.shape[0]):
        for k in range(n_rollouts):
            s = starts[i]
            w = cdf_index(mu_cdf[s], rng.random())
            total = 0.0
            discount = 1.0
            for _ in range(horizon):
                a = cdf_index(pi_cdf[s, w], rng.random())
                s2 = cdf_index(next_cdf[s, a], rng.random())
                r = draw_reward(reward_values, reward_cdf, reward_count, reward_std, s, a, s2, rng)
                total += discount * r
                discount *= gamma
                if terminal[s2]:
                    break
                if rng.random() < beta[s2, w]:
                    w = cdf_index(mu_cdf[s2], rng.random())
                s = s2
            out[i, k] = total


def monte_carlo(
    policy: OptionPolicy,
    model: TabularModel,
    gamma: float,
    n_rollouts: int = 100,
    seed: int = 0,
    starts: np.ndarray | None = None,
    horizon: int | None = None,
    workers: int | None = None,
) -> MonteCarloEstimate:
    """Estimate mean and variance of return from each start state for a batch of policies.

    Args:
        policy: probabilities with a leading trial axis (pi (B,S,W,A), beta and mu (B,S,W)).
        model: the exact model the roll-outs follow.
        gamma: the discount gamma of the return.
        n_rollouts: roll-outs per start state and trial (>= 2).
        seed: the root seed; trial b draws from the b-th child of its ``SeedSequence``.
        starts: start states (default: every state with positive start probability).
        horizon: maximum steps per roll-out (default: until gamma^t < 1e-12).
        workers: threads running trials at once (default: the number of CPUs; at most one
            per trial).

    Returns:
        The estimates, shapes (B, S); NaN in the states not among ``starts``.

    Raises:
        ValueError: where ``n_rollouts`` < 2, the policy has no leading trial axis, or
            gamma >= 1 without a ``horizon``.
    """
    if n_rollouts < 2:
        raise ValueError(f"n_rollouts must be >= 2, got {n_rollouts}")
    if policy.pi.ndim != 4:
        raise ValueError("monte_carlo needs policies with a leading trial axis")
    trials, n_s = policy.pi.shape[0], policy.pi.shape[1]
    start_states = (
        np.flatnonzero(model.start > 0) if starts is None else np.asarray(starts, dtype=np.int64)
    )
    steps = default_horizon(gamma) if horizon is None else int(horizon)
    pi_cdf = np.cumsum(policy.pi, axis=-1)
    mu_cdf = np.cumsum(policy.mu, axis=-1)
    next_cdf = np.ascontiguousarray(np.cumsum(model.P, axis=2))
    rewards = model.reward_draws()
    returns = np.zeros((trials, len(start_states), n_rollouts))
    children = np.random.SeedSequence(seed).spawn(trials)

    def one(b: int) -> None:
        rng = np.random.Generator(np.random.PCG64(children[b]))
        rollout_returns(
            rng,
            np.ascontiguousarray(pi_cdf[b]),
            np.ascontiguousarray(policy.beta[b]),
            np.ascontiguousarray(mu_cdf[b]),
            next_cdf,
            *rewards,
            model.terminal,
            start_states,
            n_rollouts,
            gamma,
            steps,
            returns[b],
        )

    with ThreadPoolExecutor(max_workers=max(1, min(workers or os.cpu_count() or 1, trials))) as ex:
        list(ex.map(one, range(trials)))
    full = [np.full((trials, n_s), np.nan) for _ in range(4)]
    for arr, est in zip(full, sample_moments(returns), strict=True):
        arr[:, start_states] = est
    return MonteCarloEstimate(*full, n_rollouts=n_rollouts)


def sample_trajectory(
    policy: OptionPolicy,
    model: TabularModel,
    start: int,
    rng: np.random.Generator,
    max_steps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """One test-time episode of a single (unbatched) policy from ``start``.

    Returns the visited states (length T+1) and the option in control of each move (length T).

    Args:
        policy: one option policy, without batch axes (pi (S, W, A), beta and mu (S, W)).
        model: the exact model (transitions, terminal states).
        start: the start state.
        rng: the generator of every draw.
        max_steps: the most moves T.

    Returns:
        ``(states, options)``: integer arrays of lengths T + 1 and T.
    """
    states, options = [start], []
    s = start
    w = draw(policy.mu[s], rng.random())
    for _ in range(max_steps):
        a = draw(policy.pi[s, w], rng.random())
        s_next = draw(model.P[s, a], rng.random())
        options.append(w)
        states.append(s_next)
        if model.terminal[s_next]:
            break
        if rng.random() < policy.beta[s_next, w]:
            w = draw(policy.mu[s_next], rng.random())
        s = s_next
    return np.array(states), np.array(options)
