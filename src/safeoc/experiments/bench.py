"""Speed benchmarks, run by ``safeoc bench`` and the scripts in ``benchmarks/``."""

from __future__ import annotations

import json
import os
import time
import tracemalloc
from collections.abc import Callable

import gymnasium as gym

import safeoc  # noqa: F401  (registers the environments)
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
    """Agent steps per second of the readable per-step loop (one trial) over ``seconds``."""
    env = gym.make(BENCH_ENV).unwrapped
    model = env.model()
    tables = SOCTables.initial(model.n_states, model.n_actions, cfg)
    psi = psi_table(cfg.psi, model.n_states, cfg.n_options)
    sampler, rng = ModelSampler(model), trial_generators(0, 1)[0]
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        steps += int(run_episode(tables, psi, cfg, sampler, rng, max_steps, env.frozen_states)[2])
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
    echo: Callable[[str], None] = print,
) -> dict[str, float]:
    """Compare the engine's agent steps per second with the plain loop's; print a JSON last line."""
    cfg = SOCConfig(psi=0.1)
    compile_s = compile_engine()
    echo(f"engine compile (or cache load): {compile_s:.2f} s")
    steps, seconds = engine_run(cfg, trials, episodes, workers)
    engine_rate = steps / seconds
    echo(
        f"engine: {trials} trials x {episodes} episodes on {BENCH_ENV}, {steps} steps in "
        f"{seconds:.2f} s = {engine_rate:,.0f} steps/s ({workers or os.cpu_count()} threads)"
    )
    plain_rate = plain_steps_per_second(cfg, plain_seconds)
    echo(f"plain Python loop (safeoc.tabular.soc, 1 trial): {plain_rate:,.0f} steps/s")
    memory = peak_memory_mib(cfg, 1000, 50)
    echo(f"peak memory of 1000 trials x 50 episodes: {memory:.1f} MiB")
    result = {
        "engine_steps_per_s": round(engine_rate, 1),
        "plain_steps_per_s": round(plain_rate, 1),
        "ratio": round(engine_rate / plain_rate, 1),
        "compile_s": round(compile_s, 3),
        "memory_1000_trials_mib": round(memory, 1),
        "cpu_count": os.cpu_count() or 1,
    }
    echo(f"ratio: {result['ratio']}x")
    echo(json.dumps(result))
    return result


if __name__ == "__main__":
    tabular_speed()
