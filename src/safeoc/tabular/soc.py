"""Tabular Safe Option-Critic: the paper's Algorithm 1, readable top to bottom.

Parametrisation (also the checkpoint format), with temperature T:

    pi(a | s, w)  = softmax_a(theta[s, w, :] / T)      intra-option policies
    beta(s, w)    = sigmoid(nu[s, w])                  terminations
    mu(w | s)     = softmax_w(kappa[s, :] / T)         policy over options

Critics are tables Q[s, w, a] (mean of return) and sigma[s, w, a] (variance of return), with
Q(s, w) = sum_a pi(a|s,w) Q(s, w, a) and sigma(s, w) likewise. One step of Algorithm 1 from
Z = (S, W) with action A, reward R and next state S':

    U_Q     = (1 - beta(S',W)) Q(S',W)     + beta(S',W) max_w' Q(S',w')        (0 if S' terminal)
    U_sigma = (1 - beta(S',W)) sigma(S',W) + beta(S',W) min_w' sigma(S',w')    (0 if S' terminal)
    delta     = R + gamma U_Q - Q(S,W,A)
    delta_bar = delta^2 + gamma^2 U_sigma - sigma(S,W,A)
    Q(S,W,A)     += alpha_q delta
    sigma(S,W,A) += alpha_sigma delta_bar
    theta[S,W]   += alpha_theta grad log pi(A|S,W) (Q(S,W,A) - psi[S,W] sigma(S,W,A))     Thm 2
    nu[S',W]     -= alpha_nu grad beta(S',W) (A_Q(S',W) - psi[S',W] A_sigma(S',W))        Thm 3
    kappa[S]     += alpha_kappa grad log mu(W|S) (Q(S,W) - psi[S,W] sigma(S,W))           Thm 4,
                    only when W was chosen at S because the previous option terminated there

with A_Q(s,w) = Q(s,w) - sum_w' mu(w'|s) Q(s,w') and A_sigma likewise. With
``bootstrap="expected"`` the max/min over w' become expectations under mu(.|S'). psi = 0 is the
option-critic baseline. Every quantity is read from the tables as they stand when its line of
Algorithm 1 runs (critics first, then theta, nu, kappa), exactly as the compiled engine does.

Random numbers: one ``numpy.random.Generator`` per trial; every draw is ``rng.random()``
(categorical by inverse CDF, Bernoulli by comparison) or ``rng.standard_normal()`` (reward
noise), in the order: start state, first option; then per step action, next state, reward
outcome (only where (s, a, s') has several), reward noise (only where the model declares Normal
noise of positive variance), termination, new option. The engine draws the same
numbers in the same order, so both give the same tables from the same seed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np

from safeoc.checks import check_bool, check_choice, check_int, check_number
from safeoc.envs.model import TabularModel

Bootstrap = Literal["greedy", "expected"]
SigmaTarget = Literal["paper", "total"]
Gradient = Literal["paper", "true"]

DEFAULT_TEMPERATURE = 0.5


@dataclass(frozen=True)
class SOCConfig:
    """Hyperparameters of Algorithm 1. Step sizes, gamma, psi and options follow the paper.

    Each field's docstring: its first line is its command-line help, the rest the detail.

    Raises:
        ValueError: where a field is out of range or of the wrong type, or the settings do not
            fit together (``sigma_target="total"`` needs ``bootstrap="expected"``,
            ``gradient="true"`` needs ``sigma_target="total"``).
    """

    n_options: int = 4
    """Number of options (paper: 4)."""
    gamma: float = 0.99
    """Discount (paper: 0.99)."""
    temperature: float = DEFAULT_TEMPERATURE
    """Softmax temperature T of pi and mu (paper: not given; docs/algorithm.md)."""
    alpha_q: float = 0.15
    """Critic step size alpha_x in [0, 1] (paper: 0.15).

    A TD step ``Q += alpha (target - Q)`` above 1 moves past its target (and diverges from 2),
    so the critics' step sizes are bounded by 1."""
    alpha_sigma: float = 0.05
    """Variance step size alpha_y in [0, 1] (paper: 0.05)."""
    alpha_theta: float = 1e-3
    """Intra-option policy step size, any finite value >= 0 (paper: 1e-3).

    The actors' parameters are softmax and sigmoid logits, for which no step size bound
    holds (the paper gives none)."""
    alpha_nu: float = 5e-3
    """Termination step size, any finite value >= 0 (paper: 5e-3)."""
    alpha_kappa: float = 5e-4
    """Policy-over-options step size, any finite value >= 0 (paper: 5e-4)."""
    psi: float = 0.0
    """Variance penalty psi (paper: 0 for option-critic, 0.1 for Safe OC; < 0 risk-seeking).

    The learner also takes a table over (s, w) instead (``psi_table``)."""
    bootstrap: Bootstrap = "greedy"
    """Option bootstrap: greedy (max_w' Q, min_w' sigma) or expected (under mu).

    ``"greedy"`` is the paper's; ``"expected"`` is the on-policy expectation under mu."""
    q_init: float = 0.0
    """Initial value of every Q entry."""
    sigma_init: float = 0.0
    """Initial value of every sigma entry."""
    kappa_at_start: bool = False
    """Update kappa for the first option of an episode too.

    Algorithm 1 starts with ``terminated = false``, so by default it does not."""
    sigma_target: SigmaTarget = "paper"
    """Variance bootstrap: paper, or total (the law of total variance).

    ``"paper"`` bootstraps sigma with (1-beta) sigma(S',W) + beta [min or mean] sigma(S',w'),
    sigma(s,w) = sum_a pi sigma(s,w,a); ``"total"`` uses the variance of the return from arrival
    at (S', W) by the law of total variance, sum_{w',a'} O(w'|S',W) pi(a'|S',w')
    [sigma + Q^2] at (S',w',a') - U(S',W)^2, so that sigma learns the true variance (needs
    ``bootstrap="expected"``; docs/theory.md)."""
    gradient: Gradient = "paper"
    """Actor update: paper (Theorems 2-4) or true (needs sigma-target total).

    ``"true"`` is the likelihood-ratio gradient of J = E_d[Q - psi sigma] (docs/theory.md)."""

    def __post_init__(self) -> None:
        check_int("n_options", self.n_options, 1)
        check_number("gamma", self.gamma, 0.0, 1.0)
        check_number("temperature", self.temperature, 1e-6, 1e6)
        for name in ("alpha_q", "alpha_sigma"):  # a TD step above 1 overshoots its target
            check_number(name, getattr(self, name), 0.0, 1.0)
        for name in ("alpha_theta", "alpha_nu", "alpha_kappa"):  # softmax/sigmoid logits
            check_number(name, getattr(self, name), 0.0)
        check_number("psi", self.psi, -1e6, 1e6)
        check_number("q_init", self.q_init, -1e9, 1e9)
        check_number("sigma_init", self.sigma_init, 0.0, 1e12)
        check_bool("kappa_at_start", self.kappa_at_start)
        check_choice("bootstrap", self.bootstrap, ("greedy", "expected"))
        check_choice("sigma_target", self.sigma_target, ("paper", "total"))
        check_choice("gradient", self.gradient, ("paper", "true"))
        if self.sigma_target == "total" and self.bootstrap != "expected":
            raise ValueError("sigma_target='total' needs bootstrap='expected'")
        if self.gradient == "true" and self.sigma_target != "total":
            raise ValueError(
                "gradient='true' needs sigma_target='total' (and bootstrap='expected')"
            )

    def to_dict(self) -> dict[str, Any]:
        """The settings as a plain table (``dataclasses.asdict``).

        Returns:
            One key per field (``n_options``, ``gamma``, ...), mapped to its value.
        """
        return asdict(self)


