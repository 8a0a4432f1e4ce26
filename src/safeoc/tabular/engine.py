"""The compiled many-trial engine of Algorithm 1 (Numba), on an environment's exact model.

It computes what ``safeoc.tabular.soc`` computes, line for line and draw for draw (see that
module's docstring for the equations and the order of random draws); the tests check that both
give the same tables from the same seed. Each trial is one call of a ``nogil`` compiled function
on its own ``numpy.random.Generator`` (Numba draws from the same bit generator as NumPy); trials
are spread over threads, so they run on all cores.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np

from safeoc.envs.model import TabularModel
from safeoc.tabular.soc import METRIC_NAMES, SOCConfig, SOCTables

N_METRICS = len(METRIC_NAMES)


@dataclass(frozen=True)
class CompiledModel:
    """The model as the engine reads it: cumulative distributions and reward std."""

    start_cdf: np.ndarray
    next_cdf: np.ndarray
    reward_mean: np.ndarray
    reward_std: np.ndarray
    terminal: np.ndarray
    frozen: np.ndarray

    @classmethod
    def from_model(cls, model: TabularModel, frozen: np.ndarray | None = None) -> CompiledModel:
        n_s = model.n_states
        frozen_mask = np.zeros(n_s, dtype=np.bool_) if frozen is None else np.asarray(frozen)
        return cls(
            start_cdf=np.cumsum(model.start),
            next_cdf=np.ascontiguousarray(np.cumsum(model.P, axis=2)),
            reward_mean=np.ascontiguousarray(model.reward_mean, dtype=np.float64),
            reward_std=np.ascontiguousarray(np.sqrt(model.reward_var)),
            terminal=np.ascontiguousarray(model.terminal, dtype=np.bool_),
            frozen=np.ascontiguousarray(frozen_mask, dtype=np.bool_),
        )


@numba.njit(cache=True, nogil=True)
def _softmax(x, temperature, out):
    m = x[0]
    for i in range(1, x.shape[0]):
        m = max(m, x[i])
    total = 0.0
    for i in range(x.shape[0]):
        out[i] = math.exp((x[i] - m) / temperature)
        total += out[i]
    for i in range(x.shape[0]):
        out[i] = out[i] / total


@numba.njit(cache=True, nogil=True)
def _sigmoid(x):
    if x >= 0.0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


@numba.njit(cache=True, nogil=True)
def cdf_index(cdf, u):
    x = u * cdf[cdf.shape[0] - 1]
    i = 0
    while i < cdf.shape[0] - 1 and cdf[i] <= x:
        i += 1
    return i


@numba.njit(cache=True, nogil=True)
def _draw(probs, u, cdf):
    total = 0.0
    for i in range(probs.shape[0]):
        total += probs[i]
        cdf[i] = total
    return cdf_index(cdf[: probs.shape[0]], u)


@numba.njit(cache=True, nogil=True)
def _policies_at(theta, s, temperature, out):
    for w in range(theta.shape[1]):
        _softmax(theta[s, w], temperature, out[w])


@numba.njit(cache=True, nogil=True)
def _option_values(table, p_sa, s, out):
    for w in range(p_sa.shape[0]):
        out[w] = _dot(p_sa[w], table[s, w])


@numba.njit(cache=True, nogil=True)
def _dot(x, y):
    acc = 0.0
    for i in range(x.shape[0]):
        acc += x[i] * y[i]
    return acc


@numba.njit(cache=True, nogil=True)
def _second_moments(Q, sigma, p_sa, s, out):
    for w in range(p_sa.shape[0]):
        acc = 0.0
        for a in range(p_sa.shape[1]):
            acc += p_sa[w, a] * (sigma[s, w, a] + Q[s, w, a] * Q[s, w, a])
        out[w] = acc


@numba.njit(cache=True, nogil=True)
def _true_weight(x, x2, discount, reward_sum, q0, psi0):
    return discount * x * (1.0 + 2.0 * psi0 * (q0 - reward_sum)) - psi0 * discount**2 * x2


@numba.njit(cache=True, nogil=True)
def _step(
    theta,
    nu,
    kappa,
    Q,
    sigma,
    psi,
    hyper,
    modes,
    s,
    w,
    a,
    r,
    s2,
    terminal,
    chosen,
    ctx,
    p_a,
    p_next,
    p_w,
    q_n,
    s_n,
    m_n,
    scratch,
):
    """One step of Algorithm 1 (see soc.algorithm1_step). ``p_a`` holds pi(.|s,w) on entry;
    ``modes`` = (expected bootstrap, total sigma target, true gradient); ``ctx`` = (t, gamma^t,
    C_t, Q(z0), psi(z0)).

    Only the rows of state s change before the nu update, so the policies and option values at
    s2 are recomputed for it only when s2 == s; the numbers are those of the readable learner.
    """
    gamma, T = hyper[0], hyper[1]
    alpha_q, alpha_sigma, alpha_theta, alpha_nu, alpha_kappa = (
        hyper[2],
        hyper[3],
        hyper[4],
        hyper[5],
        hyper[6],
    )
    expected, total, true = modes[0], modes[1], modes[2]
    t, discount, reward_sum, q0, psi0 = int(ctx[0]), ctx[1], ctx[2], ctx[3], ctx[4]
    u_q = 0.0
    u_sigma = 0.0
    if not terminal:
        b = _sigmoid(nu[s2, w])
        _policies_at(theta, s2, T, p_next)
        _option_values(Q, p_next, s2, q_n)
        _option_values(sigma, p_next, s2, s_n)
        _softmax(kappa[s2], T, p_w)
        if expected:
            q_switch = _dot(p_w, q_n)
            sigma_switch = _dot(p_w, s_n)
        else:
            q_switch = q_n.max()
            sigma_switch = s_n.min()
        u_q = (1.0 - b) * q_n[w] + b * q_switch
        if total:
            _second_moments(Q, sigma, p_next, s2, m_n)
            u_sigma = (1.0 - b) * m_n[w] + b * _dot(p_w, m_n) - u_q * u_q
        else:
            u_sigma = (1.0 - b) * s_n[w] + b * sigma_switch
    delta = r + gamma * u_q - Q[s, w, a]
    delta_bar = delta * delta + gamma * gamma * u_sigma - sigma[s, w, a]
    Q[s, w, a] += alpha_q * delta
    sigma[s, w, a] += alpha_sigma * delta_bar

    if true:
        weight = _true_weight(
            Q[s, w, a], sigma[s, w, a] + Q[s, w, a] ** 2, discount, reward_sum, q0, psi0
        )
    else:
        weight = Q[s, w, a] - psi[s, w] * sigma[s, w, a]
    for b_ in range(p_a.shape[0]):
        grad = (1.0 if b_ == a else 0.0) - p_a[b_]
        theta[s, w, b_] += alpha_theta * (grad / T) * weight

    if not terminal:
        if s2 == s:
            _policies_at(theta, s2, T, p_next)
            _option_values(Q, p_next, s2, q_n)
            _option_values(sigma, p_next, s2, s_n)
        if true:
            if s2 == s:
                _second_moments(Q, sigma, p_next, s2, m_n)
            d1 = discount * gamma
            c1 = reward_sum + discount * r
            advantage = _true_weight(q_n[w], m_n[w], d1, c1, q0, psi0) - _true_weight(
                _dot(p_w, q_n), _dot(p_w, m_n), d1, c1, q0, psi0
            )
        else:
            advantage = (q_n[w] - _dot(p_w, q_n)) - psi[s2, w] * (s_n[w] - _dot(p_w, s_n))
        b = _sigmoid(nu[s2, w])
        nu[s2, w] -= alpha_nu * b * (1.0 - b) * advantage

    if chosen:
        _softmax(theta[s, w], T, p_a)
        q_sw = _dot(p_a, Q[s, w])
        if true:
            second_sw = 0.0
            for b_ in range(p_a.shape[0]):
                second_sw += p_a[b_] * (sigma[s, w, b_] + Q[s, w, b_] ** 2)
            if t == 0:
                weight = q_sw - psi0 * (second_sw - q_sw * q_sw)
            else:
                weight = _true_weight(q_sw, second_sw, discount, reward_sum, q0, psi0)
        else:
            weight = q_sw - psi[s, w] * _dot(p_a, sigma[s, w])
        _softmax(kappa[s], T, scratch)
        for v in range(p_w.shape[0]):
            grad = (1.0 if v == w else 0.0) - scratch[v]
            kappa[s, v] += alpha_kappa * (grad / T) * weight
    return delta


@numba.njit(cache=True, nogil=True)
def run_trial(
    rng,
    theta,
    nu,
    kappa,
    Q,
    sigma,
    psi,
    start_cdf,
    next_cdf,
    reward_mean,
    reward_std,
    terminal,
    frozen,
    hyper,
    modes,
    episodes,
    max_steps,
    metrics,
):
    """Run ``episodes`` episodes of Algorithm 1 on one trial's tables; fill ``metrics``.

    ``modes`` = (expected bootstrap, total sigma target, true gradient, kappa at start).
    """
    n_options, n_actions = theta.shape[1], theta.shape[2]
    gamma, T = hyper[0], hyper[1]
    p_a = np.empty(n_actions)
    p_next = np.empty((n_options, n_actions))
    p_w = np.empty(n_options)
    q_n = np.empty(n_options)
    s_n = np.empty(n_options)
    m_n = np.empty(n_options)
    scratch = np.empty(max(n_options, n_actions))
    ctx = np.zeros(5)
    steps = 0
    for e in range(episodes):
        s = cdf_index(start_cdf, rng.random())
        _softmax(kappa[s], T, p_w)
        w = _draw(p_w, rng.random(), scratch)
        chosen = modes[3]
        _softmax(theta[s, w], T, p_a)
        ctx[0] = 0.0
        ctx[1] = 1.0
        ctx[2] = 0.0
        ctx[3] = _dot(p_a, Q[s, w])
        ctx[4] = psi[s, w]
        total = 0.0
        abs_td = 0.0
        switches = 0
        frozen_steps = 0
        t = 0
        while t < max_steps:
            _softmax(theta[s, w], T, p_a)
            a = _draw(p_a, rng.random(), scratch)
            s2 = cdf_index(next_cdf[s, a], rng.random())
            r = reward_mean[s, a, s2]
            std = reward_std[s, a, s2]
            if std > 0.0:
                r += std * rng.standard_normal()
            done = terminal[s2]
            delta = _step(
                theta,
                nu,
                kappa,
                Q,
                sigma,
                psi,
                hyper,
                modes,
                s,
                w,
                a,
                r,
                s2,
                done,
                chosen,
                ctx,
                p_a,
                p_next,
                p_w,
                q_n,
                s_n,
                m_n,
                scratch,
            )
            ctx[2] += ctx[1] * r
            ctx[1] *= gamma
            total += r
            abs_td += abs(delta)
            if frozen[s2]:
                frozen_steps += 1
            t += 1
            ctx[0] = t
            if done or t == max_steps:
                break
            chosen = rng.random() < _sigmoid(nu[s2, w])
            if chosen:
                _softmax(kappa[s2], T, p_w)
                w2 = _draw(p_w, rng.random(), scratch)
                if w2 != w:
                    switches += 1
                w = w2
            s = s2
        metrics[e, 0] = total
        metrics[e, 1] = ctx[2]
        metrics[e, 2] = t
        metrics[e, 3] = abs_td
        metrics[e, 4] = switches
        metrics[e, 5] = frozen_steps
        steps += t
    return steps


def hyper_array(cfg: SOCConfig) -> np.ndarray:
    """The float hyperparameters in the order ``_step`` reads them."""
    return np.array(
        [
            cfg.gamma,
            cfg.temperature,
            cfg.alpha_q,
            cfg.alpha_sigma,
            cfg.alpha_theta,
            cfg.alpha_nu,
            cfg.alpha_kappa,
        ],
        dtype=np.float64,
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
    hyper = hyper_array(cfg)
    modes = np.array(
        [
            cfg.bootstrap == "expected",
            cfg.sigma_target == "total",
            cfg.gradient == "true",
            cfg.kappa_at_start,
        ],
        dtype=np.bool_,
    )

    def one(i: int) -> int:
        return int(
            run_trial(
                rngs[i],
                tables.theta[i],
                tables.nu[i],
                tables.kappa[i],
                tables.Q[i],
                tables.sigma[i],
                np.ascontiguousarray(psi_all[i]),
                model.start_cdf,
                model.next_cdf,
                model.reward_mean,
                model.reward_std,
                model.terminal,
                model.frozen,
                hyper,
                modes,
                episodes,
                max_steps,
                metrics[i],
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
