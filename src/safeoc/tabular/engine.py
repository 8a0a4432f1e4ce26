"""The compiled many-trial engine of Algorithm 1 (Numba), on an environment's exact model.

It computes what ``safeoc.tabular.soc`` computes, line for line and draw for draw (see that
module's docstring for the equations and the order of random draws); the tests check that both
give the same tables from the same seed. Each trial is one call of a ``nogil`` compiled function
on its own ``numpy.random.Generator`` (Numba draws from the same bit generator as NumPy); trials
are spread over threads, so they run on all cores.

Speed comes from doing each computation once. One step of Algorithm 1 changes theta, Q and
sigma only at the visited (S, W), nu only at (S', W) and kappa only at S, so the engine keeps
the policies and option values of every (s, w) in a ``Cache`` and refreshes an entry right
after its inputs change: A + 1 exponentials a step (W more when an option is chosen) instead of
W A + A + W + 3 (A + 2 W more). The values are those the readable learner recomputes from the
tables (same formulas on the same numbers, so the same bits). Next states are drawn from the
nonzero entries of P's cumulative rows, and each mode of the algorithm (bootstrap, variance
target, gradient) has its own compiled loop. benchmarks/RESULTS.md records what each of these
gained.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from safeoc.envs.model import TabularModel
from safeoc.tabular.soc import METRIC_NAMES, SOCConfig, SOCTables

N_METRICS = len(METRIC_NAMES)


@dataclass(frozen=True)
class CompiledModel:
    """The model as the engine reads it.

    ``next_state[s, a, :next_count[s, a]]`` are the states s' with P(s'|s,a) > 0 in increasing
    order and ``next_cdf[s, a, k]`` the cumulative probability sum_{j <= next_state[s, a, k]}
    P(j|s,a) (the dense cumulative row at those states: the same draw as a search of the whole
    row). Rewards are drawn as ``TabularModel.reward_draws`` says: an outcome (one uniform, only
    where there are several), then Normal noise (only where its std is positive).
    """

    start_cdf: np.ndarray
    next_state: np.ndarray
    next_cdf: np.ndarray
    next_count: np.ndarray
    reward_values: np.ndarray
    reward_cdf: np.ndarray
    reward_count: np.ndarray
    reward_std: np.ndarray
    terminal: np.ndarray
    frozen: np.ndarray

    @classmethod
    def from_model(cls, model: TabularModel, frozen: np.ndarray | None = None) -> CompiledModel:
        n_s, n_a = model.n_states, model.n_actions
        frozen_mask = np.zeros(n_s, dtype=np.bool_) if frozen is None else np.asarray(frozen)
        dense_cdf = np.cumsum(model.P, axis=2)
        reached = model.P > 0
        next_count = reached.sum(axis=2).astype(np.int64)
        width = max(1, int(next_count.max()))
        next_state = np.full((n_s, n_a, width), n_s - 1, dtype=np.int64)
        next_cdf = np.zeros((n_s, n_a, width))
        for s in range(n_s):
            for a in range(n_a):
                states = np.flatnonzero(reached[s, a])
                next_state[s, a, : len(states)] = states
                next_cdf[s, a, : len(states)] = dense_cdf[s, a, states]
        values, cdf, count, std = (np.ascontiguousarray(x) for x in model.reward_draws())
        return cls(
            start_cdf=np.cumsum(model.start),
            next_state=next_state,
            next_cdf=next_cdf,
            next_count=next_count,
            reward_values=values,
            reward_cdf=cdf,
            reward_count=count,
            reward_std=std,
            terminal=np.ascontiguousarray(model.terminal, dtype=np.bool_),
            frozen=np.ascontiguousarray(frozen_mask, dtype=np.bool_),
        )


class Settings(NamedTuple):
    """The hyperparameters of ``SOCConfig`` as the compiled code reads them."""

    gamma: float
    T: float
    alpha_q: float
    alpha_sigma: float
    alpha_theta: float
    alpha_nu: float
    alpha_kappa: float
    expected: bool  # bootstrap == "expected"
    total: bool  # sigma_target == "total"
    true: bool  # gradient == "true"
    kappa_at_start: bool

    @classmethod
    def of(cls, cfg: SOCConfig) -> Settings:
        return cls(
            float(cfg.gamma),
            float(cfg.temperature),
            float(cfg.alpha_q),
            float(cfg.alpha_sigma),
            float(cfg.alpha_theta),
            float(cfg.alpha_nu),
            float(cfg.alpha_kappa),
            cfg.bootstrap == "expected",
            cfg.sigma_target == "total",
            cfg.gradient == "true",
            bool(cfg.kappa_at_start),
        )


class Tables(NamedTuple):
    """One trial's learned tables (``SOCTables`` without the trial axis)."""

    theta: np.ndarray
    nu: np.ndarray
    kappa: np.ndarray
    Q: np.ndarray
    sigma: np.ndarray