@dataclass
class SOCTables:
    """The learned tables, with an optional leading trial axis.

    Shapes (single trial): theta (S,W,A), nu (S,W), kappa (S,W), Q (S,W,A), sigma (S,W,A).

    Attributes:
        theta: intra-option policy logits, pi(a|s,w) = softmax_a(theta[s, w, :] / T).
        nu: termination logits, beta(s, w) = sigmoid(nu[s, w]).
        kappa: policy-over-options logits, mu(w|s) = softmax_w(kappa[s, :] / T).
        Q: the mean-of-return critic Q(s, w, a).
        sigma: the variance-of-return critic sigma(s, w, a).
    """

    theta: np.ndarray
    nu: np.ndarray
    kappa: np.ndarray
    Q: np.ndarray
    sigma: np.ndarray

    NAMES = ("theta", "nu", "kappa", "Q", "sigma")

    @classmethod
    def initial(
        cls, n_states: int, n_actions: int, cfg: SOCConfig, trials: int | None = None
    ) -> SOCTables:
        """Zero policy parameters (uniform pi and mu, beta = 1/2); critics at their init values.

        Args:
            n_states: the number of states S.
            n_actions: the number of actions A.
            cfg: the settings (``n_options`` W, ``q_init``, ``sigma_init``).
            trials: the size of a leading trial axis; None for a single trial without one.

        Returns:
            New tables of the shapes of the class docstring, after the trial axis if any.
        """
        lead = () if trials is None else (trials,)
        sw, swa = (*lead, n_states, cfg.n_options), (*lead, n_states, cfg.n_options, n_actions)
        return cls(
            theta=np.zeros(swa),
            nu=np.zeros(sw),
            kappa=np.zeros(sw),
            Q=np.full(swa, float(cfg.q_init)),
            sigma=np.full(swa, float(cfg.sigma_init)),
        )

    def trial(self, i: int) -> SOCTables:
        """Views of trial ``i`` (updates through them change this object).

        Args:
            i: the trial's index on the leading axis.

        Returns:
            Tables of single-trial shapes whose arrays are views into this object's.
        """
        return SOCTables(*(getattr(self, name)[i] for name in self.NAMES))

    def arrays(self) -> dict[str, np.ndarray]:
        """The tables by name, in the order of ``NAMES``.

        Returns:
            ``"theta"``, ``"nu"``, ``"kappa"``, ``"Q"`` and ``"sigma"`` mapped to the arrays
            themselves (not copies).
        """
        return {name: getattr(self, name) for name in self.NAMES}


