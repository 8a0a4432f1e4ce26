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


# -- the option-critic level: the law of total variance at every decision -----------------------


def mixture_moments(p: np.ndarray, mean: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, ...]:
    """Mean and variance of a mixture (the law of total variance), along the last axis:

    m = sum_k p_k mean_k,   v = sum_k p_k (var_k + (mean_k - m)^2).

    With ``p = mu(.|s)``, ``mean = Q(s, .)`` and ``var = sigma(s, .)`` this is V(s) and the
    variance of the return at s when the option is still to be chosen, sigma_V(s).
    """
    m = (p * mean).sum(-1)
    return m, (p * (var + (mean - m[..., None]) ** 2)).sum(-1)


def arrival_moments(
    beta: np.ndarray,
    q_w: np.ndarray,
    sigma_w: np.ndarray,
    v: np.ndarray,
    sigma_v: np.ndarray,
    xi: float,
) -> tuple[np.ndarray, ...]:
    """Moments on arrival at s' with the running option w, and the termination advantages.

    The option goes on with probability 1 - beta (then mean Q(s',w), variance sigma(s',w)) or
    terminates (mean V(s') - xi, variance sigma_V(s'); xi is the deliberation cost):

        U       = (1 - beta) Q + beta (V - xi)
        sigma_U = (1 - beta) [sigma + (Q - U)^2] + beta [sigma_V + (V - xi - U)^2]
        A_Q^beta     = Q - V + xi                                   (= -dU / dbeta)
        A_sigma^beta = sigma - sigma_V + (2 beta - 1) (Q - V + xi)^2  (= -dsigma_U / dbeta)

    Returns (U, sigma_U, A_Q^beta, A_sigma^beta).
    """
    a_q = q_w - v + xi
    u = q_w - beta * a_q
    sigma_u = (1.0 - beta) * (sigma_w + (q_w - u) ** 2) + beta * (sigma_v + (v - xi - u) ** 2)
    a_sigma = sigma_w - sigma_v + (2.0 * beta - 1.0) * a_q**2
    return u, sigma_u, a_q, a_sigma


def option_critic_advantages(
    r_t: np.ndarray,
    terminated_t: np.ndarray,
    cut_t: np.ndarray,
    switch_t: np.ndarray,
    q_t: np.ndarray,
    sigma_t: np.ndarray,
    v_t: np.ndarray,
    sigma_v_t: np.ndarray,
    u_next: np.ndarray,
    sigma_u_next: np.ndarray,
    gamma: float,
    lambda_: float,
    psi: float,
    xi: float,
) -> dict[str, np.ndarray]:
    """The advantages and targets of Safe-PPOC from one rollout, arrays of shape (T, N).

    Row t: the agent acts at s_t with option w_t (``switch_t`` = 1 when w_t was drawn because
    the previous option terminated at s_t, not at an episode start), q_t = Q(s_t, w_t),
    sigma_t = sigma(s_t, w_t), v_t = V(s_t), sigma_v_t = sigma_V(s_t) (``mixture_moments``);
    ``u_next`` and ``sigma_u_next`` are the arrival moments at s_{t+1} with w_t
    (``arrival_moments``, at the final observation where the episode ended). The next value is
    the sampled Q(s_{t+1}, w_{t+1}) inside a segment and the arrival moments where the segment
    ends (rollout end, truncation; zero after termination), and a switch costs xi:

        r'_t        = r_t - xi switch_{t+1}                (inside a segment)
        delta_t     = r'_t + gamma (1 - term_t) Q_next - q_t
        delta_bar_t = delta_t^2 + gamma^2 (1 - term_t) sigma_next - sigma_t
        A_Q = GAE(delta; gamma, lambda), A_sigma = GAE(delta_bar; gamma^2, lambda)
        adv_t        = A_Q - psi A_sigma                                   (intra-option policy)
        adv_option_t = [A_Q + q - v] - psi [A_sigma + sigma + (q - v)^2 - sigma_v]  (choice)
        ret_q = A_Q + q,  ret_sigma = A_sigma + sigma                       (critic targets)
    """
    live = 1.0 - terminated_t
    inside = np.zeros(r_t.shape, dtype=bool)
    inside[:-1] = cut_t[:-1] == 0
    q_next = np.where(inside, np.roll(q_t, -1, axis=0), u_next)
    sigma_next = np.where(inside, np.roll(sigma_t, -1, axis=0), sigma_u_next)
    reward = r_t - xi * np.where(inside, np.roll(switch_t, -1, axis=0), 0.0)
    delta = td_errors(reward, gamma * live, q_t, q_next)
    a_q = gae(delta, gamma * live, lambda_, cut_t)
    delta_bar = td_errors(variance_rewards(delta), gamma**2 * live, sigma_t, sigma_next)
    a_sigma = gae(delta_bar, gamma**2 * live, lambda_, cut_t)
    return {
        "a_q": a_q,
        "a_sigma": a_sigma,
        "adv": a_q - psi * a_sigma,
        "adv_option": (a_q + q_t - v_t) - psi * (a_sigma + sigma_t + (q_t - v_t) ** 2 - sigma_v_t),
        "ret_q": a_q + q_t,
        "ret_sigma": a_sigma + sigma_t,
        "delta": delta,
    }
