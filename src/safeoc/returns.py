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
    """delta_t = r_t + discount_t v_t - v_tm1 (v_tm1: value of the state acted in).

    Args:
        r_t: rewards, shape (T, ...).
        discount_t: per-step discount gamma (1 - terminated_t), shape (T, ...).
        v_tm1: values of the states acted in, s_t, shape (T, ...).
        v_t: values of the next states s_{t+1} (of the final observation after a
            truncation), shape (T, ...).

    Returns:
        delta_t, shape (T, ...).
    """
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

    Returns:
        A_t, float64, of the shape of ``delta_t``.

    Raises:
        ValueError: where the shapes of ``delta_t``, ``discount_t`` and ``cut_t`` differ.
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
    """The reward of the variance Bellman equation: delta_t^2 (discount gamma^2).

    Args:
        delta_t: TD errors of the mean critic, shape (T, ...).

    Returns:
        delta_t^2, of the shape of ``delta_t``.
    """
    return delta_t * delta_t


# -- the option-critic level: the law of total variance at every decision -----------------------


def mixture_moments(p: np.ndarray, mean: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, ...]:
    """Mean and variance of a mixture (the law of total variance), along the last axis:

    m = sum_k p_k mean_k,   v = sum_k p_k (var_k + (mean_k - m)^2).

    With ``p = mu(.|s)``, ``mean = Q(s, .)`` and ``var = sigma(s, .)`` this is V(s) and the
    variance of the return at s when the option is still to be chosen, sigma_V(s).

    Args:
        p: the mixture's weights (summing to 1) on the last axis, shape (..., K).
        mean: the components' means, shape (..., K).
        var: the components' variances, shape (..., K).

    Returns:
        ``(m, v)``: the mixture's mean and variance, each of shape (...).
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

    Args:
        beta: beta(s', w), the running option's termination probability at s', shape (...).
        q_w: Q(s', w), the running option's mean of return at s'.
        sigma_w: sigma(s', w), its variance of return at s'.
        v: V(s') = sum_w' mu(w'|s') Q(s', w'), the mean when the option is to be chosen.
        sigma_v: sigma_V(s'), the variance when the option is to be chosen
            (``mixture_moments``).
        xi: the deliberation cost xi of a termination.

    Returns:
        ``(U, sigma_U, A_Q^beta, A_sigma^beta)``, arrays of the inputs' broadcast shape.
    """
    a_q = q_w - v + xi
    u = q_w - beta * a_q
    sigma_u = (1.0 - beta) * (sigma_w + (q_w - u) ** 2) + beta * (sigma_v + (v - xi - u) ** 2)
    a_sigma = sigma_w - sigma_v + (2.0 * beta - 1.0) * a_q**2
    return u, sigma_u, a_q, a_sigma


# -- variance targets: one per estimator of Var[G | s, w] ---------------------------------------
#
# Each returns the variance advantage A_sigma_t = R_sigma_t - sigma_t in GAE form, from the TD
# errors delta_t of the mean critic (``td_errors`` with the sampled next option inside a segment
# and the arrival value at its end), ``live_t`` = 1 - terminated_t, ``cut_t`` and the head's own
# values at s_t and at s_{t+1} (``sigma_next``: the sampled next option's value inside a segment,
# the arrival moment sigma_U at its end). What each converges to when Q = Q* + eps is derived in
# docs/deep.md ("Variance targets").

VARIANCE_TARGETS = ("td", "deviation", "dve", "moment")
# Targets psi may act through; "moment" (E[G^2] - Q^2) is a diagnostic head only.
ACTING_TARGETS = ("td", "deviation", "dve")
# How a variance head is fitted to its target (``ppoc.variance_loss``); each is minimised at
# sigma(s, w) = E[R_sigma | s, w], so the loss changes the fit, never what is fitted.
VARIANCE_LOSSES = ("mse", "gamma", "beta-nll")


def head_name(target: str, loss: str) -> str:
    """A variance head's name: its target, with ``:loss`` where it is not fitted by "mse"
    (so the heads of runs from before the loss was a setting keep their names).

    Args:
        target: the head's variance target, one of ``VARIANCE_TARGETS``.
        loss: its loss, one of ``VARIANCE_LOSSES``.

    Returns:
        "target" or "target:loss", e.g. "deviation" or "deviation:gamma".
    """
    return target if loss == "mse" else f"{target}:{loss}"


