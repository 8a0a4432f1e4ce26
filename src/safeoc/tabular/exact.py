"""Exact mean and variance of return on the state-option space, by linear solves.

The augmented chain of the paper's Eq. (1) on z = (s, w), for fixed policies pi, beta, mu:

    O(w' | s', w)  = (1 - beta(s',w)) 1[w'=w] + beta(s',w) mu(w'|s')        option at arrival
    M(z' | z)      = sum_a pi(a|z) P(s'|s,a) [s' not terminal] O(w'|s',w)

With r(s,a) = E[R | s,a] and U(s',w) = sum_w' O(w'|s',w) Q(s',w') (value on arrival, before the
termination decision):

    Q(s,w)   = sum_a pi(a|s,w) r(s,a) + gamma sum_z' M(z'|z) Q(z')        (I - gamma M) Q = r_pi
    Q(s,w,a) = r(s,a) + gamma sum_s' P(s'|s,a) U(s',w)

The second moment of the return, using that the reward noise is independent of the future
given (s, a, s'):

    S2(s,w,a) = sum_s' P(s'|s,a) [E[R^2|s,a,s'] + 2 gamma E[R|s,a,s'] U(s',w) + gamma^2 U2(s',w)]
    S2(s,w)   = sum_a pi(a|s,w) S2(s,w,a),  U2(s',w) = sum_w' O(w'|s',w) S2(s',w')

so (I - gamma^2 M) S2 = b is a second solve, and the variances are
sigma(z,a) = S2(z,a) - Q(z,a)^2 and sigma(z) = S2(z) - Q(z)^2 (the variance of return from z;
it equals sum_a pi(a|z) sigma(z,a) + Var_a Q(z,a), not the sum alone). From a start state s with
the first option drawn from mu(.|s): mean V(s) = sum_w mu(w|s) Q(s,w) and variance
sum_w mu(w|s) [sigma(s,w) + Q(s,w)^2] - V(s)^2 (law of total variance over the first option).
Every array may carry leading batch axes (trials).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from safeoc.envs.model import TabularModel


def softmax(x: np.ndarray, temperature: float, axis: int = -1) -> np.ndarray:
    """softmax(x / T) along ``axis``.

    Args:
        x: logits, any shape (e.g. theta (..., S, W, A) or kappa (..., S, W)).
        temperature: the temperature T > 0.
        axis: the axis the probabilities sum over.

    Returns:
        Probabilities of the shape of ``x``.
    """
    z = np.exp((x - x.max(axis=axis, keepdims=True)) / temperature)
    return z / z.sum(axis=axis, keepdims=True)


@dataclass(frozen=True)
class OptionPolicy:
    """Probabilities of a tabular option policy: pi (...,S,W,A), beta (...,S,W), mu (...,S,W).

    Attributes:
        pi: the intra-option policies pi(a | s, w), shape (..., S, W, A).
        beta: the terminations beta(s, w), shape (..., S, W).
        mu: the policy over options mu(w | s), shape (..., S, W).
    """

    pi: np.ndarray
    beta: np.ndarray
    mu: np.ndarray

    @classmethod
    def from_tables(
        cls, theta: np.ndarray, nu: np.ndarray, kappa: np.ndarray, temperature: float
    ) -> OptionPolicy:
        """pi = softmax(theta / T), beta = sigmoid(nu), mu = softmax(kappa / T).

        Args:
            theta: intra-option policy logits, shape (..., S, W, A).
            nu: termination logits, shape (..., S, W).
            kappa: policy-over-options logits, shape (..., S, W).
            temperature: the temperature T of pi and mu.

        Returns:
            The policy, with the tables' leading axes.
        """
        return cls(
            pi=softmax(theta, temperature),
            beta=0.5 * (1.0 + np.tanh(0.5 * nu)),
            mu=softmax(kappa, temperature),
        )

    def option_transition(self) -> np.ndarray:
        """O[..., s', w, w'] = (1 - beta(s',w)) 1[w'=w] + beta(s',w) mu(w'|s').

        Returns:
            O, the option in control on arrival at s' given the running option, shape
            (..., S, W, W).
        """
        n_w = self.beta.shape[-1]
        stay = (1.0 - self.beta)[..., None] * np.eye(n_w)
        return stay + self.beta[..., None] * self.mu[..., None, :]


@dataclass(frozen=True)
class ExactValues:
    """Exact values of a policy; shapes (..., S, W, A), (..., S, W) or (..., S).

    ``sigma_*`` are variances of the discounted return; ``start_mean``/``start_var`` are from a
    start state with the first option drawn from mu. Terminal states have zero everywhere.

    Attributes:
        Q_swa: Q(s, w, a), shape (..., S, W, A).
        Q_sw: Q(s, w) = sum_a pi(a|s,w) Q(s, w, a), shape (..., S, W).
        V: V(s) = sum_w mu(w|s) Q(s, w), shape (..., S).
        sigma_swa: sigma(s, w, a), the variance of return after (s, w, a), shape (..., S, W, A).
        sigma_sw: sigma(s, w), the variance of return from (s, w), shape (..., S, W).
        start_mean: the mean of return from start state s (equal to V), shape (..., S).
        start_var: the variance of return from start state s, shape (..., S).
        U: U(s', w) = sum_w' O(w'|s',w) Q(s', w'), the value on arrival, shape (..., S, W).
    """

    Q_swa: np.ndarray
    Q_sw: np.ndarray
    V: np.ndarray
    sigma_swa: np.ndarray
    sigma_sw: np.ndarray
    start_mean: np.ndarray
    start_var: np.ndarray
    U: np.ndarray


def nonterminal_P(model: TabularModel) -> np.ndarray:
    """P(s'|s,a) with terminal s' removed and terminal s rows zeroed (no return after the end).

    Args:
        model: the exact model (``P`` and ``terminal``).

    Returns:
        P_nt, a new array of shape (S, A, S).
    """
    P = model.P * (~model.terminal)[None, None, :]
    P[model.terminal] = 0.0
    return P


def chain_matrix(policy: OptionPolicy, P_nt: np.ndarray) -> np.ndarray:
    """M[..., s, w, s', w'] = sum_a pi(a|s,w) P_nt(s'|s,a) O(w'|s',w).

    Args:
        policy: the option policy, optionally with leading batch axes.
        P_nt: the non-terminal transitions (``nonterminal_P``), shape (S, A, S).

    Returns:
        M, shape (..., S, W, S, W).
    """
    O = policy.option_transition()
    return np.einsum("...swa,sat,...twv->...swtv", policy.pi, P_nt, O)


def solve_on_chain(M: np.ndarray, discount: float, rhs: np.ndarray) -> np.ndarray:
    """Solve (I - discount M) x = rhs on the flattened state-option space; x shape (..., S, W).

    Args:
        M: the chain matrix (``chain_matrix``), shape (..., S, W, S, W).
        discount: the discount of the solve (gamma, or gamma^2 for second moments).
        rhs: the right-hand side, shape (..., S, W).

    Returns:
        x, shape (..., S, W).

    Raises:
        numpy.linalg.LinAlgError: where I - discount M is singular.
    """
    n_s, n_w = rhs.shape[-2:]
    n = n_s * n_w
    A = np.eye(n) - discount * M.reshape(*M.shape[:-4], n, n)
    return np.linalg.solve(A, rhs.reshape(*rhs.shape[:-2], n, 1))[..., 0].reshape(rhs.shape)


def occupancy(policy: OptionPolicy, model: TabularModel, discount: float) -> np.ndarray:
    """rho(s,w) = sum_t discount^t Pr(Z_t = (s,w)) from d(s,w) = start(s) mu(w|s) (unbatched).

    With ``discount=1`` this is the expected number of visits per episode.

    Args:
        policy: one option policy, without batch axes (pi (S, W, A), beta and mu (S, W)).
        model: the exact model (start distribution and transitions).
        discount: the discount of the occupancy, in [0, 1] (1 needs episodes that end).

    Returns:
        rho, shape (S, W).
    """
    M = chain_matrix(policy, nonterminal_P(model))
    n_s, n_w = policy.beta.shape
    d = (model.start[:, None] * policy.mu).reshape(-1)
    A = np.eye(n_s * n_w) - discount * M.reshape(n_s * n_w, n_s * n_w)
    return np.linalg.solve(A.T, d).reshape(n_s, n_w)


def episode_visits(
    policy: OptionPolicy, model: TabularModel, horizon: int | None
) -> tuple[np.ndarray, float]:
    """The expected arrivals per episode in each state, sum_{t=1}^{T} Pr(S_t = s) with the
    episode still running at t (terminal states hold none), and the expected number of steps of
    an episode, sum_{t=0}^{T-1} Pr(the episode runs at t), for episodes cut after ``horizon``
    = T steps (a time limit), from d(s, w) = start(s) mu(w|s) (unbatched). With ``horizon``
    None the episodes are not cut: the undiscounted occupancy (``occupancy`` at discount 1),
    which needs a policy that ends its episodes.

    Args:
        policy: one option policy, without batch axes.
        model: the exact model (start distribution and transitions).
        horizon: the most steps of an episode, or None.

    Returns:
        (arrivals, shape (S,); steps, a float).
    """
    n_s, n_w = policy.beta.shape
    d = (model.start[:, None] * policy.mu).reshape(-1)
    if horizon is None:
        visits = occupancy(policy, model, 1.0)
        return visits.sum(axis=1) - d.reshape(n_s, n_w).sum(axis=1), float(visits.sum())
    M = chain_matrix(policy, nonterminal_P(model)).reshape(n_s * n_w, n_s * n_w)
    arrivals, steps = np.zeros(n_s * n_w), 0.0
    for _ in range(horizon):
        steps += d.sum()
        d = d @ M
        arrivals += d
    return arrivals.reshape(n_s, n_w).sum(axis=1), float(steps)


def evaluate(policy: OptionPolicy, model: TabularModel, gamma: float) -> ExactValues:
    """Exact Q, V, sigma and the per-start-state mean and variance of the return (see module).

    Args:
        policy: the option policy, optionally with leading batch axes (trials).
        model: the exact model (transitions, reward mean and variance, terminal states).
        gamma: the discount gamma, in [0, 1).

    Returns:
        The exact values, with the policy's leading axes.

    Raises:
        ValueError: where ``gamma`` is not in [0, 1).
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"exact evaluation needs gamma in [0, 1), got {gamma!r}")
    P_nt = nonterminal_P(model)
    live = (~model.terminal).astype(float)
    r_sa = model.expected_reward() * live[:, None]
    r2_sa = np.einsum("sat,sat->sa", model.P, model.reward_mean**2 + model.reward_var)
    r2_sa *= live[:, None]
    m_sat = model.reward_mean * P_nt  # E[R|s,a,s'] P_nt(s'|s,a)

    M = chain_matrix(policy, P_nt)
    O = policy.option_transition()
    Q_sw = solve_on_chain(M, gamma, np.einsum("...swa,sa->...sw", policy.pi, r_sa))
    U = np.einsum("...twv,...tv->...tw", O, Q_sw)
    Q_swa = r_sa[..., :, None, :] + gamma * np.einsum("sat,...tw->...swa", P_nt, U)

    cross = 2.0 * gamma * np.einsum("sat,...tw->...swa", m_sat, U)
    b_swa = r2_sa[..., :, None, :] + cross
    S2_sw = solve_on_chain(M, gamma**2, np.einsum("...swa,...swa->...sw", policy.pi, b_swa))
    U2 = np.einsum("...twv,...tv->...tw", O, S2_sw)
    S2_swa = b_swa + gamma**2 * np.einsum("sat,...tw->...swa", P_nt, U2)

    V = np.einsum("...sw,...sw->...s", policy.mu, Q_sw)
    start_second = np.einsum("...sw,...sw->...s", policy.mu, S2_sw)
    return ExactValues(
        Q_swa=Q_swa,
        Q_sw=Q_sw,
        V=V,
        sigma_swa=np.maximum(S2_swa - Q_swa**2, 0.0),
        sigma_sw=np.maximum(S2_sw - Q_sw**2, 0.0),
        start_mean=V,
        start_var=np.maximum(start_second - V**2, 0.0),
        U=U,
    )


# -- the variance Bellman equation of Theorem 1 under three forms of the TD error -------------

DeltaForm = Literal["sampled", "lemma1", "algorithm1"]
DELTA_FORMS: tuple[DeltaForm, ...] = ("sampled", "lemma1", "algorithm1")


def variance_fixed_point(
    policy: OptionPolicy, model: TabularModel, gamma: float, form: DeltaForm
) -> np.ndarray:
    """sigma(z,a) solving sigma(z,a) = E[delta^2 + gamma^2 sigma(Z',A') | z, a], shape (...,S,W,A).

    The forms of delta (Q is the exact one):

    - ``"sampled"``: delta = R + gamma Q(Z',A') - Q(z,a), the sampled next state-option-action.
    - ``"lemma1"``: delta = R + gamma E[Q(Z',A') | z,a] - Q(z,a) = R - r(s,a), the form Lemma 1
      treats as a function of (z, a) only.
    - ``"algorithm1"``: delta = R + gamma U(S',W) - Q(z,a), Algorithm 1's TD error with the
      on-policy bootstrap. Its sigma bootstrap (1-beta) sigma(S',W) + beta sum_w' mu sigma(S',w')
      with sigma(s,w) = sum_a pi sigma(s,w,a) equals E[sigma(Z',A') | S', W], so this is the
      fixed point of the learner's sigma for a fixed policy with ``bootstrap="expected"``.

    One linear solve on the (s, w, a) space.

    Args:
        policy: the option policy, optionally with leading batch axes (trials).
        model: the exact model.
        gamma: the discount gamma, in [0, 1).
        form: the form of delta: ``"sampled"``, ``"lemma1"`` or ``"algorithm1"``.

    Returns:
        sigma(z, a), shape (..., S, W, A).

    Raises:
        ValueError: where ``form`` is not one of ``DELTA_FORMS`` or ``gamma`` is not in [0, 1).
    """
    if form not in DELTA_FORMS:
        raise ValueError(f"form must be one of {DELTA_FORMS}, got {form!r}")
    exact = evaluate(policy, model, gamma)
    live = (~model.terminal).astype(float)
    O = policy.option_transition()
    m = model.reward_mean[:, None, :, :]  # indexed [s, 1, a, s']
    v = model.reward_var[:, None, :, :]
    c = exact.Q_swa[..., None]  # Q(z, a), indexed [..., s, w, a, 1]
    if form == "sampled":
        # Given (s', w): Q(Z',A') has moments q1, q2 under (W', A') ~ O pi (zero if s' terminal).
        q1 = np.einsum("...twv,...tvb,...tvb->...tw", O, policy.pi, exact.Q_swa) * live[:, None]
        q2 = np.einsum("...twv,...tvb,...tvb->...tw", O, policy.pi, exact.Q_swa**2)
        q2 = q2 * live[:, None]
        term = v + (m - c) ** 2 + 2.0 * gamma * (m - c) * arrival(q1) + gamma**2 * arrival(q2)
    elif form == "lemma1":
        r_sa = model.expected_reward()[:, None, :, None]
        term = v + (m - r_sa) ** 2 + 0.0 * c
    else:
        term = v + (m - c + gamma * arrival(exact.U * live[:, None])) ** 2
    e_delta2 = np.einsum("sat,...swat->...swa", model.P, term) * live[:, None, None]
    K = np.einsum("sat,...twv,...tvb->...swatvb", nonterminal_P(model), O, policy.pi)
    n_s, n_w, n_a = e_delta2.shape[-3:]
    n = n_s * n_w * n_a
    A = np.eye(n) - gamma**2 * K.reshape(*K.shape[:-6], n, n)
    rhs = e_delta2.reshape(*e_delta2.shape[:-3], n, 1)
    return np.linalg.solve(A, rhs)[..., 0].reshape(e_delta2.shape)


def arrival(x: np.ndarray) -> np.ndarray:
    """An arrival table x[..., s', w] laid out as [..., 1, w, 1, s'] (broadcasts on s,w,a,s').

    Args:
        x: a table over arrivals (s', w), shape (..., S, W).

    Returns:
        A view of shape (..., 1, W, 1, S).
    """
    return np.swapaxes(x, -1, -2)[..., None, :, None, :]