class Cache(NamedTuple):
    """What the tables imply, per (s, w): pi(.|s,w), Q(s,w) = sum_a pi Q(s,w,a), sigma(s,w)
    likewise, second(s,w) = sum_a pi [sigma + Q^2](s,w,a), mu(w|s) and beta(s,w)."""

    pi: np.ndarray
    Q_w: np.ndarray
    sigma_w: np.ndarray
    second_w: np.ndarray
    mu: np.ndarray
    beta: np.ndarray


# The helpers below index the tables directly (array views cost a reference count each) and
# are inlined into ``run_trial`` by Numba.
fast = numba.njit(cache=True, nogil=True, inline="always", error_model="numpy")


@fast
def softmax_kappa(kappa, s, T, mu):
    """mu[s, :] = softmax(kappa[s, :] / T), shifted by the maximum for stability."""
    n = kappa.shape[1]
    m = kappa[s, 0]
    for i in range(1, n):
        m = max(m, kappa[s, i])
    total = 0.0
    for i in range(n):
        e = math.exp((kappa[s, i] - m) / T)
        mu[s, i] = e
        total += e
    for i in range(n):
        mu[s, i] = mu[s, i] / total


@fast
def refresh_option(theta, Q, sigma, pi, Q_w, sigma_w, second_w, T, s, w, second):
    """Cache entries of (s, w) after theta, Q or sigma changed there: pi(.|s,w) = softmax(
    theta[s, w] / T), Q(s,w) = sum_a pi Q(s,w,a), sigma(s,w) likewise, and (if ``second``)
    second(s,w)."""
    n = theta.shape[2]
    m = theta[s, w, 0]
    for i in range(1, n):
        m = max(m, theta[s, w, i])
    total = 0.0
    for i in range(n):
        e = math.exp((theta[s, w, i] - m) / T)
        pi[s, w, i] = e
        total += e
    q = 0.0
    v = 0.0
    for i in range(n):
        p = pi[s, w, i] / total
        pi[s, w, i] = p
        q += p * Q[s, w, i]
        v += p * sigma[s, w, i]
    Q_w[s, w] = q
    sigma_w[s, w] = v
    if second:
        x2 = 0.0
        for i in range(n):
            x2 += pi[s, w, i] * (sigma[s, w, i] + Q[s, w, i] * Q[s, w, i])
        second_w[s, w] = x2


@fast
def sigmoid(x):
    if x >= 0.0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def cdf_index(cdf, u):
    """Index of the first cumulative probability above u * total (the last one at most)."""
    x = u * cdf[cdf.shape[0] - 1]
    i = 0
    while i < cdf.shape[0] - 1 and cdf[i] <= x:
        i += 1
    return i


@fast
def draw_action(pi, s, w, u):
    """a ~ pi(.|s,w) by inverse CDF, ``cdf_index(cumsum(pi[s, w]), u)``: the number of
    cumulative sums at or below u * total (they never decrease), counted without branches."""
    n = pi.shape[2]
    total = 0.0
    for i in range(n):
        total += pi[s, w, i]
    x = u * total
    running = 0.0
    index = 0
    for i in range(n - 1):
        running += pi[s, w, i]
        index += running <= x
    return index


@fast
def draw_option(mu, s, u):
    """w ~ mu(.|s) by inverse CDF, as ``draw_action``."""
    n = mu.shape[1]
    total = 0.0
    for i in range(n):
        total += mu[s, i]
    x = u * total
    running = 0.0
    index = 0
    for i in range(n - 1):
        running += mu[s, i]
        index += running <= x
    return index


@fast
def draw_next_state(next_state, next_cdf, next_count, s, a, u):
    """s' ~ P(.|s,a) by the row's nonzero cumulative entries (as ``cdf_index`` on the whole
    row, whose last state it returns when no entry lies above u * total)."""
    count = next_count[s, a]
    x = u * next_cdf[s, a, count - 1]
    k = 0
    for j in range(count):
        k += next_cdf[s, a, j] <= x
    if k == count:
        return next_state.shape[0] - 1
    return next_state[s, a, k]


