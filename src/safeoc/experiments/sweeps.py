"""Sweeps over settings and seeds, on a local process pool or on a Ray cluster.

A sweep file (TOML) names the trainer, fixed settings, a grid and/or a list of settings, and
the seeds::

    trainer = "tabular"            # or "deep"
    name = "psi_grid"              # optional; the default output is runs/sweeps/<name>
    seeds = [0, 1, 2]
    [base]                         # settings shared by every run
    episodes = 1000
    trials = 10
    [grid]                         # the Cartesian product of these lists
    psi = [0.0, 0.05, 0.1]
    [[runs]]                       # optional explicit settings, combined with the grid
    temperature = 0.5

A deep sweep may also set ``eval_episodes = N`` (top level): each run's final policy is then
evaluated over N episodes (``safeoc evaluate``'s ``RUN/eval/evaluation.json``, both modes) as
soon as the run finishes, by the worker that trained it, while its checkpoint is there; and
``exact_eval = true``: each run is also evaluated exactly on its environment's model then
(``safeoc evaluate RUN --exact``'s ``RUN/eval_exact/``; the four rooms and other finite MDPs).

A deep sweep trains the runs that differ only in their seed as one process, a seed batch
(``safeoc train deep --seeds``: one agent per seed, the update over a seed axis), where their
update is eager (``compile = false``, or runs shorter than the compile threshold): there a batch
is faster than separate runs, while a compiled batch is slower than compiled separate runs
(benchmarks/RESULTS.md). ``pack_seeds = true`` packs compiled runs too, ``pack_seeds = N``
makes batches of at most N seeds (in the file's order: set it to seeds / workers when a sweep
has fewer settings than workers), ``pack_seeds = false`` trains every run on its own. Each seed
keeps its own run folder; the batch's checkpoint is in ``batches/`` of the sweep folder. A
resumed sweep resumes each batch under way and packs only the runs not started.

Any field of the trainer's configuration can be set (tabular: ``TabularRunConfig`` and
``SOCConfig`` fields, e.g. ``psi``, ``temperature``, ``bootstrap``, ``alpha_theta``; deep:
``PPOCConfig`` fields, e.g. ``psi``, ``n_options``, ``env``). Every run gets a folder named
from its settings and a hash of its configuration (the deep trainer's operational settings,
such as ``compiler`` or ``threads``, left out); a finished run has ``result.json``
and is skipped when the sweep is launched again, an unfinished one is resumed from its
checkpoint. Results are gathered in ``results.parquet``, one column per setting.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from safeoc.experiments.stats import (
    bootstrap_band,
    bootstrap_interval,
    iqm,
    mean_stat,
    sample_std,
)
from safeoc.io import (
    Interrupted,
    RunMismatch,
    atomic_write,
    check_own_output,
    made_folder,
    read_json,
    read_parquet,
    write_json,
    write_text,
)
from safeoc.runs import TRAINERS, RunFolder, deep_final_return

MAX_RUNS = 100_000
TOP_KEYS = {
    "trainer",
    "name",
    "seeds",
    "base",
    "grid",
    "runs",
    "eval_episodes",
    "exact_eval",
    "pack_seeds",
}


class SweepError(ValueError):
    """A sweep file that cannot run; raised before any run starts."""


def field_types(trainer: str) -> dict[str, type]:
    """Settable fields of a trainer and the Python type of their defaults."""
    if trainer == "tabular":
        from safeoc.tabular.soc import SOCConfig
        from safeoc.tabular.train import TabularRunConfig

        types = {
            f.name: type(getattr(TabularRunConfig(), f.name))
            for f in fields(TabularRunConfig)
            if f.name != "soc"
        }
        types |= {f.name: type(getattr(SOCConfig(), f.name)) for f in fields(SOCConfig)}
        types["max_episode_steps"] = int
    else:
        from safeoc.deep.ppoc import PPOCConfig

        types = {f.name: type(getattr(PPOCConfig(), f.name)) for f in fields(PPOCConfig)}
    return types


def check_value(name: str, value: Any, expected: type, where: str) -> None:
    if expected is type(None):  # an "auto" setting (None or a bool): the config checks it
        return
    ok = (isinstance(value, expected) and not (expected is int and isinstance(value, bool))) or (
        expected is float and isinstance(value, int) and not isinstance(value, bool)
    )
    if not ok:
        raise SweepError(f"{where}: {name} must be {expected.__name__}, got {value!r}")


def build_config(trainer: str, flat: dict[str, Any]) -> Any:
    """The trainer's configuration object from flat settings."""
    if trainer == "tabular":
        from safeoc.tabular.train import TabularRunConfig

        return TabularRunConfig.from_settings(flat)
    from safeoc.deep.ppoc import PPOCConfig

    return PPOCConfig(**flat)


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep."""

    trainer: str
    settings: dict[str, Any]
    config: dict[str, Any]
    folder: str
    eval_episodes: int = 0  # deep: evaluate the final policy over this many episodes
    exact_eval: bool = False  # deep: evaluate the final policy exactly (a finite MDP)


@dataclass(frozen=True)
class BatchSpec:
    """Runs of a deep sweep that differ only in their seed, trained as one seed batch whose
    checkpoint and batch.json are in ``folder``."""

    folder: str
    runs: tuple[RunSpec, ...]


@dataclass(frozen=True)
class Sweep:
    name: str
    trainer: str
    setting_names: tuple[str, ...]
    runs: tuple[RunSpec, ...]
    pack_seeds: int = 0  # the most seeds per batch; 0: every run on its own
    pack_compiled: bool = False  # whether runs with a compiled update are packed too


def run_identity(trainer: str, config: dict[str, Any]) -> dict[str, Any]:
    """The settings that say what a run computes: for the deep trainer all but the operational
    ones (threads, checkpoints, which compiler), so that pinning one of those in a sweep file
    renames no run."""
    if trainer != "deep":
        return config
    from safeoc.deep.config import OPERATIONAL_FIELDS

    return {k: v for k, v in config.items() if k not in OPERATIONAL_FIELDS}


def run_name(settings: dict[str, Any], config: dict[str, Any]) -> str:
    """A folder name from the settings that vary, plus a hash of ``config`` (``run_identity``)."""
    digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:8]
    label = "_".join(f"{k}={v}" for k, v in sorted(settings.items()))
    safe = "".join(c if c.isalnum() or c in "=._-" else "-" for c in label)
    return f"{safe}_{digest}"


def load_sweep(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> Sweep:
    """Parse and check a sweep file; every run's configuration is built (and so validated)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise SweepError(f"no sweep file at {p}") from None
    except (OSError, UnicodeDecodeError) as err:  # a folder, no permission, not text
        raise SweepError(f"cannot read the sweep file {p} ({err})") from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"{p} is not valid TOML ({err})") from None
    unknown = sorted(set(data) - TOP_KEYS)
    if unknown:
        raise SweepError(f"{p}: unknown keys {unknown} (allowed: {sorted(TOP_KEYS)})")
    trainer = data.get("trainer")
    if trainer not in TRAINERS:
        raise SweepError(f"{p}: trainer must be one of {list(TRAINERS)}, got {trainer!r}")
    seeds = checked_seeds(data.get("seeds", [0]), str(p))
    eval_episodes = data.get("eval_episodes", 0)
    if type(eval_episodes) is not int or not 0 <= eval_episodes <= 100_000:
        raise SweepError(
            f"{p}: eval_episodes must be an integer in [0, 100000], got {eval_episodes!r}"
        )
    if eval_episodes and trainer != "deep":
        raise SweepError(f"{p}: eval_episodes is for the deep trainer, not {trainer!r}")
    exact_eval = data.get("exact_eval", False)
    if type(exact_eval) is not bool or (exact_eval and trainer != "deep"):
        raise SweepError(f"{p}: exact_eval must be true or false, for the deep trainer")
    pack_seeds = checked_packing(data.get("pack_seeds", "auto"), trainer, str(p))
    types = field_types(trainer)

    def check(table: dict[str, Any], where: str, is_grid: bool = False) -> None:
        for name, value in table.items():
            if name == "seeds" and where.startswith("[[runs]]"):
                checked_seeds(value, where)
                continue
            if name == "seed":
                raise SweepError(f"{where}: set seeds with the top-level 'seeds' list")
            if name not in types:
                raise SweepError(f"{where}: unknown field {name!r} for the {trainer} trainer")
            values = value if is_grid else [value]
            if is_grid and (not isinstance(value, list) or not value):
                raise SweepError(f"{where}: {name} must be a non-empty list, got {value!r}")
            for v in values:
                check_value(name, v, types[name], where)

    base = data.get("base", {})
    grid = data.get("grid", {})
    listed = data.get("runs", [{}])
    for table, where in ((base, "[base]"), (grid, "[grid]")):
        if not isinstance(table, dict):
            raise SweepError(f"{p}: {where} must be a table")
    if not isinstance(listed, list) or not listed or not all(isinstance(e, dict) for e in listed):
        raise SweepError(f"{p}: [[runs]] must be a non-empty list of tables, got {listed!r}")
    check(base, "[base]")
    check(grid, "[grid]", is_grid=True)
    for i, entry in enumerate(listed):
        check(entry, f"[[runs]] #{i + 1}")
    name = str(data.get("name", p.stem))
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name):
        raise SweepError(
            f"{p}: name must be a plain folder name (letters, digits, . _ -), got {name!r}"
        )
    per_entry = sum(len(e.get("seeds", seeds)) for e in listed)
    count = per_entry * math.prod(len(v) for v in grid.values())
    if count > MAX_RUNS:
        raise SweepError(f"{p}: {count:,} runs is more than {MAX_RUNS:,}; split the sweep")
    folder = Path(out) if out is not None else Path("runs") / "sweeps" / name
    names = sorted(set(grid) | {k for e in listed for k in e if k != "seeds"} | {"seed"})
    runs = []
    for listed_entry in listed:
        entry = {k: v for k, v in listed_entry.items() if k != "seeds"}
        for combo in itertools.product(*grid.values()):
            for seed in listed_entry.get("seeds", seeds):
                settings = {**entry, **dict(zip(grid, combo, strict=True)), "seed": seed}
                config = {**base, **settings}
                try:
                    build_config(trainer, config)
                except (TypeError, ValueError) as err:
                    raise SweepError(f"{p}: the run {settings} is invalid: {err}") from None
                runs.append(
                    RunSpec(
                        trainer,
                        settings,
                        config,
                        str(folder.resolve() / run_name(settings, run_identity(trainer, config))),
                        eval_episodes,
                        exact_eval,
                    )
                )
    folders = [spec.folder for spec in runs]
    for spec in runs:
        if folders.count(spec.folder) > 1:
            raise SweepError(f"{p}: the run {spec.settings} is listed more than once")
    return Sweep(name, trainer, tuple(names), tuple(runs), *pack_seeds)