def head_target(name: str) -> str:
    """The target of the variance head ``name`` (``head_name``'s first part).

    Args:
        name: a head's name (``head_name``).

    Returns:
        Its target, e.g. "deviation" for "deviation:gamma".
    """
    return name.split(":")[0]


def head_loss(name: str) -> str:
    """The loss of the variance head ``name`` (``head_name``'s second part, else "mse").

    Args:
        name: a head's name (``head_name``).

    Returns:
        Its loss, e.g. "gamma" for "deviation:gamma" and "mse" for "deviation".
    """
    return name.split(":")[1] if ":" in name else "mse"


def lambda_return_advantages(
    reward_t: np.ndarray,
    discount_t: np.ndarray,
    cut_t: np.ndarray,
    v_t: np.ndarray,
    v_next: np.ndarray,
    lambda_: float,
) -> np.ndarray:
    """The lambda-return of ``reward_t`` with ``discount_t``, bootstrapped from a head with
    values ``v_t`` at s_t and ``v_next`` at s_{t+1}, minus v_t, in GAE form:

        A_t = GAE(reward_t + discount_t v_next - v_t; discount, lambda).

    Args:
        reward_t: the rewards of the return, shape (T, ...).
        discount_t: per-step discount (0 after termination), shape (T, ...).
        cut_t: 1 where the trajectory segment ends at step t (terminated or truncated), shape
            (T, ...).
        v_t: the head's values at s_t, shape (T, ...).
        v_next: the head's values at s_{t+1}, shape (T, ...).
        lambda_: the lambda of the lambda-return, in [0, 1].

    Returns:
        A_t, shape (T, ...); A_t + v_t is the lambda-return.

    Raises:
        ValueError: where the arrays' shapes differ (``gae``).
    """
    return gae(td_errors(reward_t, discount_t, v_t, v_next), discount_t, lambda_, cut_t)


def td_variance_advantages(
    delta_t: np.ndarray,
    live_t: np.ndarray,
    cut_t: np.ndarray,
    sigma_t: np.ndarray,
    sigma_next: np.ndarray,
    gamma: float,
    lambda_: float,
) -> np.ndarray:
    """The paper's target (Theorem 1): reward delta_t^2, discount gamma^2,

        delta_bar_t = delta_t^2 + gamma^2 live_t sigma_next - sigma_t,
        A_sigma = GAE(delta_bar; gamma^2, lambda).

    Fixed point: sigma(s) = E[sum_k gamma^2k delta_{t+k}^2 | s_t = s] whatever lambda; with
    Q = Q* + eps every future state's error enters squared, (gamma eps_{k+1} - eps_k)^2.

    Args:
        delta_t: TD errors of the mean critic, shape (T, ...).
        live_t: 1 - terminated_t, shape (T, ...).
        cut_t: 1 where the trajectory segment ends at step t (terminated or truncated), shape
            (T, ...).
        sigma_t: the variance head's values at s_t, shape (T, ...).
        sigma_next: its values at s_{t+1} (``next_values``: the sampled next option's inside a
            segment, the arrival moment sigma_U at its end), shape (T, ...).
        gamma: the discount gamma.
        lambda_: the GAE lambda, in [0, 1].

    Returns:
        A_sigma, shape (T, ...); A_sigma + sigma_t is the variance target R_sigma_t.

    Raises:
        ValueError: where the arrays' shapes differ (``gae``).
    """
    discount = gamma**2 * live_t
    return lambda_return_advantages(
        variance_rewards(delta_t), discount, cut_t, sigma_t, sigma_next, lambda_
    )


