"""Tabular training runs: checkpoints, per-episode metrics, resume.

A tabular run folder (``safeoc.runs.RunFolder``) holds ``config.json`` (the full
configuration), ``checkpoint.npz`` (the tables with a leading trial axis, every trial's
generator state and the episode counter) and ``metrics.parquet`` (one row per trial and
episode). Every file is written atomically.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
from tqdm import tqdm

from safeoc.checkpoint import (
    CheckpointError,
    generator_from_state,
    generator_state,
    load_arrays,
    save_arrays,
)
from safeoc.checks import Diverged, check_memory, first_non_finite, note_risk_seeking
from safeoc.envs import make_env
from safeoc.envs.model import TabularModel, tabular_model
from safeoc.io import (
    atomic_write,
    check_same_settings,
    removed_on_failure,
    run_lock,
)
from safeoc.runs import RunFolder
from safeoc.tabular.config import OPERATIONAL, TabularRunConfig
from safeoc.tabular.engine import CompiledModel, run_trials
from safeoc.tabular.soc import (
    METRIC_NAMES,
    SOCTables,
    metric,
    psi_table,
    trial_generators,
)

CHECKPOINT_KIND = "safeoc-tabular-v1"
TRAINER = "tabular"


def check_run_config(folder: Path, cfg: TabularRunConfig) -> None:
    """Refuse (``RunMismatch``, one line naming the fields) to keep or resume the run in
    ``folder`` when it was started with settings other than ``cfg``; nothing to check when the
    folder holds no run yet."""
    run = RunFolder(folder)
    if run.has_config():
        saved = run.load_config(TabularRunConfig).settings()
        check_same_settings(folder, saved, cfg.settings(), OPERATIONAL)


def final_window(episodes: int) -> int:
    """The episodes at the end of a run over which its final performance is measured: a tenth
    of the run, at least 1 and at most 100."""
    return max(1, min(100, episodes // 10))


@dataclass(frozen=True)
class Problem:
    """The environment as the learner sees it: its exact model, frozen mask and time limit
    (None: episodes run until they end), and notes on what was estimated or chosen."""

    model: TabularModel
    frozen: np.ndarray
    max_steps: int | None
    notes: tuple[str, ...] = ()

    @property
    def step_limit(self) -> int:
        """The time limit as the compiled loops take it."""
        return NO_TIME_LIMIT if self.max_steps is None else self.max_steps


NO_TIME_LIMIT = 2**62


def make_problem(cfg: TabularRunConfig) -> Problem:
    """Build the environment of ``cfg`` and read its exact model.

    Raises:
        ValueError: for an unknown id or an environment without Discrete spaces or exact model.
    """
    env = make_env(cfg.env, **cfg.env_kwargs)
    for name in ("observation_space", "action_space"):
        space = getattr(env, name)
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(
                f"{cfg.env!r} has a {type(space).__name__} {name}; "
                "the tabular learner needs Discrete spaces"
            )
    model = tabular_model(env)
    base = env.unwrapped
    frozen = np.asarray(getattr(base, "frozen_states", np.zeros(model.n_states, dtype=bool)))
    spec_steps = env.spec.max_episode_steps if env.spec is not None else None
    max_steps = cfg.max_episode_steps or spec_steps
    notes = model.notes
    if max_steps is None:
        if not terminal_reachable(model):
            raise ValueError(
                f"episodes of {cfg.env!r} never end (no terminal transition can be reached "
                "from its start states): give --max-episode-steps"
            )
        notes += (
            f"{cfg.env} has no time limit: episodes run until they end "
            "(--max-episode-steps sets one)",
        )
    return Problem(model=model, frozen=frozen, max_steps=max_steps, notes=notes)


def terminal_reachable(model: TabularModel) -> bool:
    """Whether some terminal state can be reached from a start state (every policy of the
    learner gives each action positive probability, so reachable means reached eventually)."""
    seen = model.start > 0
    frontier = seen.copy()
    edges = model.P.sum(axis=1) > 0  # s -> s' under some action
    while frontier.any():
        frontier = edges[frontier].any(axis=0) & ~seen
        seen |= frontier
    return bool((seen & model.terminal).any())


@dataclass
class RunState:
    """A run in memory: tables, generators, episode counter and the metrics so far."""

    cfg: TabularRunConfig
    tables: SOCTables
    rngs: list[np.random.Generator]
    episode: int
    metrics: np.ndarray  # (trials, episode, 6)

    @classmethod
    def fresh(cls, cfg: TabularRunConfig, problem: Problem) -> RunState:
        tables = SOCTables.initial(
            problem.model.n_states, problem.model.n_actions, cfg.soc, trials=cfg.trials
        )
        return cls(
            cfg,
            tables,
            trial_generators(cfg.seed, cfg.trials),
            0,
            np.zeros((cfg.trials, 0, len(METRIC_NAMES))),
        )


def run_bytes(cfg: TabularRunConfig, problem: Problem) -> float:
    """Memory of a run's tables (five, with a trial axis) and metrics (float64)."""
    n = problem.model.n_states * cfg.soc.n_options * problem.model.n_actions
    return 8.0 * cfg.trials * (5 * n + len(METRIC_NAMES) * cfg.episodes)