def checked_packing(value: Any, trainer: str, where: str) -> tuple[int, bool]:
    """``pack_seeds`` as the most seeds per batch and whether compiled runs are packed: absent
    ("auto": all of a setting's seeds where the update is eager), true (all, compiled too),
    false (0: every run on its own) or an int >= 1 (at most that many, compiled too); the deep
    trainer's key, or ``SweepError``."""
    if value == "auto":
        return (MAX_RUNS, False) if trainer == "deep" else (0, False)
    if type(value) is bool:
        count = MAX_RUNS if value else 0
    elif type(value) is int and value >= 1:
        count = value
    else:
        raise SweepError(
            f"{where}: pack_seeds must be true, false, an int >= 1 or 'auto', got {value!r}"
        )
    if count and trainer != "deep":
        raise SweepError(f"{where}: pack_seeds is for the deep trainer, not {trainer!r}")
    return count, True


def checked_seeds(seeds: Any, where: str) -> list[int]:
    """A non-empty list of distinct ints >= 0, or ``SweepError``."""
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)
        or len(set(seeds)) != len(seeds)
    ):
        raise SweepError(
            f"{where}: seeds must be a non-empty list of distinct ints >= 0, got {seeds!r}"
        )
    return seeds


# -- one run -----------------------------------------------------------------------------------


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Train (or resume, or skip) one run and return its result row."""
    folder, run = Path(spec.folder), RunFolder(spec.folder)
    cfg = build_config(spec.trainer, spec.config)
    check_run_settings(folder, spec.trainer, cfg)
    if not run.is_finished():
        start = time.perf_counter()
        trained = train_tabular_run if spec.trainer == "tabular" else train_deep_run
        metrics = trained(folder, cfg)
        finish_run(spec, metrics, time.perf_counter() - start)
    return evaluated_row(spec)


def run_batch(batch: BatchSpec) -> list[dict[str, Any]]:
    """Train (or resume) one seed batch (``deep.training.train_deep_seeds``) into its runs'
    own folders, then finish each run as ``run_one`` does; the result rows, in order."""
    from safeoc.deep.training import BATCH_CHECKPOINT_FILE, read_batch, train_deep_seeds

    out = Path(batch.folder)
    todo = [spec for spec in batch.runs if not RunFolder(spec.folder).is_finished()]
    if todo:
        start = time.perf_counter()
        if (out / BATCH_CHECKPOINT_FILE).is_file():
            train_deep_seeds(out, resume=True, progress=False, tensorboard=False)
        else:
            first = batch.runs[0]
            train_deep_seeds(
                out,
                build_config("deep", first.config),
                tuple(spec.settings["seed"] for spec in batch.runs),
                folders=[spec.folder for spec in batch.runs],
                overwrite=True,
                progress=False,
                tensorboard=False,
            )
        seconds = time.perf_counter() - start
        seeds = len(read_batch(out)[1])
        for spec in todo:
            metrics = deep_metrics(Path(spec.folder)) | {"seeds_in_batch": seeds}
            finish_run(spec, metrics, seconds)
    return [evaluated_row(spec) for spec in batch.runs]


def run_task(task: RunSpec | BatchSpec) -> list[dict[str, Any]]:
    """The result rows of one task of a sweep: a run on its own or a seed batch."""
    return run_batch(task) if isinstance(task, BatchSpec) else [run_one(task)]


def finish_run(spec: RunSpec, metrics: dict[str, Any], seconds: float) -> None:
    """Evaluate a trained run as its sweep asks, then write its result row (which marks it
    finished). Evaluated first: a run stopped while it is being evaluated is resumed (its
    checkpoint is final) and evaluated again."""
    folder = Path(spec.folder)
    row = {**spec.settings, **metrics, "seconds": seconds, "folder": folder.name}
    if spec.eval_episodes:
        evaluate_finished_run(folder, spec.eval_episodes)
    if spec.exact_eval:
        evaluate_exactly_once(folder)
    RunFolder(folder).write_result(row)


def evaluated_row(spec: RunSpec) -> dict[str, Any]:
    """A finished run's result row, after the evaluations its sweep asks for (once: a run
    finished before the key was set is evaluated here)."""
    folder = Path(spec.folder)
    if spec.eval_episodes:
        evaluate_finished_run(folder, spec.eval_episodes)
    if spec.exact_eval:
        evaluate_exactly_once(folder)
    return RunFolder(folder).read_result()


def planned_tasks(
    runs: list[RunSpec], pack_seeds: int, pack_compiled: bool = True
) -> list[RunSpec | BatchSpec]:
    """The tasks that train ``runs`` (unfinished runs of one sweep): a run under way in a seed
    batch resumes in that batch; runs not started that differ only in their seed are packed
    into batches of at most ``pack_seeds`` (in order), those with a compiled update only if
    ``pack_compiled``; any other run is trained on its own."""
    if not any(spec.trainer == "deep" for spec in runs):
        return list(runs)
    from safeoc.deep.training import TRAINER, batch_of

    resumed: dict[Path, list[RunSpec]] = {}
    fresh: dict[str, list[RunSpec]] = {}
    alone: list[RunSpec | BatchSpec] = []
    for spec in runs:
        folder = Path(spec.folder)
        batch = batch_of(folder) if spec.trainer == "deep" and folder.is_dir() else None
        if batch is not None:
            resumed.setdefault(batch, []).append(spec)
        elif (
            pack_seeds > 1
            and (pack_compiled or not build_config("deep", spec.config).compiled)
            and not RunFolder(folder).has_checkpoint(TRAINER)
        ):
            shared = dict(run_identity(spec.trainer, spec.config))
            del shared["seed"]
            fresh.setdefault(json.dumps(shared, sort_keys=True), []).append(spec)
        else:
            alone.append(spec)
    tasks: list[RunSpec | BatchSpec] = [BatchSpec(str(b), tuple(s)) for b, s in resumed.items()]
    for key, specs in fresh.items():
        for k in range(0, len(specs), pack_seeds):
            chunk = specs[k : k + pack_seeds]
            if len(chunk) == 1:
                tasks.append(chunk[0])
                continue
            seeds = [spec.settings["seed"] for spec in chunk]
            digest = hashlib.sha256(f"{key} {seeds}".encode()).hexdigest()[:8]
            place = (
                Path(chunk[0].folder).parent / "batches" / f"seeds={seeds[0]}-{seeds[-1]}_{digest}"
            )
            tasks.append(BatchSpec(str(place), tuple(chunk)))
    return tasks + alone


def task_runs(task: RunSpec | BatchSpec) -> tuple[RunSpec, ...]:
    return task.runs if isinstance(task, BatchSpec) else (task,)


def task_name(task: RunSpec | BatchSpec) -> str:
    """A task in a progress line: the run's folder name, or a batch's seeds and first run."""
    if isinstance(task, RunSpec):
        return Path(task.folder).name
    seeds = ",".join(str(spec.settings["seed"]) for spec in task.runs)
    return f"seeds {seeds} in one batch ({Path(task.runs[0].folder).name}, ...)"


def evaluate_finished_run(folder: Path, episodes: int) -> None:
    """Evaluate a finished deep run's final policy once (while its checkpoint is there)."""
    from safeoc.deep.evaluate import evaluate_deep
    from safeoc.deep.training import TRAINER

    run = RunFolder(folder)
    if run.read_evaluation() is None and run.has_checkpoint(TRAINER):
        evaluate_deep(folder, episodes=episodes)