def deviation_variance_advantages(
    delta_t: np.ndarray,
    live_t: np.ndarray,
    cut_t: np.ndarray,
    sigma_t: np.ndarray,
    sigma_next: np.ndarray,
    gamma: float,
    lambda_: float,
) -> np.ndarray:
    """The squared deviation of the lambda-return from Q, with the variance bootstrapped where
    the lambda-return bootstraps:

        R_sigma_t = sum_n (1 - lambda) lambda^(n-1) [(G^(n)_t - Q(s_t))^2 + gamma^2n sigma(s_{t+n})]

    (G^(n): the n-step return bootstrapped from Q; at a segment's end all remaining weight on
    its n). Each term is an unbiased target when Q and sigma are exact (law of total variance).
    As a recursion, with D = GAE(delta; gamma, lambda) = G^lambda - Q:

        reward_t = delta_t^2 + 2 gamma lambda live_t (1 - cut_t) delta_t D_{t+1}
        A_sigma  = GAE(reward + gamma^2 live sigma_next - sigma; gamma^2, lambda)

    The paper's delta_t^2 is the lambda = 0 case; the cross term 2 gamma lambda delta_t D_{t+1},
    zero in expectation for exact Q (the paper's Lemma 1), makes the errors of Q telescope:
    at lambda = 1 the target is (G_t - Q(s_t))^2 and Q = Q* + eps biases it by eps(s_t)^2 only.

    Args:
        delta_t: TD errors of the mean critic, shape (T, ...).
        live_t: 1 - terminated_t, shape (T, ...).
        cut_t: 1 where the trajectory segment ends at step t (terminated or truncated), shape
            (T, ...).
        sigma_t: the variance head's values at s_t, shape (T, ...).
        sigma_next: its values at s_{t+1} (``next_values``: the sampled next option's inside a
            segment, the arrival moment sigma_U at its end), shape (T, ...).
        gamma: the discount gamma.
        lambda_: the lambda of the lambda-return (of D and of the GAE), in [0, 1].

    Returns:
        A_sigma, shape (T, ...); A_sigma + sigma_t is the variance target R_sigma_t.

    Raises:
        ValueError: where the arrays' shapes differ (``gae``).
    """
    cont = 1.0 - cut_t
    cont[-1] = 0.0
    d = gae(delta_t, gamma * live_t, lambda_, cut_t)
    d_next = np.zeros_like(d)
    d_next[:-1] = d[1:]
    reward = delta_t * delta_t + 2.0 * gamma * lambda_ * live_t * cont * delta_t * d_next
    discount = gamma**2 * live_t
    return lambda_return_advantages(reward, discount, cut_t, sigma_t, sigma_next, lambda_)


def dve_variance_advantages(
    delta_t: np.ndarray,
    live_t: np.ndarray,
    cut_t: np.ndarray,
    sigma_t: np.ndarray,
    sigma_next: np.ndarray,
    gamma: float,
    lambda_: float,
) -> np.ndarray:
    """The direct variance estimator of the lambda-return (Sherstan et al., 2018): reward
    delta_t^2, discount (gamma lambda)^2, learned by TD(lambda):

        A_sigma = GAE(delta^2 + (gamma lambda)^2 live sigma_next - sigma; (gamma lambda)^2, lambda).

    Fixed point: Var[G^lambda_t | s_t] for exact Q (the variance of the lambda-return the mean
    critic regresses on, not of the return: lower than Var[G] where rewards are noisy); with
    Q = Q* + eps the errors compound as in ``td_variance_advantages`` but over a horizon of
    1 / (1 - gamma^2 lambda^2) steps instead of 1 / (1 - gamma^2).

    Args:
        delta_t: TD errors of the mean critic, shape (T, ...).
        live_t: 1 - terminated_t, shape (T, ...).
        cut_t: 1 where the trajectory segment ends at step t (terminated or truncated), shape
            (T, ...).
        sigma_t: the variance head's values at s_t, shape (T, ...).
        sigma_next: its values at s_{t+1} (``next_values``: the sampled next option's inside a
            segment, the arrival moment sigma_U at its end), shape (T, ...).
        gamma: the discount gamma.
        lambda_: the lambda of the lambda-return (in the discount and of the GAE), in [0, 1].

    Returns:
        A_sigma, shape (T, ...); A_sigma + sigma_t is the variance target R_sigma_t.

    Raises:
        ValueError: where the arrays' shapes differ (``gae``).
    """
    discount = (gamma * lambda_) ** 2 * live_t
    return lambda_return_advantages(
        variance_rewards(delta_t), discount, cut_t, sigma_t, sigma_next, lambda_
    )


