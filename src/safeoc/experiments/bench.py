"""Speed benchmarks, run by ``safeoc bench`` and the scripts in ``benchmarks/``."""

from __future__ import annotations

import json
import os
import time
import tracemalloc
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import safeoc  # noqa: F401  (registers the environments)
from safeoc.envs.model import TabularModel
from safeoc.tabular.engine import CompiledModel, compile_engine, run_trials
from safeoc.tabular.soc import (
    ModelSampler,
    SOCConfig,
    SOCTables,
    psi_table,
    run_episode,
    trial_generators,
)

BENCH_ENV = "safeoc/FrozenFourRooms-v0"


def plain_steps_per_second(cfg: SOCConfig, seconds: float, max_steps: int = 500) -> float:
    """Agent steps per second of the readable learner (``soc.run_episode``, one trial) over
    ``seconds``."""
    env = gym.make(BENCH_ENV).unwrapped
    model = env.model()
    tables = SOCTables.initial(model.n_states, model.n_actions, cfg)
    psi = psi_table(cfg.psi, model.n_states, cfg.n_options)
    sampler, rng = ModelSampler(model), trial_generators(0, 1)[0]
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        steps += int(run_episode(tables, psi, cfg, sampler, rng, max_steps, env.frozen_states)[2])
    return steps / (time.perf_counter() - start)


def minimal_loop(
    model: TabularModel,
    cfg: SOCConfig,
    rng: np.random.Generator,
    episodes: int,
    seconds: float = float("inf"),
    max_steps: int = 500,
) -> tuple[dict[str, np.ndarray], int]:
    """A minimal per-step Python loop of Algorithm 1 (greedy bootstrap, Theorems 2-4, one
    trial), written apart from the library as a user would write it first, recomputing every
    policy it reads; it draws in the readable learner's order. Runs ``episodes`` episodes or
    until ``seconds`` have passed; returns the tables and the number of agent steps."""
    m = model
    n_s, n_a, n_w = m.n_states, m.n_actions, cfg.n_options
    T, g, psi = cfg.temperature, cfg.gamma, cfg.psi
    theta, Q, var = np.zeros((n_s, n_w, n_a)), np.zeros((n_s, n_w, n_a)), np.zeros((n_s, n_w, n_a))
    nu, kappa = np.zeros((n_s, n_w)), np.zeros((n_s, n_w))
    reward_std = np.sqrt(m.reward_var)

    def soft(x: np.ndarray) -> np.ndarray:
        e = np.exp((x - x.max()) / T)
        return e / e.sum()

    def pick(p: np.ndarray) -> int:
        c = np.cumsum(p)
        return min(int(np.searchsorted(c, rng.random() * c[-1], side="right")), len(p) - 1)

    def option_values(s: int) -> tuple[np.ndarray, np.ndarray]:
        pis = [soft(theta[s, v]) for v in range(n_w)]
        return np.array([pis[v] @ Q[s, v] for v in range(n_w)]), np.array(
            [pis[v] @ var[s, v] for v in range(n_w)]
        )

    steps, start = 0, time.perf_counter()
    for _ in range(episodes):
        if time.perf_counter() - start > seconds:
            break
        s = pick(m.start)
        w, chosen = pick(soft(kappa[s])), False
        for t in range(1, max_steps + 1):
            p = soft(theta[s, w])
            a = pick(p)
            s2 = pick(m.P[s, a])
            r = m.reward_mean[s, a, s2]
            if reward_std[s, a, s2] > 0:
                r += reward_std[s, a, s2] * rng.standard_normal()
            u_q = u_var = 0.0
            if not m.terminal[s2]:
                b = 1.0 / (1.0 + np.exp(-nu[s2, w]))
                q2, v2 = option_values(s2)
                u_q, u_var = (1 - b) * q2[w] + b * q2.max(), (1 - b) * v2[w] + b * v2.min()
            delta = r + g * u_q - Q[s, w, a]
            Q[s, w, a] += cfg.alpha_q * delta
            var[s, w, a] += cfg.alpha_sigma * (delta**2 + g * g * u_var - var[s, w, a])
            theta[s, w] += (
                cfg.alpha_theta * (np.eye(n_a)[a] - p) / T * (Q[s, w, a] - psi * var[s, w, a])
            )
            if not m.terminal[s2]:
                q2, v2 = option_values(s2)
                mu2, b = soft(kappa[s2]), 1.0 / (1.0 + np.exp(-nu[s2, w]))
                advantage = (q2[w] - mu2 @ q2) - psi * (v2[w] - mu2 @ v2)
                nu[s2, w] -= cfg.alpha_nu * b * (1 - b) * advantage
            if chosen:
                pw = soft(theta[s, w])
                weight = pw @ Q[s, w] - psi * (pw @ var[s, w])
                kappa[s] += cfg.alpha_kappa * (np.eye(n_w)[w] - soft(kappa[s])) / T * weight
            steps += 1
            if m.terminal[s2] or t == max_steps:
                break
            chosen = rng.random() < 1.0 / (1.0 + np.exp(-nu[s2, w]))
            if chosen:
                w = pick(soft(kappa[s2]))
            s = s2
    return {"theta": theta, "nu": nu, "kappa": kappa, "Q": Q, "sigma": var}, steps