def evaluate_exactly_once(folder: Path) -> None:
    """Evaluate a finished deep run exactly once (while its checkpoint is there)."""
    from safeoc.deep.training import TRAINER
    from safeoc.experiments.evaluation import evaluate_deep_exact

    done = folder / "eval_exact" / "exact.json"
    if not done.is_file() and RunFolder(folder).has_checkpoint(TRAINER):
        evaluate_deep_exact(folder)


def check_run_settings(folder: Path, trainer: str, cfg: Any) -> None:
    """Refuse to skip or resume a run whose saved configuration is not the requested one."""
    if trainer == "deep":
        from safeoc.deep.training import check_run_config
    else:
        from safeoc.tabular.train import check_run_config
    check_run_config(folder, cfg)


def train_tabular_run(folder: Path, cfg: Any) -> dict[str, float]:
    from safeoc.tabular.exact import OptionPolicy, evaluate
    from safeoc.tabular.soc import metric
    from safeoc.tabular.train import TRAINER, final_window, make_problem, train_tabular

    resume = RunFolder(folder).has_checkpoint(TRAINER)
    state = train_tabular(
        folder, None if resume else cfg, resume=resume, overwrite=True, progress=False, workers=1
    )
    last = state.metrics[:, -final_window(cfg.episodes) :]
    problem = make_problem(cfg)
    t = state.tables
    policy = OptionPolicy.from_tables(t.theta, t.nu, t.kappa, cfg.soc.temperature)
    values = evaluate(policy, problem.model, cfg.soc.gamma)
    starts = np.flatnonzero(problem.model.start > 0)
    return {
        "final_return": float(metric(last, "return").mean()),
        "final_discounted_return": float(metric(last, "discounted_return").mean()),
        "return_std_across_trials": float(sample_std(metric(last, "return").mean(axis=1))),
        "frozen_share": float(
            metric(last, "frozen_steps").sum() / max(metric(last, "length").sum(), 1)
        ),
        "exact_mean_return": float(values.start_mean[:, starts].mean()),
        "exact_variance": float(values.start_var[:, starts].mean()),
    }