@fast
def draw_reward(values, cdf, count, std, s, a, s2, rng):
    """R given (s, a, s2): an outcome by inverse CDF (a uniform only where there are several),
    plus Normal noise where its std is positive."""
    n = count[s, a, s2]
    k = 0
    if n > 1:
        x = rng.random() * cdf[s, a, s2, n - 1]
        for j in range(n - 1):
            k += cdf[s, a, s2, j] <= x
    r = values[s, a, s2, k]
    if std[s, a, s2] > 0.0:
        r += std[s, a, s2] * rng.standard_normal()
    return r


@fast
def expect(mu, s, values):
    """sum_w mu(w|s) values[s, w]."""
    acc = 0.0
    for v in range(mu.shape[1]):
        acc += mu[s, v] * values[s, v]
    return acc


@fast
def row_max(values, s):
    m = values[s, 0]
    for v in range(1, values.shape[1]):
        m = max(m, values[s, v])
    return m


@fast
def row_min(values, s):
    m = values[s, 0]
    for v in range(1, values.shape[1]):
        m = min(m, values[s, v])
    return m


@fast
def true_weight(x, x2, discount, reward_sum, q0, psi0):
    """gamma^t [x (1 + 2 psi (Q(z0) - C_t)) - psi gamma^t x2]: the true gradient's weight of a
    node with mean x and second moment x2 (soc.true_gradient_weight)."""
    return discount * x * (1.0 + 2.0 * psi0 * (q0 - reward_sum)) - psi0 * discount**2 * x2


@numba.njit(cache=True, nogil=True, error_model="numpy")
def fill_cache(tb, c, T, second):
    for s in range(tb.theta.shape[0]):
        for w in range(tb.theta.shape[1]):
            refresh_option(
                tb.theta, tb.Q, tb.sigma, c.pi, c.Q_w, c.sigma_w, c.second_w, T, s, w, second
            )
            c.beta[s, w] = sigmoid(tb.nu[s, w])
        softmax_kappa(tb.kappa, s, T, c.mu)