def second_moment_advantages(
    reward_t: np.ndarray,
    live_t: np.ndarray,
    cut_t: np.ndarray,
    q_next: np.ndarray,
    m_t: np.ndarray,
    m_next: np.ndarray,
    gamma: float,
    lambda_: float,
) -> np.ndarray:
    """The second moment M(s) = E[G^2 | s] by TD (Tamar, Di Castro and Mannor, 2016):

        M(s) = E[r^2 + 2 gamma r Q(s') + gamma^2 M(s')],
        A_M  = GAE(r^2 + 2 gamma live r Q_next + gamma^2 live M_next - M; gamma^2, lambda),

    and the variance M - Q^2 (indirect). Its error is M's error plus 2 Q eps: relative errors of
    M are multiplied by Q^2 / Var[G], large where the return's spread is small against its mean.

    Args:
        reward_t: the rewards r_t (after deliberation costs), shape (T, ...).
        live_t: 1 - terminated_t, shape (T, ...).
        cut_t: 1 where the trajectory segment ends at step t (terminated or truncated), shape
            (T, ...).
        q_next: the mean critic's Q at s_{t+1} (``next_values``), shape (T, ...).
        m_t: the second-moment head's values M at s_t, shape (T, ...).
        m_next: its values M at s_{t+1} (``next_values``), shape (T, ...).
        gamma: the discount gamma.
        lambda_: the GAE lambda, in [0, 1].

    Returns:
        A_M, shape (T, ...); A_M + m_t is the target of M.

    Raises:
        ValueError: where the arrays' shapes differ (``gae``).
    """
    discount = gamma**2 * live_t
    reward = reward_t * reward_t + 2.0 * gamma * live_t * reward_t * q_next
    return lambda_return_advantages(reward, discount, cut_t, m_t, m_next, lambda_)


VARIANCE_ADVANTAGES = {
    "td": td_variance_advantages,
    "deviation": deviation_variance_advantages,
    "dve": dve_variance_advantages,
}