def check_tables_fit(path: Path, tables: SOCTables, cfg: TabularRunConfig) -> None:
    """Refuse (one line) tables whose shapes are not those of ``cfg``'s run: a checkpoint
    copied from a run with other options, another environment or another trial count."""
    model = make_problem(cfg).model
    expected = SOCTables.initial(model.n_states, model.n_actions, cfg.soc, trials=cfg.trials)
    for name in SOCTables.NAMES:
        found, wanted = getattr(tables, name).shape, getattr(expected, name).shape
        if found != wanted:
            raise CheckpointError(
                f"{path} holds {name} of shape {found}, but the run's config ({cfg.env}, "
                f"{cfg.trials} trials, {cfg.soc.n_options} options) needs {wanted}"
            )


def metrics_frame(metrics: np.ndarray) -> pd.DataFrame:
    """(trials, episodes, 6) metrics as a long table: trial, episode and one column per metric."""
    trials, episodes, _ = metrics.shape
    frame = pd.DataFrame(
        metrics.reshape(trials * episodes, len(METRIC_NAMES)), columns=list(METRIC_NAMES)
    )
    frame.insert(0, "episode", np.tile(np.arange(episodes), trials))
    frame.insert(0, "trial", np.repeat(np.arange(trials), episodes))
    for name in ("length", "option_switches", "frozen_steps"):
        frame[name] = frame[name].astype(np.int64)
    return frame


def metrics_array(frame: pd.DataFrame, trials: int, episodes: int) -> np.ndarray:
    """Inverse of ``metrics_frame`` for the first ``episodes`` episodes."""
    frame = frame[frame["episode"] < episodes].sort_values(["trial", "episode"])
    values = frame[list(METRIC_NAMES)].to_numpy(dtype=float)
    if values.shape[0] != trials * episodes:
        raise CheckpointError(f"metrics hold {values.shape[0]} rows, expected {trials * episodes}")
    return values.reshape(trials, episodes, len(METRIC_NAMES))


def save_run(out: Path, state: RunState) -> None:
    """Write metrics, then the checkpoint (a crash between them is repaired on resume)."""
    run = RunFolder(out)
    atomic_write(
        run.metrics_file, lambda tmp: metrics_frame(state.metrics).to_parquet(tmp, index=False)
    )
    arrays = state.tables.arrays()
    arrays["rng_state"] = np.stack([generator_state(rng) for rng in state.rngs])
    arrays["episode"] = np.array(state.episode, dtype=np.int64)
    save_arrays(run.checkpoint_file(TRAINER), arrays, CHECKPOINT_KIND)


def load_run(out: Path) -> RunState:
    """Read a run folder written by ``save_run``."""
    run = RunFolder(out)
    cfg = run.load_config(TabularRunConfig)
    checkpoint = run.checkpoint_file(TRAINER)
    arrays = load_arrays(checkpoint, CHECKPOINT_KIND, (*SOCTables.NAMES, "rng_state", "episode"))
    tables = SOCTables(*(np.array(arrays[name], dtype=float) for name in SOCTables.NAMES))
    check_tables_fit(checkpoint, tables, cfg)
    if arrays["rng_state"].shape != (cfg.trials, 6):
        raise CheckpointError(f"{checkpoint} does not hold {cfg.trials} trials")
    episode = int(arrays["episode"])
    frame = run.read_metrics() if episode else None
    metrics = (
        metrics_array(frame, cfg.trials, episode)
        if frame is not None
        else np.zeros((cfg.trials, 0, len(METRIC_NAMES)))
    )
    rngs = [generator_from_state(words) for words in arrays["rng_state"]]
    return RunState(cfg, tables, rngs, episode, metrics)


def advance(state: RunState, problem: Problem, episodes: int, workers: int | None) -> int:
    """Run ``episodes`` more episodes of every trial; return the number of agent steps."""
    psi = psi_table(state.cfg.soc.psi, problem.model.n_states, state.cfg.soc.n_options)
    compiled = CompiledModel.from_model(problem.model, problem.frozen)
    metrics, steps = run_trials(
        state.tables,
        psi,
        state.cfg.soc,
        compiled,
        state.rngs,
        episodes,
        problem.step_limit,
        workers,
    )
    state.metrics = np.concatenate([state.metrics, metrics], axis=1)
    state.episode += episodes
    return steps