def psi_table(psi: float | np.ndarray, n_states: int, n_options: int) -> np.ndarray:
    """psi as a (S, W) table: a scalar is broadcast; a table must have that shape.

    Args:
        psi: the variance penalty psi, a scalar or an (S, W) table.
        n_states: the number of states S.
        n_options: the number of options W.

    Returns:
        A new float array of shape (S, W).

    Raises:
        ValueError: where ``psi`` does not broadcast to (S, W) or has an entry that is not
            finite.
    """
    table = np.broadcast_to(np.asarray(psi, dtype=float), (n_states, n_options)).copy()
    if not np.isfinite(table).all():
        raise ValueError("psi must be finite")
    return table


# -- the three policies ------------------------------------------------------------------------


def softmax(x: np.ndarray, temperature: float) -> np.ndarray:
    """softmax(x / T), shifted by the max for stability.

    Args:
        x: logits, shape (K,).
        temperature: the temperature T > 0.

    Returns:
        Probabilities of shape (K,), summing to 1.
    """
    z = np.exp((x - x.max()) / temperature)
    return z / z.sum()


def sigmoid(x: float) -> float:
    """1 / (1 + exp(-x)), in a form that never overflows.

    Args:
        x: a logit.

    Returns:
        sigmoid(x), in [0, 1].
    """
    if x >= 0.0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


def pi(theta: np.ndarray, s: int, w: int, temperature: float) -> np.ndarray:
    """pi(. | s, w) = softmax(theta[s, w, :] / T).

    Args:
        theta: intra-option policy logits, shape (S, W, A).
        s: the state.
        w: the option.
        temperature: the temperature T.

    Returns:
        pi(. | s, w), shape (A,).
    """
    return softmax(theta[s, w], temperature)


def beta(nu: np.ndarray, s: int, w: int) -> float:
    """beta(s, w) = sigmoid(nu[s, w]).

    Args:
        nu: termination logits, shape (S, W).
        s: the state.
        w: the option.

    Returns:
        beta(s, w), the probability that option w terminates in s.
    """
    return sigmoid(float(nu[s, w]))


def mu(kappa: np.ndarray, s: int, temperature: float) -> np.ndarray:
    """mu(. | s) = softmax(kappa[s, :] / T).

    Args:
        kappa: policy-over-options logits, shape (S, W).
        s: the state.
        temperature: the temperature T.

    Returns:
        mu(. | s), shape (W,).
    """
    return softmax(kappa[s], temperature)


def option_values(table: np.ndarray, theta: np.ndarray, s: int, temperature: float) -> np.ndarray:
    """X(s, w) = sum_a pi(a|s,w) X(s, w, a) for every w, for X = Q or sigma; shape (W,).

    Args:
        table: X(s, w, a), the table Q or sigma, shape (S, W, A).
        theta: intra-option policy logits, shape (S, W, A).
        s: the state.
        temperature: the temperature T of pi.

    Returns:
        X(s, .), shape (W,).
    """
    return np.array([pi(theta, s, w, temperature) @ table[s, w] for w in range(theta.shape[1])])