def train_deep_run(folder: Path, cfg: Any) -> dict[str, float]:
    from safeoc.deep.training import TRAINER, train_deep

    resume = RunFolder(folder).has_checkpoint(TRAINER)
    train_deep(
        folder,
        None if resume else cfg,
        resume=resume,
        overwrite=True,
        progress=False,
        tensorboard=False,
    )
    return deep_metrics(folder)


def deep_metrics(folder: Path) -> dict[str, Any]:
    """A trained deep run's result metrics, from its progress.csv."""
    progress = RunFolder(folder).read_progress()
    return {
        "final_return": deep_final_return(progress["episodic_return"]),
        "steps": int(progress["global_step"].iloc[-1]),
    }


def single_thread() -> None:
    """Worker initialiser: one thread per worker."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[var] = "1"


# -- backends ----------------------------------------------------------------------------------


@dataclass
class SweepOutcome:
    rows: list[dict[str, Any]]
    failures: list[tuple[str, str]]
    skipped: int


def run_local(
    tasks: list[RunSpec | BatchSpec], workers: int, echo: Callable[[str], None]
) -> tuple[list[dict[str, Any]], list[tuple[str, str]]]:
    rows, failures, started = [], [], time.monotonic()
    tally = Tally(tasks, echo)
    with worker_pool(workers) as pool:
        futures = {submit(pool, run_task, task): task for task in tasks}
        for future in as_completed(futures):
            task = futures[future]
            try:
                rows += future.result()
                tally.done(task, time.monotonic() - started)
            except Exception as err:  # a failed run is reported, the others go on
                failures += tally.failed(task, err)
    return rows, failures


@contextlib.contextmanager
def worker_pool(workers: int) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` processes, one thread each, which Ctrl-C (or any error in the
    block) stops at once: the calls not started are cancelled and the workers stopped
    (``stop_workers``), where a pool left to itself would run every call submitted."""
    pool = ProcessPoolExecutor(max_workers=workers, initializer=start_worker)
    try:
        yield pool
    except BaseException:
        stop_workers(pool)
        raise
    pool.shutdown()