def next_values(x_t: np.ndarray, x_end: np.ndarray, cut_t: np.ndarray) -> np.ndarray:
    """x at s_{t+1} with the sampled next option inside a segment (row t + 1), ``x_end`` (the
    arrival value) where the segment ends at t (cut, or the rollout's last row).

    Args:
        x_t: a head's values at s_t with the sampled option w_t, shape (T, ...).
        x_end: its arrival values at s_{t+1} with w_t, shape (T, ...).
        cut_t: 1 where the trajectory segment ends at step t (terminated or truncated), shape
            (T, ...).

    Returns:
        x at s_{t+1}, shape (T, ...): ``x_t[t + 1]`` inside a segment, ``x_end[t]`` where it
        ends.
    """
    inside = np.zeros(x_t.shape, dtype=bool)
    inside[:-1] = cut_t[:-1] == 0
    return np.where(inside, np.roll(x_t, -1, axis=0), x_end)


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
    variance_target: str = "td",
    variance_lambda: float = 1.0,
    side: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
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
        A_Q = GAE(delta; gamma, lambda)
        A_sigma = the variance target's advantage (``VARIANCE_ADVANTAGES``; "td", the paper's:
                  GAE(delta^2 + gamma^2 (1 - term_t) sigma_next - sigma_t; gamma^2, lambda);
                  "deviation" with lambda = ``variance_lambda``; "dve" with lambda)
        adv_t        = A_Q - psi A_sigma                                   (intra-option policy)
        adv_option_t = [A_Q + q - v] - psi [A_sigma + sigma + (q - v)^2 - sigma_v]  (choice)
        ret_q = A_Q + q,  ret_sigma = A_sigma + sigma                       (critic targets)

    Every target has E[A_sigma + sigma | s_t, w_t, a_t] = E[(G_t - Q(s_t, w_t))^2 | ...] for
    exact critics ("dve": of the lambda-return), so the option and termination advantages,
    built from sigma by the law of total variance, fit each of them.

    ``side`` maps other targets' names to their heads' (values at s_t, arrival values at
    s_{t+1}) (for "moment": M = E[G^2] and its arrival value); their targets are returned as
    ``ret_side_<name>`` and act on nothing else. ``ret_dev1`` is the lambda = 1 "deviation"
    target of the main head, (G_t - Q)^2 to the segment's end plus the bootstrapped variance:
    a cheap check of sigma's scale (``sigma`` should match its mean).

    Args:
        r_t: rewards, shape (T, N) (N parallel environments).
        terminated_t: 1 where the episode terminated at step t, shape (T, N).
        cut_t: 1 where the segment ends at step t (terminated, truncated), shape (T, N).
        switch_t: 1 where w_t was drawn because the previous option terminated at s_t,
            shape (T, N).
        q_t: Q(s_t, w_t), shape (T, N).
        sigma_t: sigma(s_t, w_t), shape (T, N).
        v_t: V(s_t), shape (T, N).
        sigma_v_t: sigma_V(s_t), shape (T, N).
        u_next: the arrival mean U at s_{t+1} with w_t, shape (T, N).
        sigma_u_next: the arrival variance sigma_U at s_{t+1} with w_t, shape (T, N).
        gamma: the discount gamma.
        lambda_: the GAE lambda of A_Q (and of the "td" and "dve" targets), in [0, 1].
        psi: the variance penalty psi.
        xi: the deliberation cost xi of a switch.
        variance_target: the main head's target, a key of ``VARIANCE_ADVANTAGES``.
        variance_lambda: the lambda of the "deviation" target (main or side head).
        side: the side heads, name (``head_name``: "td", "deviation", "dve" or "moment", with
            ":loss" for another loss than "mse") -> (values at s_t, arrival values at s_{t+1}),
            each of shape (T, N); None for none.

    Returns:
        Arrays of shape (T, N) under the keys ``"a_q"`` (A_Q), ``"a_sigma"`` (A_sigma),
        ``"adv"``, ``"adv_option"``, ``"ret_q"``, ``"ret_sigma"``, ``"delta"`` (the TD errors,
        switch costs included), ``"ret_dev1"`` and one ``"ret_side_<name>"`` per side head.

    Raises:
        KeyError: where ``variance_target`` or a side head's name is not a known target.
        ValueError: where the arrays' shapes differ (``gae``).
    """
    live = 1.0 - terminated_t
    q_next = next_values(q_t, u_next, cut_t)
    sigma_next = next_values(sigma_t, sigma_u_next, cut_t)
    reward = r_t - xi * next_values(switch_t, np.zeros_like(r_t), cut_t)
    delta = td_errors(reward, gamma * live, q_t, q_next)
    a_q = gae(delta, gamma * live, lambda_, cut_t)
    target_lambda = variance_lambda if variance_target == "deviation" else lambda_
    a_sigma = VARIANCE_ADVANTAGES[variance_target](
        delta, live, cut_t, sigma_t, sigma_next, gamma, target_lambda
    )
    out = {
        "a_q": a_q,
        "a_sigma": a_sigma,
        "adv": a_q - psi * a_sigma,
        "adv_option": (a_q + q_t - v_t) - psi * (a_sigma + sigma_t + (q_t - v_t) ** 2 - sigma_v_t),
        "ret_q": a_q + q_t,
        "ret_sigma": a_sigma + sigma_t,
        "delta": delta,
        "ret_dev1": deviation_variance_advantages(
            delta, live, cut_t, sigma_t, sigma_next, gamma, 1.0
        )
        + sigma_t,
    }
    for name, (x_t, x_end) in (side or {}).items():
        x_next = next_values(x_t, x_end, cut_t)
        target = head_target(name)
        if target == "moment":
            a_x = second_moment_advantages(reward, live, cut_t, q_next, x_t, x_next, gamma, lambda_)
        else:
            lam = variance_lambda if target == "deviation" else lambda_
            a_x = VARIANCE_ADVANTAGES[target](delta, live, cut_t, x_t, x_next, gamma, lam)
        out[f"ret_side_{name}"] = a_x + x_t
    return out


def sample_moments(returns: np.ndarray) -> tuple[np.ndarray, ...]:
    """Mean, unbiased variance and their standard errors along the last axis; samples all
    equal have variance exactly 0 (subtracting their rounded mean would leave ~1e-32).

    Args:
        returns: samples on the last axis, shape (..., n) with n >= 2.

    Returns:
        ``(mean, var, se_mean, se_var)``, each of shape (...).
    """
    n = returns.shape[-1]
    mean = returns.mean(axis=-1)
    centred = np.where(np.ptp(returns, axis=-1, keepdims=True) == 0, 0.0, returns - mean[..., None])
    var = (centred**2).sum(axis=-1) / (n - 1)
    m4 = (centred**4).mean(axis=-1)
    se_var = np.sqrt(np.maximum(m4 - var**2 * (n - 3) / (n - 1), 0.0) / n)
    return mean, var, np.sqrt(var / n), se_var