def option_second_moments(
    Q: np.ndarray, sigma: np.ndarray, theta: np.ndarray, s: int, temperature: float
) -> np.ndarray:
    """E[G^2 | s, w] = sum_a pi(a|s,w) (sigma(s,w,a) + Q(s,w,a)^2) for every w; shape (W,).

    Args:
        Q: the mean critic Q(s, w, a), shape (S, W, A).
        sigma: the variance critic sigma(s, w, a), shape (S, W, A).
        theta: intra-option policy logits, shape (S, W, A).
        s: the state.
        temperature: the temperature T of pi.

    Returns:
        E[G^2 | s, .], shape (W,).
    """
    return np.array(
        [pi(theta, s, w, temperature) @ (sigma[s, w] + Q[s, w] ** 2) for w in range(theta.shape[1])]
    )


def draw(probs: np.ndarray, u: float) -> int:
    """Inverse-CDF draw from a categorical distribution with a uniform ``u`` in [0, 1).

    Args:
        probs: the probabilities, shape (K,) (normalised by their sum).
        u: a uniform draw in [0, 1) (``rng.random()``).

    Returns:
        The drawn index, in [0, K).
    """
    return cdf_draw(np.cumsum(probs), u)


# -- one step of Algorithm 1 -------------------------------------------------------------------


def switch_values(
    q_next: np.ndarray, sigma_next: np.ndarray, mu_next: np.ndarray, bootstrap: Bootstrap
) -> tuple[float, float]:
    """Values after a termination at S': (max_w' Q, min_w' sigma) or their mu-expectations.

    Args:
        q_next: Q(S', .), shape (W,).
        sigma_next: sigma(S', .), shape (W,).
        mu_next: mu(. | S'), shape (W,) (read with ``"expected"`` only).
        bootstrap: ``"greedy"`` (max and min) or ``"expected"`` (expectations under mu).

    Returns:
        ``(q_switch, sigma_switch)``.
    """
    if bootstrap == "greedy":
        return float(q_next.max()), float(sigma_next.min())
    return float(mu_next @ q_next), float(mu_next @ sigma_next)


@dataclass
class EpisodeContext:
    """What the true-gradient updates need from the episode so far (time t of the transition).

    Attributes:
        t: index of the current transition.
        discount: gamma^t.
        reward_sum: C_t = sum_{k<t} gamma^k R_{k+1}.
        q0: Q(s0, w0) at the start of the episode.
        psi0: psi(s0, w0), the penalty of the start state-option.
    """

    t: int = 0
    discount: float = 1.0
    reward_sum: float = 0.0
    q0: float = 0.0
    psi0: float = 0.0

    def advance(self, r: float, gamma: float) -> None:
        """Move past one transition: reward_sum += gamma^t r, discount *= gamma, t += 1.

        Args:
            r: the transition's reward R_{t+1}.
            gamma: the discount gamma.
        """
        self.reward_sum += self.discount * r
        self.discount *= gamma
        self.t += 1


def critic_update(
    tables: SOCTables,
    cfg: SOCConfig,
    s: int,
    w: int,
    a: int,
    r: float,
    s_next: int,
    terminal: bool,
) -> float:
    """Update Q(S,W,A) with delta and sigma(S,W,A) with delta_bar; return delta.

    Args:
        tables: one trial's tables (single-trial shapes); Q and sigma are updated in place.
        cfg: the settings (temperature, gamma, alpha_q, alpha_sigma, bootstrap, sigma_target).
        s: the state S acted in.
        w: the running option W.
        a: the action A.
        r: the reward R.
        s_next: the next state S'.
        terminal: whether S' is terminal (then U_Q = U_sigma = 0).

    Returns:
        delta = R + gamma U_Q - Q(S,W,A), with Q before the update.
    """
    theta, nu, kappa, Q, sigma = tables.theta, tables.nu, tables.kappa, tables.Q, tables.sigma
    T, gamma = cfg.temperature, cfg.gamma
    u_q = u_sigma = 0.0
    if not terminal:
        b = beta(nu, s_next, w)
        q_next = option_values(Q, theta, s_next, T)
        sigma_next = option_values(sigma, theta, s_next, T)
        mu_next = mu(kappa, s_next, T)
        q_switch, sigma_switch = switch_values(q_next, sigma_next, mu_next, cfg.bootstrap)
        u_q = (1.0 - b) * q_next[w] + b * q_switch
        if cfg.sigma_target == "total":
            second = option_second_moments(Q, sigma, theta, s_next, T)
            u_sigma = (1.0 - b) * second[w] + b * (mu_next @ second) - u_q * u_q
        else:
            u_sigma = (1.0 - b) * sigma_next[w] + b * sigma_switch
    delta = r + gamma * u_q - Q[s, w, a]
    delta_bar = delta * delta + gamma * gamma * u_sigma - sigma[s, w, a]
    Q[s, w, a] += cfg.alpha_q * delta
    sigma[s, w, a] += cfg.alpha_sigma * delta_bar
    return float(delta)