def submit(pool: ProcessPoolExecutor, fn: Callable[..., Any], *args: Any) -> Future:
    """``fn(*args)`` in a worker of ``worker_pool``."""
    return pool.submit(call_in_worker, fn, *args)


_IN_CALL = False  # in a worker: whether a call is under way


def start_worker() -> None:
    """A worker's initialiser: one thread, and Ctrl-C as ``worker_ctrl_c`` has it (unless
    the sweep ignores Ctrl-C, as a background job of a shell does: then so does the worker)."""
    single_thread()
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, worker_ctrl_c)


def worker_ctrl_c(signum: int, frame: Any) -> None:
    """Ctrl-C in a worker: a ``KeyboardInterrupt`` in the call under way (its run cleans up
    and keeps its last checkpoint); a worker waiting for a call just exits."""
    if _IN_CALL:
        raise KeyboardInterrupt
    os._exit(130)


def call_in_worker(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` in a pool's worker, which Ctrl-C ends (exit status 130) once the call has
    cleaned up, so that the worker never goes on to the next call, as a pool's worker would."""
    global _IN_CALL
    _IN_CALL = True
    try:
        return fn(*args)
    except KeyboardInterrupt:
        os._exit(130)
    finally:
        _IN_CALL = False


def stop_workers(pool: ProcessPoolExecutor, grace_s: float = 10.0) -> None:
    """Cancel the calls not started and stop the workers' calls under way: each worker is sent
    Ctrl-C (a run keeps its last checkpoint, every file being written atomically), then
    terminated if it has not exited within ``grace_s``."""
    workers = list(getattr(pool, "_processes", {}).values())  # the pool has no public handle
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        if process.is_alive() and process.pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(process.pid, signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for process in workers:
        process.join(max(0.0, deadline - time.monotonic()))
        if process.is_alive():
            process.terminate()
            process.join()


class Tally:
    """Progress lines of a sweep, counted in runs: ``[done/total] done NAME (time)``; the time
    left is reckoned in runs' work (``work_left``), so that runs resumed near their end do not
    make the pace look faster than it is."""

    def __init__(self, tasks: list[RunSpec | BatchSpec], echo: Callable[[str], None]) -> None:
        self.work = {id(t): sum(work_left(spec) for spec in task_runs(t)) for t in tasks}
        self.total, self.count, self.echo = sum(len(task_runs(t)) for t in tasks), 0, echo
        self.total_work, self.work_done = sum(self.work.values()), 0.0

    def done(self, task: RunSpec | BatchSpec, elapsed_s: float) -> None:
        self.count += len(task_runs(task))
        self.work_done += self.work[id(task)]
        clock = progress_clock(self.work_done, self.total_work, elapsed_s)
        self.echo(f"[{self.count}/{self.total}] done {task_name(task)} {clock}")

    def failed(self, task: RunSpec | BatchSpec, err: Exception) -> list[tuple[str, str]]:
        self.count += len(task_runs(task))
        self.total_work -= self.work[id(task)]
        self.echo(f"[{self.count}/{self.total}] FAILED {task_name(task)}: {err}")
        message = f"{type(err).__name__}: {err}"
        return [(Path(spec.folder).name, message) for spec in task_runs(task)]


def work_left(spec: RunSpec) -> float:
    """The share of a run's training still to do as the sweep starts: 1 - step / total for a
    deep run under way (its last logged step), else 1 (a run not started, or a tabular run,
    whose progress is not logged in steps)."""
    state = run_state(spec)
    if state.step is None or not state.total:
        return 1.0
    return min(1.0, max(0.0, 1.0 - state.step / state.total))


def progress_clock(done: float, total: float, elapsed_s: float) -> str:
    """How long a sweep has run after ``done`` of ``total`` runs' work, and the time left at
    the mean pace so far, elapsed / done x (total - done) (not said before any work is done,
    nor once all of it is)."""
    text = f"({duration_text(elapsed_s)} so far"
    if done <= 0 or done >= total - 1e-9:  # sums of shares: rounding
        return text + ")"
    return text + f", about {duration_text(elapsed_s / done * (total - done))} left)"


def duration_text(seconds: float) -> str:
    """A duration as ``42 s``, ``7.5 min`` or ``2.3 h``."""
    if seconds < 60:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min" if seconds < 3600 else f"{seconds / 3600:.1f} h"


def connect_ray(address: str) -> Any:
    """Ray, connected to the cluster at ``address`` (again: a no-op), or a one-line
    ``SweepError``."""
    try:
        import ray
    except ImportError:
        raise SweepError("the ray backend needs the 'ray' extra: pip install -e '.[ray]'") from None
    try:
        ray.init(address=address, log_to_driver=False, ignore_reinit_error=True)
    except Exception as err:  # connection, authentication: one line for the user
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise SweepError(f"cannot connect to the Ray cluster at {address}: {first}") from None
    return ray


def run_ray(
    tasks: list[RunSpec | BatchSpec], address: str, retries: int, echo: Callable[[str], None]
) -> tuple[list[dict[str, Any]], list[tuple[str, str]]]:
    ray = connect_ray(address)
    try:
        remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=True)(run_task)
        tally = Tally(tasks, echo)  # the work left read before any worker starts
        pending = {remote.remote(task): task for task in tasks}
        rows, failures, started = [], [], time.monotonic()
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            task = pending.pop(done[0])
            try:
                rows += ray.get(done[0])
                tally.done(task, time.monotonic() - started)
            except Exception as err:  # raised after the retries are spent
                failures += tally.failed(task, err)
        return rows, failures
    finally:
        ray.shutdown()


@dataclass(frozen=True)
class RunState:
    """Where one run of a sweep stands: ``finished`` (``result.json``), ``under way`` (a folder
    with a log or a checkpoint, not finished) or ``not started``; a deep run under way also
    gives its last logged step and its total."""

    name: str
    state: str
    step: int | None = None
    total: int | None = None


def run_state(spec: RunSpec) -> RunState:
    """``RunState`` of one run, from its folder alone (nothing is trained or locked)."""
    run, name = RunFolder(spec.folder), Path(spec.folder).name
    if run.is_finished():
        return RunState(name, "finished")
    started = run.progress_file.is_file() or run.has_checkpoint(spec.trainer)
    if not started:
        return RunState(name, "not started")
    step = None
    if spec.trainer == "deep" and run.progress_file.is_file():
        try:
            steps = run.read_progress()["global_step"]
            step = int(steps.iloc[-1]) if len(steps) else None
        except (OSError, ValueError, KeyError, IndexError):  # a log being written, or empty
            step = None
    total = deep_total_steps(spec.config) if spec.trainer == "deep" else None
    return RunState(name, "under way", step, total)


def deep_total_steps(settings: dict[str, Any]) -> int | None:
    """A deep run's total steps, its settings' or the configuration's default; None where
    the settings make no configuration."""
    try:
        return int(build_config("deep", settings).total_steps)
    except (TypeError, ValueError):
        return None


def sweep_status(
    sweep_file: str | os.PathLike[str], out: str | os.PathLike[str] | None = None
) -> tuple[str, list[RunState]]:
    """The sweep's name and the ``RunState`` of each of its runs, in the file's order."""
    sweep = load_sweep(sweep_file, out)
    return sweep.name, [run_state(spec) for spec in sweep.runs]


def status_lines(name: str, states: list[RunState]) -> list[str]:
    """``sweep_status`` in words: the counts, then each run under way with its progress."""
    count = {k: sum(r.state == k for r in states) for k in ("finished", "under way", "not started")}
    lines = [
        f"sweep {name}: {len(states)} runs: {count['finished']} finished, "
        f"{count['under way']} under way, {count['not started']} not started"
    ]
    for r in states:
        if r.state != "under way":
            continue
        where = ""
        if r.step is not None and r.total:
            where = f": step {r.step:,} of {r.total:,} ({r.step / r.total:.0%})"
        lines.append(f"  under way {r.name}{where}")
    return lines


def run_sweep(
    sweep_file: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    retries: int = 3,
    echo: Callable[[str], None] = print,
    own_folder: bool = True,
) -> SweepOutcome:
    """Run every unfinished run of a sweep; write ``results.parquet`` and the sweep file.
    The sweep folder is the sweep's own (``own_folder``: one holding runs the sweep does not
    plan or files that are no sweep's is refused), or, for an experiment's stages, shared by
    them."""
    if backend not in ("local", "ray"):
        raise SweepError(f"backend must be 'local' or 'ray', got {backend!r}")
    if backend == "ray" and not address:
        raise SweepError("the ray backend needs --address HOST:PORT of a running cluster")
    if workers < 1 or retries < 0:
        raise SweepError(f"workers must be >= 1 and retries >= 0, got {workers}, {retries}")
    sweep = load_sweep(sweep_file, out)
    for spec in sweep.runs:  # a finished run is kept only under the settings it was run with
        try:
            check_run_settings(
                Path(spec.folder), spec.trainer, build_config(spec.trainer, spec.config)
            )
        except RunMismatch as err:
            raise SweepError(str(err)) from None
    folder = Path(sweep.runs[0].folder).parent
    if own_folder:
        check_sweep_folder(folder, sweep, Path(sweep_file))
    if backend == "ray" and todo_count(sweep):
        connect_ray(address or "")  # before anything is written
    with made_folder(folder):
        write_text(folder / "sweep.toml", Path(sweep_file).read_text())
        write_json(
            folder / "sweep.json",
            {"name": sweep.name, "trainer": sweep.trainer, "settings": list(sweep.setting_names)},
        )
    todo = [s for s in sweep.runs if not RunFolder(s.folder).is_finished()]
    for spec in sweep.runs:  # finished before exact_eval was set: evaluated here, once
        if spec.exact_eval and spec not in todo:
            evaluate_exactly_once(Path(spec.folder))
    tasks = planned_tasks(todo, sweep.pack_seeds, sweep.pack_compiled)
    batches = sum(isinstance(t, BatchSpec) for t in tasks)
    echo(
        f"sweep {sweep.name}: {len(sweep.runs)} runs, {len(sweep.runs) - len(todo)} already "
        f"finished, {len(todo)} to run on the {backend} backend"
        + (
            f" ({batches} seed batches, {len(tasks) - batches} runs on their own)"
            if batches
            else ""
        )
    )
    if batches and backend == "local" and len(tasks) < workers:
        echo(
            f"note: {len(tasks)} tasks for {workers} workers; pack_seeds = N (seeds per batch) "
            "in the sweep file spreads a setting's seeds over more of them"
        )
    failures: list[tuple[str, str]] = []
    if todo:
        try:
            _, failures = (
                run_local(tasks, workers, echo)
                if backend == "local"
                else run_ray(tasks, address or "", retries, echo)
            )
        except KeyboardInterrupt:
            raise Interrupted(
                f"sweep {sweep.name} stopped: finished runs are kept and unfinished ones resume "
                "from their checkpoints when the same command is launched again"
            ) from None
    finished = [RunFolder(s.folder) for s in sweep.runs if RunFolder(s.folder).is_finished()]
    all_rows = [run.read_result() for run in finished]
    if all_rows:
        frame = pd.DataFrame(all_rows)
        atomic_write(folder / "results.parquet", lambda tmp: frame.to_parquet(tmp, index=False))
    return SweepOutcome(rows=all_rows, failures=failures, skipped=len(sweep.runs) - len(todo))


def check_sweep_folder(folder: Path, sweep: Sweep, sweep_file: Path) -> None:
    """Refuse a sweep folder that holds files that are no sweep's (a sweep's has its
    ``sweep.json`` or ``sweep.toml``; the sweep file itself may lie there), or runs this
    sweep does not plan, which its ``results.parquet`` would leave out (another sweep's, or
    those of settings taken out of the file)."""
    try:
        check_own_output(
            folder,
            lambda f: (f / "sweep.json").is_file() or (f / "sweep.toml").is_file(),
            f"the runs of sweep {sweep.name!r}",
            inputs=(sweep_file,),
        )
    except ValueError as err:
        raise SweepError(str(err)) from None
    if not folder.is_dir():
        return
    planned = {Path(s.folder).name for s in sweep.runs}
    others = sorted(
        p.name for p in folder.iterdir() if p.name not in planned and RunFolder(p).has_config()
    )
    if others:
        raise SweepError(
            f"{folder} holds {len(others)} runs that sweep {sweep.name!r} does not plan (such as "
            f"{others[0]}), which its results would leave out; choose another --out"
        )


def todo_count(sweep: Sweep) -> int:
    return sum(not RunFolder(s.folder).is_finished() for s in sweep.runs)


def run_stage(
    path: Path,
    text: str,
    out: Path,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    echo: Callable[[str], None] = print,
) -> SweepOutcome:
    """One stage of an experiment preset: write its sweep file ``text`` to ``path``, run it into
    ``out`` (``run_sweep``) and stop with a ``SweepError`` when a run failed, so the next stage
    never starts on an unfinished one.

    Args:
        path: where the stage's sweep file is written.
        text: the sweep file (TOML).
        out: the sweep folder of its runs.
        backend: local or ray.
        workers: local processes.
        address: the Ray cluster's HOST:PORT.
        echo: where progress lines go.

    Returns:
        The sweep's outcome.

    Raises:
        SweepError: when a run failed (launching the command again resumes it).
    """
    write_text(path, text)
    outcome = run_sweep(path, out, backend, workers, address, echo=echo, own_folder=False)
    if outcome.failures:
        raise SweepError(f"{len(outcome.failures)} runs failed; launch the command again")
    return outcome


# -- aggregation and plots ---------------------------------------------------------------------


def load_results(sweep_dir: str | os.PathLike[str]) -> tuple[pd.DataFrame, dict[str, Any]]:
    folder = Path(sweep_dir)
    if not (folder / "sweep.json").is_file() or not (folder / "results.parquet").is_file():
        raise SweepError(f"{folder} is not a sweep folder with results (run `safeoc sweep` first)")
    return read_parquet(folder / "results.parquet"), read_json(folder / "sweep.json")


def aggregate(sweep_dir: str | os.PathLike[str]) -> pd.DataFrame:
    """Per setting (all settings but the seed): mean, 95% bootstrap interval and IQM of each
    metric over seeds; written to ``aggregate.parquet`` and ``aggregate.md``."""
    frame, meta = load_results(sweep_dir)
    groups = [s for s in meta["settings"] if s != "seed" and s in frame.columns]
    metrics = [
        c
        for c in frame.columns
        if c not in (*meta["settings"], "folder", "seconds")
        and pd.api.types.is_numeric_dtype(frame[c])
    ]
    records = []
    grouped = frame.groupby(groups, dropna=False) if groups else [((), frame)]
    for key, sub in grouped:
        key = key if isinstance(key, tuple) else (key,)
        rec: dict[str, Any] = dict(zip(groups, key, strict=True))
        rec["seeds"] = len(sub)
        for m in metrics:
            lo, hi = bootstrap_interval((sub[m].to_numpy(),), mean_stat, 2000, 0)
            rec[f"{m}_mean"], rec[f"{m}_ci_low"], rec[f"{m}_ci_high"] = (
                float(sub[m].mean()),
                lo,
                hi,
            )
            rec[f"{m}_iqm"] = iqm(sub[m].to_numpy())
        records.append(rec)
    table = pd.DataFrame(records)
    folder = Path(sweep_dir)
    atomic_write(folder / "aggregate.parquet", lambda tmp: table.to_parquet(tmp, index=False))
    write_text(folder / "aggregate.md", markdown_table(table, groups, metrics))
    return table


def markdown_table(table: pd.DataFrame, groups: list[str], metrics: list[str]) -> str:
    head = [*groups, "seeds", *(f"{m} mean [95% CI] (IQM)" for m in metrics)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in table.iterrows():
        cells = [str(r[g]) for g in groups] + [str(int(r["seeds"]))]
        cells += [
            f"{r[f'{m}_mean']:.4g} [{r[f'{m}_ci_low']:.4g}, {r[f'{m}_ci_high']:.4g}] "
            f"({r[f'{m}_iqm']:.4g})"
            for m in metrics
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_curves(sweep_dir: str | os.PathLike[str], window: int = 20) -> list[Path]:
    """``curves.png``: per setting, the mean over seeds of each run's learning curve (trailing
    moving average of ``window``) with a 95% bootstrap band; for tabular sweeps with exact
    values also ``risk_return.png`` (exact mean return against exact variance of return, one
    point per setting)."""
    from safeoc.plotting.curves import moving_average
    from safeoc.plotting.sweeps import Band, Point, save_risk_return, save_sweep_curves

    frame, meta = load_results(sweep_dir)
    folder = Path(sweep_dir)
    groups = [s for s in meta["settings"] if s != "seed" and s in frame.columns]
    bands, points = {}, {}
    for label, sub in setting_groups(frame, groups):
        runs = [run_curve(folder / run, meta["trainer"]) for run in sub["folder"]]
        n = min(len(y) for _, y in runs)
        x = min((x for x, _ in runs), key=len)[:n]
        stack = np.stack([moving_average(y, window)[:n] for _, y in runs])
        low, high = bootstrap_band(stack, BAND_RESAMPLES, seed=0)
        bands[label or "all"] = Band(x, stack.mean(axis=0), low, high, len(stack))
        if "exact_variance" in sub:
            v, m = sub["exact_variance"].to_numpy(), sub["exact_mean_return"].to_numpy()
            points[label] = Point(v.mean(), m.mean(), sample_std(v), sample_std(m))
    xlabel = "episode" if meta["trainer"] == "tabular" else "environment steps"
    title = f"{meta['name']}: mean over seeds, 95% bootstrap band"
    paths = [save_sweep_curves(folder / "curves.png", bands, xlabel, title)]
    if meta["trainer"] == "tabular" and "exact_variance" in frame.columns:
        paths.append(save_risk_return(folder / "risk_return.png", points))
    return paths


BAND_RESAMPLES = 500


def setting_groups(frame: pd.DataFrame, groups: list[str]) -> list[tuple[str, pd.DataFrame]]:
    """The rows of each setting (all seeds), labelled ``name=value, ...``."""
    grouped = frame.groupby(groups, dropna=False) if groups else [((), frame)]
    out = []
    for key, sub in grouped:
        key = key if isinstance(key, tuple) else (key,)
        out.append((", ".join(f"{g}={v}" for g, v in zip(groups, key, strict=True)), sub))
    return out


def run_curve(run: Path, trainer: str) -> tuple[np.ndarray, np.ndarray]:
    """One run's learning curve: tabular mean over trials per episode, deep recent return."""
    folder = RunFolder(run)
    if trainer == "tabular":
        curve = folder.read_metrics().groupby("episode")["return"].mean()
        return curve.index.to_numpy() + 1, curve.to_numpy()
    progress = folder.read_progress()
    return progress["global_step"].to_numpy(), progress["episodic_return"].to_numpy()
