"""The exact model of a finite MDP as arrays, shared by the learners and the exact evaluator."""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np


@dataclass(frozen=True)
class TabularModel:
    """A finite MDP with random rewards, as dense arrays.

    Attributes:
        P: transition tensor ``P[s, a, s'] = Pr(S_{t+1}=s' | S_t=s, A_t=a)``, shape (S, A, S).
        reward_mean: ``E[R_{t+1} | s, a, s']``, shape (S, A, S).
        reward_var: ``Var[R_{t+1} | s, a, s']``, shape (S, A, S). Rewards are sampled as
            Normal(mean, sqrt(var)) by the fast engine (exact for the frozen four rooms).
        terminal: ``terminal[s]`` is True where an episode ends on arrival, shape (S,).
        start: start distribution over states, shape (S,).
        observation: the environment's observation of each model state, shape (S,) (None:
            the identity); a model may hold terminal copies of observations.
        notes: what the model estimated rather than read (shown to the user).
        reward_values, reward_probs: the reward's outcomes given (s, a, s') and their
            probabilities, shape (S, A, S, K) each (unused entries have probability 0). None:
            the reward is Normal(reward_mean, reward_var), as the frozen four rooms declares.
    """

    P: np.ndarray
    reward_mean: np.ndarray
    reward_var: np.ndarray
    terminal: np.ndarray
    start: np.ndarray
    observation: np.ndarray | None = None
    notes: tuple[str, ...] = ()
    reward_values: np.ndarray | None = None
    reward_probs: np.ndarray | None = None

    def __post_init__(self) -> None:
        n_s, _, n_s2 = self.P.shape
        if n_s != n_s2:
            raise ValueError(f"P must have shape (S, A, S), got {self.P.shape}")
        for name in ("reward_mean", "reward_var"):
            if getattr(self, name).shape != self.P.shape:
                raise ValueError(f"{name} must have shape {self.P.shape}")
        if self.terminal.shape != (n_s,) or self.start.shape != (n_s,):
            raise ValueError("terminal and start must have shape (S,)")
        if not np.allclose(self.P.sum(axis=2), 1.0):
            raise ValueError("every row P[s, a, :] must sum to 1")
        if not np.isclose(self.start.sum(), 1.0):
            raise ValueError("start must sum to 1")
        for name in ("P", "reward_mean", "reward_var", "start"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"the model's {name} holds NaN or infinite values")
        if (self.reward_values is None) != (self.reward_probs is None):
            raise ValueError("reward_values and reward_probs come together")
        if self.reward_probs is not None:
            if self.reward_probs.shape[:3] != self.P.shape or (
                self.reward_values.shape != self.reward_probs.shape
            ):
                raise ValueError(f"reward outcomes must have shape {self.P.shape} + (K,)")
            totals = self.reward_probs.sum(axis=3)
            if not np.allclose(totals[self.P > 0], 1.0) or (self.reward_probs < 0).any():
                raise ValueError("the reward outcomes of every (s, a, s') must sum to 1")

    def reward_draws(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """How learners and roll-outs draw R given (s, a, s'): outcome values and cumulative
        probabilities (S, A, S, K), the number of outcomes (S, A, S) and the std of Normal noise
        added after (S, A, S): one outcome of value ``reward_mean`` plus Normal noise for a
        Gaussian model, the outcomes without noise otherwise."""
        if self.reward_values is None:
            values = self.reward_mean[..., None].astype(np.float64)
            return (
                values,
                np.ones_like(values),
                np.ones(self.P.shape, np.int64),
                np.sqrt(self.reward_var),
            )
        count = np.maximum((self.reward_probs > 0).sum(axis=3), 1).astype(np.int64)
        return (
            np.ascontiguousarray(self.reward_values, dtype=np.float64),
            np.ascontiguousarray(np.cumsum(self.reward_probs, axis=3)),
            count,
            np.zeros(self.P.shape),
        )

    @property
    def n_states(self) -> int:
        return int(self.P.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.P.shape[1])

    def expected_reward(self) -> np.ndarray:
        """r(s, a) = sum_{s'} P(s'|s,a) E[R | s, a, s'], shape (S, A)."""
        return np.einsum("ijk,ijk->ij", self.P, self.reward_mean)


START_RESETS = 1000  # resets that estimate a start distribution the environment does not give


def model_from_toy_text(env: gym.Env) -> TabularModel:
    """Build the model of a Gymnasium toy-text env from its ``P[s][a] = [(p, s', r, done)]`` dict.

    An episode ends on a transition, not in a state: an outcome with ``done`` leads to a terminal
    copy of s' (states S, S+1, ... in the order of first appearance; ``observation`` maps every
    model state to the env's observation), and one without leads to s' itself, so a state that
    some transitions end in and others pass through keeps both meanings. Several entries with
    the same destination and different rewards become one entry with the mixture's reward mean
    and variance. The start distribution is the env's ``initial_state_distrib`` when it has one,
    else the frequencies of ``START_RESETS`` seeded resets (said in ``notes``).
    """
    base = env.unwrapped
    table = base.P
    n_obs, n_a = base.observation_space.n, base.action_space.n
    copies: dict[int, int] = {}  # observation -> index of its terminal copy
    outcomes = []
    for s in range(n_obs):
        for a in range(n_a):
            for p, s2, r, done in table[s][a]:
                if done and p > 0:
                    copies.setdefault(int(s2), n_obs + len(copies))
                    outcomes.append((s, a, copies[int(s2)], float(p), float(r)))
                else:
                    outcomes.append((s, a, int(s2), float(p), float(r)))
    n_s = n_obs + len(copies)
    P = np.zeros((n_s, n_a, n_s))
    first = np.zeros((n_s, n_a, n_s))
    for s, a, s2, p, r in outcomes:
        P[s, a, s2] += p
        first[s, a, s2] += p * r
    reached = np.where(P > 0, P, 1.0)
    mean = np.where(P > 0, first / reached, 0.0)
    # sum of p (r - mean)^2, each term squared after sqrt(p) so that large rewards do not overflow
    spread = np.zeros((n_s, n_a, n_s))
    for s, a, s2, p, r in outcomes:
        spread[s, a, s2] += (np.sqrt(p) * (r - mean[s, a, s2])) ** 2
    var = np.where(P > 0, spread / reached, 0.0)
    terminal = np.zeros(n_s, dtype=bool)
    terminal[n_obs:] = True
    for copy in range(n_obs, n_s):  # absorbing, with no reward
        P[copy] = 0.0
        P[copy, :, copy] = 1.0
    values, probs = reward_outcomes(outcomes, P)
    observation = np.concatenate([np.arange(n_obs), np.array(sorted(copies, key=copies.get))])
    start, notes = toy_text_start(env, n_obs)
    return TabularModel(
        P=P,
        reward_mean=mean,
        reward_var=var,
        terminal=terminal,
        start=np.concatenate([start, np.zeros(len(copies))]),
        observation=observation.astype(np.int64),
        notes=notes,
        reward_values=values,
        reward_probs=probs,
    )


def reward_outcomes(
    outcomes: list[tuple[int, int, int, float, float]], P: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rewards of each (s, a, s') and their probabilities given (s, a, s'), as
    (S, A, S, K) arrays; a terminal copy's own rows get the outcome 0."""
    by_destination: dict[tuple[int, int, int], dict[float, float]] = {}
    for s, a, s2, p, r in outcomes:
        if p > 0:
            cell = by_destination.setdefault((s, a, s2), {})
            cell[r] = cell.get(r, 0.0) + p
    width = max((len(cell) for cell in by_destination.values()), default=1)
    values = np.zeros((*P.shape, width))
    probs = np.zeros((*P.shape, width))
    probs[..., 0] = (P > 0) & (probs.sum(axis=3) == 0)
    for (s, a, s2), cell in by_destination.items():
        rewards = sorted(cell)
        values[s, a, s2, : len(rewards)] = rewards
        probs[s, a, s2, :] = 0.0
        probs[s, a, s2, : len(rewards)] = [cell[r] / P[s, a, s2] for r in rewards]
    return values, probs


def toy_text_start(env: gym.Env, n_obs: int) -> tuple[np.ndarray, tuple[str, ...]]:
    """The start distribution over observations: ``initial_state_distrib``, or estimated."""
    base = env.unwrapped
    if hasattr(base, "initial_state_distrib"):
        return np.asarray(base.initial_state_distrib, dtype=float), ()
    name = env.spec.id if env.spec is not None else type(base).__name__
    counts = np.zeros(n_obs)
    for seed in range(START_RESETS):
        reset = env.reset(seed=seed)
        if not isinstance(reset, tuple) or not 0 <= int(reset[0]) < n_obs:
            raise ValueError(
                f"{name} gives no initial_state_distrib and its reset() returns no observation "
                f"in [0, {n_obs}): the start distribution cannot be known"
            )
        counts[int(reset[0])] += 1
    note = (
        f"{name} gives no initial_state_distrib: start distribution estimated from "
        f"{START_RESETS} resets ({np.count_nonzero(counts)} start states)"
    )
    return counts / counts.sum(), (note,)


def tabular_model(env: gym.Env) -> TabularModel:
    """The exact model of ``env``: its own ``model()`` if it has one, else its toy-text table.

    Raises:
        ValueError: if the env has neither (its model cannot be known exactly).
    """
    base = env.unwrapped
    if hasattr(base, "model") and callable(base.model):
        return base.model()
    if hasattr(base, "P") and isinstance(base.P, dict):
        return model_from_toy_text(env)
    raise ValueError(
        f"environment {env.spec.id if env.spec else type(base).__name__!r} exposes no exact model "
        "(neither a model() method nor a toy-text P table)"
    )


def random_model(
    n_states: int,
    n_actions: int,
    rng: np.random.Generator,
    n_terminal: int = 1,
    reward_std: float = 1.0,
) -> TabularModel:
    """A random MDP for tests: dense Dirichlet transitions, Normal rewards with random means and
    variances, the last ``n_terminal`` states terminal, uniform start over the others."""
    P = rng.dirichlet(np.ones(n_states), size=(n_states, n_actions))
    terminal = np.zeros(n_states, dtype=bool)
    terminal[n_states - n_terminal :] = True
    mean = rng.normal(0.0, 1.0, size=P.shape)
    var = (reward_std * rng.uniform(0.0, 1.0, size=P.shape)) ** 2
    for s in np.flatnonzero(terminal):
        P[s] = 0.0
        P[s, :, s] = 1.0
        mean[s] = 0.0
        var[s] = 0.0
    start = (~terminal).astype(float) / (~terminal).sum()
    return TabularModel(P=P, reward_mean=mean, reward_var=var, terminal=terminal, start=start)