@fast
def trial_loop(
    rng, tb, c, psi, model, st, episodes, max_steps, metrics, expected, total_sigma, true_gradient
):
    """Run ``episodes`` episodes of Algorithm 1 on one trial's tables ``tb`` (``Tables``),
    with the cache ``c`` (``Cache``) and the model (``ModelArrays``); fill ``metrics`` (one row
    per episode, the columns of ``METRIC_NAMES``); return the number of agent steps.
    ``expected``, ``total_sigma`` and ``true_gradient`` are the modes of ``Settings``, passed
    as constants by each ``run_trial_*`` so that the compiled loop holds only its mode's
    branches.

    The step of Algorithm 1 is written out in the loop, in ``soc.algorithm1_step``'s order
    (critics, theta, nu, kappa; every value read from the tables, through the cache, as they
    stand when its line runs). It is not a function of its own: an inlined function taking the
    tables costs Numba a reference count per array per step (measured: steps 1.7x slower), so
    the arrays are unpacked once and only small helpers are called.
    """
    second = total_sigma or true_gradient
    fill_cache(tb, c, st.T, second)
    theta, nu, kappa, Q, sigma = tb
    pi, Q_w, sigma_w, second_w, mu, beta = c
    start_cdf, next_state, next_cdf, next_count = model[:4]
    reward_values, reward_cdf, reward_count, reward_std, terminal, frozen = model[4:]
    gamma, T = st.gamma, st.T
    steps = 0
    for episode in range(episodes):
        s = cdf_index(start_cdf, rng.random())
        w = draw_option(mu, s, rng.random())
        chosen = st.kappa_at_start
        discount = 1.0  # gamma^t
        reward_sum = 0.0  # C_t
        q0 = Q_w[s, w]
        psi0 = psi[s, w]
        total = 0.0
        abs_td = 0.0
        switches = 0
        frozen_steps = 0
        t = 0
        while t < max_steps:
            a = draw_action(pi, s, w, rng.random())
            s2 = draw_next_state(next_state, next_cdf, next_count, s, a, rng.random())
            r = draw_reward(reward_values, reward_cdf, reward_count, reward_std, s, a, s2, rng)
            done = terminal[s2]

            # Critics: U_Q, U_sigma at (s2, w); delta, delta_bar; Q and sigma at (s, w, a).
            u_q = 0.0
            u_sigma = 0.0
            if not done:
                b = beta[s2, w]
                if expected:
                    q_switch = expect(mu, s2, Q_w)
                    sigma_switch = expect(mu, s2, sigma_w)
                else:
                    q_switch = row_max(Q_w, s2)
                    sigma_switch = row_min(sigma_w, s2)
                u_q = (1.0 - b) * Q_w[s2, w] + b * q_switch
                if total_sigma:
                    u_sigma = (1.0 - b) * second_w[s2, w] + b * expect(mu, s2, second_w)
                    u_sigma -= u_q * u_q
                else:
                    u_sigma = (1.0 - b) * sigma_w[s2, w] + b * sigma_switch
            delta = r + gamma * u_q - Q[s, w, a]
            delta_bar = delta * delta + gamma * gamma * u_sigma - sigma[s, w, a]
            Q[s, w, a] += st.alpha_q * delta
            sigma[s, w, a] += st.alpha_sigma * delta_bar

            # theta[s, w] (Theorem 2, or the true gradient); pi[s, w] is still the old policy.
            if true_gradient:
                q_a = Q[s, w, a]
                weight = true_weight(q_a, sigma[s, w, a] + q_a**2, discount, reward_sum, q0, psi0)
            else:
                weight = Q[s, w, a] - psi[s, w] * sigma[s, w, a]
            for b_ in range(theta.shape[2]):
                grad = (1.0 if b_ == a else 0.0) - pi[s, w, b_]
                theta[s, w, b_] += st.alpha_theta * (grad / T) * weight
            refresh_option(theta, Q, sigma, pi, Q_w, sigma_w, second_w, T, s, w, second)

            # nu[s2, w] (Theorem 3), with the option values at s2 as they stand now.
            if not done:
                if true_gradient:
                    d1 = discount * gamma
                    c1 = reward_sum + discount * r
                    stay = true_weight(Q_w[s2, w], second_w[s2, w], d1, c1, q0, psi0)
                    switch = true_weight(
                        expect(mu, s2, Q_w), expect(mu, s2, second_w), d1, c1, q0, psi0
                    )
                    advantage = stay - switch
                else:
                    advantage = (Q_w[s2, w] - expect(mu, s2, Q_w)) - psi[s2, w] * (
                        sigma_w[s2, w] - expect(mu, s2, sigma_w)
                    )
                b = beta[s2, w]
                nu[s2, w] -= st.alpha_nu * b * (1.0 - b) * advantage
                beta[s2, w] = sigmoid(nu[s2, w])

            # kappa[s] (Theorem 4) when w was chosen at s; mu[s] is still the old policy.
            if chosen:
                q_sw = Q_w[s, w]
                if true_gradient:
                    second_sw = 0.0
                    for b_ in range(theta.shape[2]):
                        second_sw += pi[s, w, b_] * (sigma[s, w, b_] + Q[s, w, b_] ** 2)
                    if t == 0:
                        weight = q_sw - psi0 * (second_sw - q_sw * q_sw)
                    else:
                        weight = true_weight(q_sw, second_sw, discount, reward_sum, q0, psi0)
                else:
                    weight = q_sw - psi[s, w] * sigma_w[s, w]
                for v in range(kappa.shape[1]):
                    grad = (1.0 if v == w else 0.0) - mu[s, v]
                    kappa[s, v] += st.alpha_kappa * (grad / T) * weight
                softmax_kappa(kappa, s, T, mu)

            reward_sum += discount * r
            discount *= gamma
            total += r
            abs_td += abs(delta)
            if frozen[s2]:
                frozen_steps += 1
            t += 1
            if done or t == max_steps:
                break
            chosen = rng.random() < beta[s2, w]
            if chosen:
                w2 = draw_option(mu, s2, rng.random())
                if w2 != w:
                    switches += 1
                w = w2
            s = s2
        metrics[episode, 0] = total
        metrics[episode, 1] = reward_sum
        metrics[episode, 2] = t
        metrics[episode, 3] = abs_td
        metrics[episode, 4] = switches
        metrics[episode, 5] = frozen_steps
        steps += t
    return steps


# One compiled loop per mode of Algorithm 1 (``Settings.expected``, ``total``, ``true``; the
# config allows these four), each with its mode's branches only: ~10% faster a step than one
# loop that tests the modes at every step (benchmarks/RESULTS.md). The tables are the same.
@numba.njit(cache=True, nogil=True, error_model="numpy")
def run_trial_paper(rng, tb, c, psi, model, st, episodes, max_steps, metrics):
    """``trial_loop`` with the paper's greedy bootstrap, variance target and gradient."""
    return trial_loop(rng, tb, c, psi, model, st, episodes, max_steps, metrics, False, False, False)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def run_trial_expected(rng, tb, c, psi, model, st, episodes, max_steps, metrics):
    """``trial_loop`` with the expected bootstrap."""
    return trial_loop(rng, tb, c, psi, model, st, episodes, max_steps, metrics, True, False, False)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def run_trial_total(rng, tb, c, psi, model, st, episodes, max_steps, metrics):
    """``trial_loop`` with the expected bootstrap and the total-variance target."""
    return trial_loop(rng, tb, c, psi, model, st, episodes, max_steps, metrics, True, True, False)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def run_trial_true(rng, tb, c, psi, model, st, episodes, max_steps, metrics):
    """``trial_loop`` with the true gradient (expected bootstrap, total-variance target)."""
    return trial_loop(rng, tb, c, psi, model, st, episodes, max_steps, metrics, True, True, True)