def true_weight(
    x: float, x2: float, discount: float, reward_sum: float, ctx: EpisodeContext
) -> float:
    """d/dTheta weight of a decision whose return from here has mean x and second moment x2.

    E[G_0^2 | history, decision] = C^2 + 2 C d x + d^2 x2 with d = gamma^t and C the reward so
    far; with J = Q(z0) - psi0 (E[G_0^2] - Q(z0)^2) the weight is
    d x (1 + 2 psi0 (Q(z0) - C)) - psi0 d^2 x2.

    Args:
        x: the mean of the return from the decision on (e.g. Q(s, w, a)).
        x2: its second moment (e.g. sigma(s, w, a) + Q(s, w, a)^2).
        discount: d = gamma^t at the decision.
        reward_sum: C, the discounted reward of the episode before the decision.
        ctx: the episode so far; its ``q0`` = Q(z0) and ``psi0`` are read.

    Returns:
        The actor weight d x (1 + 2 psi0 (Q(z0) - C)) - psi0 d^2 x2.
    """
    psi0 = ctx.psi0
    return discount * x * (1.0 + 2.0 * psi0 * (ctx.q0 - reward_sum)) - psi0 * discount**2 * x2


def algorithm1_step(
    tables: SOCTables,
    psi: np.ndarray,
    cfg: SOCConfig,
    s: int,
    w: int,
    a: int,
    r: float,
    s_next: int,
    terminal: bool,
    option_just_chosen: bool,
    ctx: EpisodeContext | None = None,
) -> float:
    """Apply one step of Algorithm 1 (the module docstring) to ``tables`` in place; return
    delta. ``cfg.gradient == "true"`` takes ``true_gradient_step`` instead (it needs ``ctx``).

    Args:
        tables: one trial's tables (single-trial shapes), updated in place.
        psi: the variance penalty as an (S, W) table (``psi_table``); with
            ``gradient="true"`` only psi(s0, w0), from ``ctx``, enters.
        cfg: the settings (step sizes, temperature, gamma, bootstrap, sigma_target,
            gradient).
        s: the state S acted in.
        w: the running option W.
        a: the action A.
        r: the reward R.
        s_next: the next state S'.
        terminal: whether S' is terminal (then U_Q = U_sigma = 0 and nu is not updated).
        option_just_chosen: whether W was chosen at S because the previous option terminated
            there (or at the episode's start with ``kappa_at_start``): then kappa is updated.
        ctx: the episode so far (``EpisodeContext``); needed by ``gradient="true"`` only.

    Returns:
        delta, the TD error of the critic update.

    Raises:
        ValueError: where ``cfg.gradient == "true"`` and ``ctx`` is None.
    """
    if cfg.gradient == "true":
        if ctx is None:
            raise ValueError("gradient='true' needs the episode context")
        return true_gradient_step(
            tables, cfg, s, w, a, r, s_next, terminal, option_just_chosen, ctx
        )
    theta, kappa, Q, sigma = tables.theta, tables.kappa, tables.Q, tables.sigma
    T = cfg.temperature
    delta = critic_update(tables, cfg, s, w, a, r, s_next, terminal)

    # Theorem 2: Q(S,W,A) - psi sigma(S,W,A).
    step_theta(tables, cfg, s, w, a, Q[s, w, a] - psi[s, w] * sigma[s, w, a])

    # Theorem 3: A_Q(S',W) - psi A_sigma(S',W); no termination happens at a terminal S'.
    if not terminal:
        q_next = option_values(Q, theta, s_next, T)
        mu_next = mu(kappa, s_next, T)
        sigma_next = option_values(sigma, theta, s_next, T)
        advantage = (q_next[w] - mu_next @ q_next) - psi[s_next, w] * (
            sigma_next[w] - mu_next @ sigma_next
        )
        step_nu(tables, cfg, s_next, w, advantage)

    # Theorem 4: Q(S,W) - psi sigma(S,W), when W was just chosen at S.
    if option_just_chosen:
        q_sw = pi(theta, s, w, T) @ Q[s, w]
        step_kappa(tables, cfg, s, w, q_sw - psi[s, w] * (pi(theta, s, w, T) @ sigma[s, w]))
    return delta


