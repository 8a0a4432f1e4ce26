"""One acting step of the option policy in every environment, two ways.

``act_reference`` is the readable NumPy form, for any heads' outputs; ``act_compiled`` is the
same step as one Numba kernel after the network's forward pass (``networks.NumpyHeads``), which
the rollout uses: a step of the 2-option Hopper policy takes ~15 microseconds instead of ~45.
Both draw the same numbers from the same generator in the same order, so they take the same
decisions (``tests/test_deep.py::test_compiled_acting_equals_the_reference``):

    option terminates w.p. beta_w(s) (always at an episode start; never with one option),
    w ~ mu(. | s) where it did, a ~ pi(. | s, w), and the moments V, sigma_V of the choice.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import numpy as np

from safeoc.returns import mixture_moments

if TYPE_CHECKING:
    from safeoc.deep.networks import NumpyHeads

HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def softmax(x: np.ndarray) -> np.ndarray:
    """Row-wise softmax."""
    z = np.exp(x - x.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


def act_reference(
    h: dict[str, np.ndarray],
    std: np.ndarray | None,
    option: np.ndarray,
    episode_start: np.ndarray,
    rng: np.random.Generator,
    terminate: bool,
) -> dict[str, np.ndarray]:
    """The step from the heads' outputs ``h`` at the observations; ``std`` (W, A) is the
    Gaussian policies' std (``None`` for discrete actions), ``option`` the running options,
    ``terminate`` False with a single option (PPO: nothing terminates)."""
    rows = np.arange(len(option))
    beta = h["beta"][rows, option]
    chosen = episode_start.copy()
    if terminate:
        chosen |= rng.random(beta.shape) < beta
    mu = softmax(h["option_logits"])
    draw = (rng.random((len(rows), 1)) > np.cumsum(mu, axis=1)[:, :-1]).sum(axis=1)
    option = np.where(chosen, draw, option)
    out = h["pi_out"][rows, option]
    if std is None:
        p = softmax(out)
        action = (rng.random((len(rows), 1)) > np.cumsum(p, axis=1)[:, :-1]).sum(axis=1)
        logp_a = np.log(p[rows, action])
    else:
        noise = rng.standard_normal(out.shape)
        action = out + std[option] * noise
        logp_a = (-0.5 * noise**2 - np.log(std[option]) - HALF_LOG_2PI).sum(-1)
    v, sigma_v = mixture_moments(mu, h["q"], h["sigma"])
    return {
        "option": option,
        "chosen": chosen,
        "switch": chosen & ~episode_start,
        "logp_w": np.log(mu[rows, option]),
        "action": action,
        "logp_a": logp_a,
        "q": h["q"][rows, option],
        "sigma": h["sigma"][rows, option],
        "v": v,
        "sigma_v": sigma_v,
    }


def act_compiled(
    heads: NumpyHeads,
    option: np.ndarray,
    episode_start: np.ndarray,
    obs: np.ndarray,
    rng: np.random.Generator,
    terminate: bool,
    discrete: bool,
) -> dict[str, np.ndarray]:
    """``act_reference`` at ``obs`` with the heads of ``heads``: their forward pass in NumPy,
    every step after it as one compiled kernel."""
    n, W, A = obs.shape[0], heads.W, heads.A
    floats = np.empty((7, n))  # logp_w, logp_a, q, sigma, v, sigma_v, chosen
    new_option = np.empty(n, dtype=np.int64)
    action = np.empty((n, 0 if discrete else A))
    index = np.empty(n, dtype=np.int64)
    # The reference's draws, in its order (their number does not depend on the decisions).
    u_term = rng.random(n) if terminate else np.ones(n)
    u_option = rng.random(n)
    u_action = rng.random((n, 1)) if discrete else rng.standard_normal((n, A))
    _act_kernel(
        heads.raw(obs),
        option,
        episode_start,
        heads.std,
        W,
        A,
        discrete,
        u_term,
        u_option,
        u_action,
        floats,
        new_option,
        action,
        index,
    )
    chosen = floats[6] > 0.5
    return {
        "option": new_option,
        "chosen": chosen,
        "switch": chosen & ~episode_start,
        "logp_w": floats[0],
        "action": index if discrete else action,
        "logp_a": floats[1],
        "q": floats[2],
        "sigma": floats[3],
        "v": floats[4],
        "sigma_v": floats[5],
    }


@numba.njit(cache=True)
def _act_kernel(
    out,
    option,
    episode_start,
    std,
    W,
    A,
    discrete,
    u_term,
    u_option,
    u_action,
    floats,
    new_option,
    action,
    index,
):  # pragma: no cover - compiled
    # out: q | sigma (pre-softplus) | beta (pre-sigmoid) | option logits | pi, by row
    n = out.shape[0]
    mu = np.empty(W)
    for i in range(n):
        row = out[i]
        top = row[3 * W]
        for w in range(W):
            top = max(top, row[3 * W + w])
        total = 0.0
        for w in range(W):
            mu[w] = math.exp(row[3 * W + w] - top)
            total += mu[w]
        for w in range(W):
            mu[w] /= total
        beta = 1.0 / (1.0 + math.exp(-row[2 * W + option[i]]))
        chosen = episode_start[i] or u_term[i] < beta
        w_i = option[i]
        if chosen:
            w_i, c = 0, 0.0
            for w in range(W - 1):
                c += mu[w]
                if u_option[i] > c:
                    w_i += 1
        v, second = 0.0, 0.0
        for w in range(W):
            v += mu[w] * row[w]
        for w in range(W):
            s = row[W + w]
            sigma_w = max(s, 0.0) + math.log1p(math.exp(-abs(s)))
            second += mu[w] * (sigma_w + (row[w] - v) ** 2)
            if w == w_i:
                floats[3, i] = sigma_w
        new_option[i] = w_i
        floats[0, i] = math.log(mu[w_i])
        floats[2, i] = row[w_i]
        floats[4, i] = v
        floats[5, i] = second
        floats[6, i] = 1.0 if chosen else 0.0
    base = 4 * W
    if discrete:
        for i in range(n):
            row, start = out[i], base + new_option[i] * A
            top = row[start]
            for a in range(A):
                top = max(top, row[start + a])
            total = 0.0
            for a in range(A):
                total += math.exp(row[start + a] - top)
            u, c, a_i = u_action[i, 0], 0.0, 0
            for a in range(A - 1):
                c += math.exp(row[start + a] - top) / total
                if u > c:
                    a_i += 1
            index[i] = a_i
            floats[1, i] = row[start + a_i] - top - math.log(total)
    else:
        for i in range(n):
            row, start, logp = out[i], base + new_option[i] * A, 0.0
            for a in range(A):
                z = u_action[i, a]
                s = std[new_option[i], a]
                action[i, a] = row[start + a] + s * z
                logp += -0.5 * z * z - math.log(s) - HALF_LOG_2PI
            floats[1, i] = logp