RUN_TRIAL = {
    (False, False, False): run_trial_paper,
    (True, False, False): run_trial_expected,
    (True, True, False): run_trial_total,
    (True, True, True): run_trial_true,
}


def run_trial(  # type: ignore[no-untyped-def]
    rng, tb, c, psi, model, st, episodes, max_steps, metrics
):
    """``trial_loop`` compiled for the mode of ``st`` (``Settings``)."""
    loop = RUN_TRIAL[(st.expected, st.total, st.true)]
    return loop(rng, tb, c, psi, model, st, episodes, max_steps, metrics)


class ModelArrays(NamedTuple):
    start_cdf: np.ndarray
    next_state: np.ndarray
    next_cdf: np.ndarray
    next_count: np.ndarray
    reward_values: np.ndarray
    reward_cdf: np.ndarray
    reward_count: np.ndarray
    reward_std: np.ndarray
    terminal: np.ndarray
    frozen: np.ndarray


def empty_cache(n_states: int, n_options: int, n_actions: int) -> Cache:
    sw = (n_states, n_options)
    return Cache(
        pi=np.empty((*sw, n_actions)),
        Q_w=np.empty(sw),
        sigma_w=np.empty(sw),
        second_w=np.zeros(sw),
        mu=np.empty(sw),
        beta=np.empty(sw),
    )


def run_trials(
    tables: SOCTables,
    psi: np.ndarray,
    cfg: SOCConfig,
    model: CompiledModel,
    rngs: list[np.random.Generator],
    episodes: int,
    max_steps: int,
    workers: int | None = None,
) -> tuple[np.ndarray, int]:
    """Run ``episodes`` episodes of every trial in place on ``tables`` (leading trial axis).

    Args:
        psi: (S, W) table, or (trials, S, W) for one table per trial.
        workers: threads (default: all cores).

    Returns:
        metrics of shape (trials, episodes, 6) (see ``METRIC_NAMES``) and the total step count.
    """
    trials = len(rngs)
    if tables.theta.shape[0] != trials:
        raise ValueError(f"tables hold {tables.theta.shape[0]} trials, got {trials} generators")
    psi_all = np.broadcast_to(psi, (trials, *tables.nu.shape[1:]))
    metrics = np.zeros((trials, episodes, N_METRICS))
    settings = Settings.of(cfg)
    arrays = ModelArrays(*(getattr(model, name) for name in ModelArrays._fields))
    _, n_states, n_options, n_actions = tables.theta.shape

    def one(i: int) -> int:
        trial = Tables(*(getattr(tables, name)[i] for name in SOCTables.NAMES))
        cache = empty_cache(n_states, n_options, n_actions)
        psi_i = np.ascontiguousarray(psi_all[i])
        return int(
            run_trial(
                rngs[i], trial, cache, psi_i, arrays, settings, episodes, max_steps, metrics[i]
            )
        )

    n_workers = max(1, min(workers or os.cpu_count() or 1, trials))
    if n_workers == 1:
        steps = sum(one(i) for i in range(trials))
    else:
        with ThreadPoolExecutor(max_workers=n_workers) as pool:
            steps = sum(pool.map(one, range(trials)))
    return metrics, steps


def compile_engine() -> float:
    """Compile (or load from the cache) the engine on a tiny problem; return seconds taken."""
    start = time.perf_counter()
    cfg = SOCConfig(n_options=2)
    P = np.full((2, 2, 2), 0.5)
    model = TabularModel(
        P=P,
        reward_mean=np.zeros_like(P),
        reward_var=np.ones_like(P),
        terminal=np.array([False, True]),
        start=np.array([1.0, 0.0]),
    )
    tables = SOCTables.initial(2, 2, cfg, trials=1)
    run_trials(
        tables,
        np.zeros((2, 2)),
        cfg,
        CompiledModel.from_model(model),
        [np.random.default_rng(0)],
        episodes=1,
        max_steps=3,
        workers=1,
    )
    return time.perf_counter() - start