def step_theta(tables: SOCTables, cfg: SOCConfig, s: int, w: int, a: int, weight: float) -> None:
    """theta[s,w] += alpha_theta grad log pi(a|s,w) weight, with
    grad_theta log pi(a|s,w) = (onehot(a) - pi(.|s,w)) / T.

    Args:
        tables: one trial's tables; theta is updated in place.
        cfg: the settings (alpha_theta, temperature).
        s: the state.
        w: the option.
        a: the action taken.
        weight: the actor's weight (Q(s,w,a) - psi sigma(s,w,a), or ``true_weight``).
    """
    T = cfg.temperature
    grad_log_pi = -pi(tables.theta, s, w, T)
    grad_log_pi[a] += 1.0
    tables.theta[s, w] += cfg.alpha_theta * (grad_log_pi / T) * weight


def step_nu(tables: SOCTables, cfg: SOCConfig, s_next: int, w: int, advantage: float) -> None:
    """nu[s',w] -= alpha_nu grad beta(s',w) advantage, with grad_nu beta = beta (1 - beta).

    Args:
        tables: one trial's tables; nu is updated in place.
        cfg: the settings (alpha_nu).
        s_next: the state s' the option arrives in.
        w: the running option.
        advantage: the termination advantage (A_Q(s',w) - psi A_sigma(s',w), or its
            true-gradient form).
    """
    b = beta(tables.nu, s_next, w)
    tables.nu[s_next, w] -= cfg.alpha_nu * b * (1.0 - b) * advantage


def step_kappa(tables: SOCTables, cfg: SOCConfig, s: int, w: int, weight: float) -> None:
    """kappa[s] += alpha_kappa grad log mu(w|s) weight, with
    grad_kappa log mu(w|s) = (onehot(w) - mu(.|s)) / T.

    Args:
        tables: one trial's tables; kappa is updated in place.
        cfg: the settings (alpha_kappa, temperature).
        s: the state the option was chosen in.
        w: the chosen option.
        weight: the actor's weight (Q(s,w) - psi sigma(s,w), or ``true_weight``).
    """
    T = cfg.temperature
    grad_log_mu = -mu(tables.kappa, s, T)
    grad_log_mu[w] += 1.0
    tables.kappa[s] += cfg.alpha_kappa * (grad_log_mu / T) * weight


def true_gradient_step(
    tables: SOCTables,
    cfg: SOCConfig,
    s: int,
    w: int,
    a: int,
    r: float,
    s_next: int,
    terminal: bool,
    option_just_chosen: bool,
    ctx: EpisodeContext,
) -> float:
    """The extension beyond the paper (``gradient="true"``, docs/theory.md): Algorithm 1's
    critic and actor steps with every actor weight replaced by ``true_weight``, the
    likelihood-ratio gradient of J = E_d[Q - psi sigma] given the episode so far (``ctx``).

    Args:
        tables: one trial's tables (single-trial shapes), updated in place.
        cfg: the settings (step sizes, temperature, gamma; ``sigma_target="total"``).
        s: the state S acted in.
        w: the running option W.
        a: the action A.
        r: the reward R.
        s_next: the next state S'.
        terminal: whether S' is terminal (then U_Q = U_sigma = 0 and nu is not updated).
        option_just_chosen: whether W was chosen at S because the previous option terminated
            there (or at the episode's start with ``kappa_at_start``): then kappa is updated.
        ctx: the episode up to this transition (t, gamma^t, the reward so far, Q(z0), psi0),
            not yet advanced past it.

    Returns:
        delta, the TD error of the critic update.
    """
    theta, kappa, Q, sigma = tables.theta, tables.kappa, tables.Q, tables.sigma
    T, gamma = cfg.temperature, cfg.gamma
    delta = critic_update(tables, cfg, s, w, a, r, s_next, terminal)
    q_a = Q[s, w, a]
    step_theta(
        tables,
        cfg,
        s,
        w,
        a,
        true_weight(q_a, sigma[s, w, a] + q_a**2, ctx.discount, ctx.reward_sum, ctx),
    )
    if not terminal:
        q_next = option_values(Q, theta, s_next, T)
        mu_next = mu(kappa, s_next, T)
        second = option_second_moments(Q, sigma, theta, s_next, T)
        d1, c1 = ctx.discount * gamma, ctx.reward_sum + ctx.discount * r
        advantage = true_weight(q_next[w], second[w], d1, c1, ctx) - true_weight(
            mu_next @ q_next, mu_next @ second, d1, c1, ctx
        )
        step_nu(tables, cfg, s_next, w, advantage)
    if option_just_chosen:
        q_sw = pi(theta, s, w, T) @ Q[s, w]
        second_sw = pi(theta, s, w, T) @ (sigma[s, w] + Q[s, w] ** 2)
        if ctx.t == 0:  # the first option: its own Q(z0) and sigma(z0) are at stake
            weight = q_sw - ctx.psi0 * (second_sw - q_sw * q_sw)
        else:
            weight = true_weight(q_sw, second_sw, ctx.discount, ctx.reward_sum, ctx)
        step_kappa(tables, cfg, s, w, weight)
    return delta


