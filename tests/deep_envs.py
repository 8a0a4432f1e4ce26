"""Small environments with a known model and one-hot observations, for the deep-agent tests.

``ModelEnv`` samples a ``TabularModel`` (Normal rewards with the model's mean and variance),
shows the state as a one-hot ``Box`` observation, truncates after ``max_steps`` steps when
given, and logs every transition it makes, so tests can rebuild a rollout without trusting the
agent's own records.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from safeoc.envs.model import TabularModel


class ModelEnv(gym.Env):
    """A finite MDP from its model, with one-hot observations."""

    def __init__(self, model: TabularModel, max_steps: int | None = None) -> None:
        self._model = model
        self.max_steps = max_steps
        n = model.n_states
        self.observation_space = gym.spaces.Box(0.0, 1.0, (n,), dtype=np.float64)
        self.action_space = gym.spaces.Discrete(model.n_actions)
        self.log: list[tuple[int, int, float, int, bool, bool]] = []
        self.s, self.t = 0, 0

    def model(self) -> TabularModel:
        return self._model

    def onehot(self) -> np.ndarray:
        x = np.zeros(self._model.n_states)
        x[self.s] = 1.0
        return x

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.s = int(self.np_random.choice(self._model.n_states, p=self._model.start))
        self.t = 0
        return self.onehot(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        m, s, a = self._model, self.s, int(action)
        s2 = int(self.np_random.choice(m.n_states, p=m.P[s, a]))
        r = float(m.reward_mean[s, a, s2])
        if m.reward_var[s, a, s2] > 0:
            r += float(np.sqrt(m.reward_var[s, a, s2]) * self.np_random.standard_normal())
        self.t += 1
        terminated = bool(m.terminal[s2])
        truncated = self.max_steps is not None and self.t >= self.max_steps
        self.log.append((s, a, r, s2, terminated, truncated))
        self.s = s2
        return self.onehot(), r, terminated, truncated, {}


def chain_model() -> TabularModel:
    """States 0..3 on a line, start 0, terminal 3; action 0 moves right, action 1 stays; fixed
    rewards R[s, a]."""
    n_s, n_a = 4, 2
    P = np.zeros((n_s, n_a, n_s))
    R = np.array([[1.0, -0.5], [2.0, 0.25], [-1.5, 0.75], [0.0, 0.0]])
    mean = np.zeros_like(P)
    for s in range(3):
        P[s, 0, s + 1], P[s, 1, s] = 1.0, 1.0
        mean[s, 0, s + 1], mean[s, 1, s] = R[s, 0], R[s, 1]
    P[3, :, 3] = 1.0
    start = np.array([1.0, 0.0, 0.0, 0.0])
    terminal = np.array([False, False, False, True])
    return TabularModel(P, mean, np.zeros_like(P), terminal, start)


def noisy_chain_model(noise: float = 1.0) -> TabularModel:
    """States 0..4, terminal 4, start uniform over 0..2. Action 0 moves right w.p. 0.8 (else
    stays) with reward N(1, 1); action 1 moves right or left w.p. 1/2 with reward N(0, 2^2)
    to the right and N(-0.5, 0.5^2) to the left. ``noise`` multiplies the reward variances."""
    n_s, n_a = 5, 2
    P = np.zeros((n_s, n_a, n_s))
    mean, var = np.zeros_like(P), np.zeros_like(P)
    for s in range(4):
        P[s, 0, s + 1] += 0.8
        P[s, 0, s] += 0.2
        mean[s, 0, [s, s + 1]], var[s, 0, [s, s + 1]] = 1.0, 1.0
        left = max(s - 1, 0)
        P[s, 1, s + 1] += 0.5
        P[s, 1, left] += 0.5
        mean[s, 1, s + 1], var[s, 1, s + 1] = 0.0, 4.0
        mean[s, 1, left], var[s, 1, left] = -0.5, 0.25
    P[4, :, 4] = 1.0
    start = np.array([1.0, 1.0, 1.0, 0.0, 0.0]) / 3
    terminal = np.array([False, False, False, False, True])
    return TabularModel(P, mean, noise * var, terminal, start)


def safe_or_noisy_model(noisy_mean: float = 1.5, noisy_var: float = 9.0) -> TabularModel:
    """From state 0, action 0 enters the safe corridor (state 1), action 1 the noisy one (state
    2); leaving the safe corridor pays 1, the noisy one N(noisy_mean, noisy_var); 3 is terminal."""
    P = np.zeros((4, 2, 4))
    mean, var = np.zeros_like(P), np.zeros_like(P)
    P[0, 0, 1], P[0, 1, 2] = 1.0, 1.0
    P[1, :, 3], P[2, :, 3] = 1.0, 1.0
    mean[1, :, 3] = 1.0
    mean[2, :, 3], var[2, :, 3] = noisy_mean, noisy_var
    P[3, :, 3] = 1.0
    start = np.array([1.0, 0.0, 0.0, 0.0])
    terminal = np.array([False, False, False, True])
    return TabularModel(P, mean, var, terminal, start)


ENVS = {
    "safeoc_test/Chain-v0": lambda: ModelEnv(chain_model(), max_steps=4),
    "safeoc_test/NoisyChain-v0": lambda: ModelEnv(noisy_chain_model()),
    "safeoc_test/QuietChain-v0": lambda: ModelEnv(noisy_chain_model(noise=0.05)),
    "safeoc_test/SafeOrNoisy-v0": lambda: ModelEnv(safe_or_noisy_model()),
}
for env_id, creator in ENVS.items():
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=creator, disable_env_checker=True)