def train_tabular(
    out: str | os.PathLike[str],
    cfg: TabularRunConfig | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    episodes: int | None = None,
    workers: int | None = None,
    progress: bool = True,
    echo: Callable[[str], None] | None = None,
) -> RunState:
    """Train (or resume) a tabular run in the folder ``out``; checkpoint as it goes.

    Args:
        cfg: the configuration of a new run (ignored on resume, where the folder's is used).
        resume: continue the run in ``out`` from its checkpoint.
        episodes: on resume, a new total number of episodes (default: the saved one).
        echo: where the problem's notes go (what the model estimated, the time limit).
    """
    folder, run = Path(out), RunFolder(out)
    if resume:
        state = load_run(folder)
        problem = make_problem(state.cfg)
        tell_notes(problem, echo)
        if episodes is not None and episodes < state.episode:
            raise ValueError(
                f"--episodes {episodes} is below the {state.episode} episodes the run has done"
            )
        with run_lock(folder):
            if episodes is not None:
                state.cfg = replace(state.cfg, episodes=episodes)
                run.write_config(state.cfg.to_dict(), TRAINER)
            return run_chunks(folder, state, problem, workers, progress)
    if cfg is None:
        raise ValueError("a new run needs a configuration")
    problem = make_problem(cfg)  # validates before anything is written
    tell_notes(problem, echo)
    note_risk_seeking(cfg.soc.psi, echo)
    check_memory(f"a run of {cfg.trials} trials x {cfg.episodes} episodes", run_bytes(cfg, problem))
    run.prepare(overwrite)
    with run_lock(folder):
        with removed_on_failure(folder):
            run.write_config(cfg.to_dict(), TRAINER)
            state = RunState.fresh(cfg, problem)
            save_run(folder, state)
        return run_chunks(folder, state, problem, workers, progress)


def train_in_memory(
    cfg: TabularRunConfig,
    problem: Problem | None = None,
    *,
    workers: int | None = None,
    progress: bool = True,
    desc: str | None = None,
) -> RunState:
    """Train a run without a folder (experiments that keep only what they measure): the same
    tables, draws and metrics as ``train_tabular`` with the same config, in chunks of
    ``checkpoint_every`` episodes (``Diverged`` naming the chunk if a table becomes NaN)."""
    problem = problem if problem is not None else make_problem(cfg)
    state = RunState.fresh(cfg, problem)
    with tqdm(
        total=cfg.episodes,
        unit="ep",
        disable=not progress,
        desc=desc or f"{cfg.env} psi={cfg.soc.psi}",
        file=sys.stderr,
        leave=False,
    ) as bar:
        while state.episode < cfg.episodes:
            chunk = min(cfg.checkpoint_every, cfg.episodes - state.episode)
            advance(state, problem, chunk, workers)
            found = first_non_finite(state.tables.arrays())
            if found is not None:
                raise Diverged(
                    f"{found} became NaN or infinite in episodes "
                    f"{state.episode - chunk + 1}-{state.episode} of {cfg.env} psi={cfg.soc.psi}"
                )
            bar.update(chunk)
    return state


def tell_notes(problem: Problem, echo: Callable[[str], None] | None) -> None:
    for note in problem.notes if echo is not None else ():
        echo(f"note: {note}")


def run_chunks(
    folder: Path, state: RunState, problem: Problem, workers: int | None, progress: bool
) -> RunState:
    """Train to ``state.cfg.episodes`` in chunks of ``checkpoint_every`` episodes, saving
    metrics and checkpoint after each."""
    bar = tqdm(
        total=state.cfg.episodes,
        initial=state.episode,
        unit="ep",
        disable=not progress,
        desc=f"{state.cfg.env} psi={state.cfg.soc.psi}",
        file=sys.stderr,
        leave=False,
    )
    with bar:
        while state.episode < state.cfg.episodes:
            chunk = min(state.cfg.checkpoint_every, state.cfg.episodes - state.episode)
            start = time.perf_counter()
            steps = advance(state, problem, chunk, workers)
            rate = steps / max(time.perf_counter() - start, 1e-9)
            if first_non_finite(state.tables.arrays()) is not None:
                raise divergence(folder, problem, workers)
            save_run(folder, state)
            recent = metric(state.metrics[:, -chunk:], "return").mean()
            bar.set_postfix_str(f"return {recent:.1f}, {rate / 1e6:.2f}M steps/s")
            bar.update(chunk)
    return state


def divergence(folder: Path, problem: Problem, workers: int | None) -> Diverged:
    """The error for tables that became NaN or infinite in the last chunk, naming the first
    such episode and trial: the chunk is replayed one episode at a time from the checkpoint
    (the same draws, so the same values), which is left as it is."""
    state = load_run(folder)
    good = state.episode
    where = f"episodes {good + 1}-{min(good + state.cfg.checkpoint_every, state.cfg.episodes)}"
    name, trial = "a table", 0
    for _ in range(state.cfg.checkpoint_every):
        advance(state, problem, 1, workers)
        found = first_non_finite(state.tables.arrays())
        if found is not None:
            bad = ~np.isfinite(getattr(state.tables, found)).reshape(state.cfg.trials, -1)
            name, trial = found, int(np.flatnonzero(bad.any(axis=1))[0])
            where = f"episode {state.episode}"
            break
    return Diverged(
        f"{folder}: {name} of trial {trial} became NaN or infinite in {where}; the run keeps "
        f"its checkpoint at episode {good} (smaller step sizes, or rewards of a smaller scale, "
        "avoid this)"
    )