# -- episodes ----------------------------------------------------------------------------------


class Sampler(Protocol):
    """Where transitions come from: the exact model or a Gymnasium environment."""

    def reset(self, rng: np.random.Generator) -> int:
        """Start an episode.

        Args:
            rng: the trial's generator.

        Returns:
            The start state.
        """
        ...

    def step(self, s: int, a: int, rng: np.random.Generator) -> tuple[int, float, bool, bool]:
        """One transition from state ``s`` with action ``a``.

        Args:
            s: the current state.
            a: the action.
            rng: the trial's generator.

        Returns:
            ``(s_next, reward, terminated, truncated)``.
        """
        ...


@dataclass
class ModelSampler:
    """Transitions drawn from a ``TabularModel`` with the trial's generator, as the engine does:
    the next state, then the reward as ``TabularModel.reward_draws`` says (an outcome where
    there are several, then Normal noise where its std is positive).

    Attributes:
        model: the exact model transitions are drawn from.
        start_cdf: cumulative start distribution, shape (S,) (from ``model``).
        next_cdf: cumulative P(. | s, a), shape (S, A, S) (from ``model``).
        rewards: ``model.reward_draws()``: outcome values and cumulative probabilities
            (S, A, S, K), outcome counts and noise std (S, A, S).
    """

    model: TabularModel
    start_cdf: np.ndarray = field(init=False)
    next_cdf: np.ndarray = field(init=False)
    rewards: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        self.start_cdf = np.cumsum(self.model.start)
        self.next_cdf = np.cumsum(self.model.P, axis=2)
        self.rewards = self.model.reward_draws()

    def reset(self, rng: np.random.Generator) -> int:
        """Draw the start state from ``model.start`` (one ``rng.random()``).

        Args:
            rng: the trial's generator.

        Returns:
            The start state.
        """
        return cdf_draw(self.start_cdf, rng.random())

    def step(self, s: int, a: int, rng: np.random.Generator) -> tuple[int, float, bool, bool]:
        """Draw s' ~ P(. | s, a), then the reward given (s, a, s').

        Args:
            s: the current state.
            a: the action.
            rng: the trial's generator.

        Returns:
            ``(s_next, reward, terminated, truncated)``: terminated where s' is terminal,
            truncated never (the caller's ``max_steps`` is the time limit).
        """
        s_next = cdf_draw(self.next_cdf[s, a], rng.random())
        values, cdf, count, std = (x[s, a, s_next] for x in self.rewards)
        k = cdf_draw(cdf[:count], rng.random()) if count > 1 else 0
        r = float(values[k])
        if std > 0.0:
            r += float(std) * rng.standard_normal()
        return s_next, r, bool(self.model.terminal[s_next]), False


def cdf_draw(cdf: np.ndarray, u: float) -> int:
    """Index of the first cumulative probability above ``u * total`` (a categorical draw).

    Args:
        cdf: cumulative probabilities, non-decreasing, shape (K,); total = ``cdf[-1]``.
        u: a uniform draw in [0, 1).

    Returns:
        The drawn index, in [0, K).
    """
    return int(min(np.searchsorted(cdf, u * cdf[-1], side="right"), len(cdf) - 1))


@dataclass
class GymSampler:
    """Transitions from a Gymnasium environment with ``Discrete`` spaces (its own randomness).

    Attributes:
        env: the environment, with ``Discrete`` observation and action spaces.
        seed: the seed of the next reset; None after the first reset, so that later episodes
            go on with the environment's own generator.
    """

    env: gym.Env
    seed: int | None = None

    def reset(self, rng: np.random.Generator) -> int:
        """Reset the environment (with ``seed`` the first time).

        Args:
            rng: unused (the environment draws with its own generator).

        Returns:
            The start state (the observation).
        """
        obs, _ = self.env.reset(seed=self.seed)
        self.seed = None
        return int(obs)

    def step(self, s: int, a: int, rng: np.random.Generator) -> tuple[int, float, bool, bool]:
        """Step the environment with action ``a``.

        Args:
            s: unused (the environment holds its state).
            a: the action.
            rng: unused (the environment draws with its own generator).

        Returns:
            ``(s_next, reward, terminated, truncated)`` as the environment gives them.
        """
        obs, r, terminated, truncated, _ = self.env.step(a)
        return int(obs), float(r), bool(terminated), bool(truncated)