def minimal_loop_steps_per_second(cfg: SOCConfig, seconds: float) -> float:
    """Agent steps per second of ``minimal_loop`` on the benchmark's environment."""
    model = gym.make(BENCH_ENV).unwrapped.model()
    start = time.perf_counter()
    _, steps = minimal_loop(model, cfg, trial_generators(0, 1)[0], 10**9, seconds)
    return steps / (time.perf_counter() - start)


def engine_run(
    cfg: SOCConfig, trials: int, episodes: int, workers: int | None, max_steps: int = 500
) -> tuple[int, float]:
    """Steps and seconds of the compiled engine running ``trials`` x ``episodes`` from scratch."""
    env = gym.make(BENCH_ENV).unwrapped
    model = env.model()
    compiled = CompiledModel.from_model(model, env.frozen_states)
    tables = SOCTables.initial(model.n_states, model.n_actions, cfg, trials=trials)
    psi = psi_table(cfg.psi, model.n_states, cfg.n_options)
    rngs = trial_generators(0, trials)
    start = time.perf_counter()
    _, steps = run_trials(tables, psi, cfg, compiled, rngs, episodes, max_steps, workers)
    return steps, time.perf_counter() - start


def peak_memory_mib(cfg: SOCConfig, trials: int, episodes: int) -> float:
    """Peak traced allocation (MiB) of a run of ``trials`` trials (tables, metrics, model)."""
    tracemalloc.start()
    engine_run(cfg, trials, episodes, workers=None)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def tabular_speed(
    trials: int = 50,
    episodes: int = 300,
    plain_seconds: float = 10.0,
    workers: int | None = None,
    repeats: int = 3,
    echo: Callable[[str], None] = print,
) -> dict[str, float]:
    """Agent steps per second of the engine (best of ``repeats`` runs from scratch), the
    readable learner and a minimal Python loop of Algorithm 1, timed in this one call; print
    both ratios and a JSON last line."""
    cfg = SOCConfig(psi=0.1)
    compile_s = compile_engine()
    echo(f"engine compile (or cache load): {compile_s:.2f} s")
    runs = [engine_run(cfg, trials, episodes, workers) for _ in range(repeats)]
    steps, seconds = min(runs, key=lambda run: run[1])
    engine_rate = steps / seconds
    echo(
        f"engine: {trials} trials x {episodes} episodes on {BENCH_ENV}, {steps} steps in "
        f"{seconds:.2f} s (best of {repeats}) = {engine_rate:,.0f} steps/s "
        f"({workers or os.cpu_count()} threads)"
    )
    readable_rate = plain_steps_per_second(cfg, plain_seconds)
    echo(f"readable learner (safeoc.tabular.soc, 1 trial): {readable_rate:,.0f} steps/s")
    minimal_rate = minimal_loop_steps_per_second(cfg, plain_seconds)
    echo(f"minimal Python loop of Algorithm 1 (1 trial): {minimal_rate:,.0f} steps/s")
    memory = peak_memory_mib(cfg, 1000, 50)
    echo(f"peak memory of 1000 trials x 50 episodes: {memory:.1f} MiB")
    result = {
        "engine_steps_per_s": round(engine_rate, 1),
        "readable_steps_per_s": round(readable_rate, 1),
        "minimal_loop_steps_per_s": round(minimal_rate, 1),
        "ratio_to_minimal_loop": round(engine_rate / minimal_rate, 1),
        "ratio_to_readable": round(engine_rate / readable_rate, 1),
        "compile_s": round(compile_s, 3),
        "memory_1000_trials_mib": round(memory, 1),
        "threads": workers or os.cpu_count() or 1,
    }
    echo(
        f"engine / minimal loop: {result['ratio_to_minimal_loop']}x; "
        f"engine / readable learner: {result['ratio_to_readable']}x"
    )
    echo(json.dumps(result))
    return result


if __name__ == "__main__":
    tabular_speed()