METRIC_NAMES = (
    "return",
    "discounted_return",
    "length",
    "abs_td_sum",
    "option_switches",
    "frozen_steps",
)
"""Per-episode metrics, in the column order of the engine's metric arrays."""


def metric(metrics: np.ndarray, name: str) -> np.ndarray:
    """The column ``name`` of a (..., episodes, 6) metrics array (see ``METRIC_NAMES``).

    Args:
        metrics: per-episode metrics, shape (..., episodes, 6).
        name: one of ``METRIC_NAMES``.

    Returns:
        The metric, shape (..., episodes) (a view).

    Raises:
        ValueError: where ``name`` is not one of ``METRIC_NAMES``.
    """
    return metrics[..., METRIC_NAMES.index(name)]


def run_episode(
    tables: SOCTables,
    psi: np.ndarray,
    cfg: SOCConfig,
    sampler: Sampler,
    rng: np.random.Generator,
    max_steps: int,
    frozen: np.ndarray | None = None,
) -> np.ndarray:
    """Run one learning episode of Algorithm 1; return its metrics (see ``METRIC_NAMES``).

    ``frozen[s]`` marks the states whose arrivals count as frozen steps.

    Args:
        tables: one trial's tables (single-trial shapes), learned in place.
        psi: the variance penalty as an (S, W) table (``psi_table``).
        cfg: the settings.
        sampler: where transitions come from (``ModelSampler`` or ``GymSampler``).
        rng: the trial's generator; every draw in the order of the module docstring.
        max_steps: the time limit of the episode, in steps.
        frozen: boolean mask of the frozen states, shape (S,); None: none.

    Returns:
        The episode's metrics, shape (6,), in the order of ``METRIC_NAMES``: undiscounted and
        discounted return, length, sum of |delta|, option switches (to a different option),
        frozen steps.
    """
    T = cfg.temperature
    s = sampler.reset(rng)
    w = draw(mu(tables.kappa, s, T), rng.random())
    option_just_chosen = cfg.kappa_at_start
    ctx = EpisodeContext(q0=float(pi(tables.theta, s, w, T) @ tables.Q[s, w]), psi0=psi[s, w])
    total = abs_td = 0.0
    switches = frozen_steps = 0
    while ctx.t < max_steps:
        a = draw(pi(tables.theta, s, w, T), rng.random())
        s_next, r, terminal, truncated = sampler.step(s, a, rng)
        delta = algorithm1_step(
            tables, psi, cfg, s, w, a, r, s_next, terminal, option_just_chosen, ctx
        )
        ctx.advance(r, cfg.gamma)
        total += r
        abs_td += abs(delta)
        frozen_steps += int(frozen is not None and frozen[s_next])
        if terminal or truncated or ctx.t == max_steps:
            break
        option_just_chosen = rng.random() < beta(tables.nu, s_next, w)
        if option_just_chosen:
            w_next = draw(mu(tables.kappa, s_next, T), rng.random())
            switches += int(w_next != w)
            w = w_next
        s = s_next
    return np.array([total, ctx.reward_sum, ctx.t, abs_td, switches, frozen_steps], dtype=float)


def train(
    tables: SOCTables,
    psi: np.ndarray,
    cfg: SOCConfig,
    sampler: Sampler,
    rng: np.random.Generator,
    episodes: int,
    max_steps: int,
    frozen: np.ndarray | None = None,
) -> np.ndarray:
    """Run ``episodes`` learning episodes on one trial's tables; metrics of shape (episodes, 6).

    Args:
        tables: one trial's tables (single-trial shapes), learned in place.
        psi: the variance penalty as an (S, W) table (``psi_table``).
        cfg: the settings.
        sampler: where transitions come from (``ModelSampler`` or ``GymSampler``).
        rng: the trial's generator.
        episodes: the number of episodes.
        max_steps: the time limit of each episode, in steps.
        frozen: boolean mask of the frozen states, shape (S,); None: none.

    Returns:
        The metrics of every episode (``run_episode``), shape (episodes, 6).
    """
    return np.stack(
        [run_episode(tables, psi, cfg, sampler, rng, max_steps, frozen) for _ in range(episodes)]
    )


def trial_generators(seed: int, trials: int) -> list[np.random.Generator]:
    """One independent generator per trial, spawned from ``seed`` (PCG64).

    Args:
        seed: the root seed (of a ``numpy.random.SeedSequence``).
        trials: the number of trials.

    Returns:
        ``trials`` generators, one per trial in order.
    """
    children = np.random.SeedSequence(seed).spawn(trials)
    return [np.random.Generator(np.random.PCG64(child)) for child in children]
