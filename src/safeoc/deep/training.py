"""Safe-PPOC runs on disk: train and resume in a run folder, checkpoints, the progress log and
TensorBoard (the algorithm itself is ``deep/ppoc.py``).

The run folder (``safeoc.runs.RunFolder``) holds ``config.json``, ``checkpoint.pt`` (every
tensor and generator of the agent, ``SafePPOC.state_dict``, loaded with ``weights_only``),
``progress.csv`` (one row per update: returns, speed, loss terms, diagnostics) and ``tb/``.
"""

from __future__ import annotations

import csv
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from safeoc.checkpoint import CheckpointError
from safeoc.checks import Diverged, first_non_finite, note_risk_seeking
from safeoc.deep.config import OPERATIONAL_FIELDS, PPOCConfig
from safeoc.deep.ppoc import CHECKPOINT_KIND, SafePPOC
from safeoc.deep.seeds import SeedBatch
from safeoc.io import (
    atomic_write,
    check_same_settings,
    prepare_output_folder,
    read_json,
    removed_on_failure,
    run_lock,
    write_json,
)
from safeoc.runs import RunFolder

TRAINER = "deep"


def save_checkpoint(path: Path, agent: SafePPOC) -> None:
    atomic_write(path, lambda tmp: torch.save(agent.state_dict(), tmp))


def load_checkpoint(path: Path, kind: str = CHECKPOINT_KIND) -> dict[str, Any]:
    """Load a Safe-PPOC checkpoint (of ``kind``: one run's, or a seed batch's) with
    ``weights_only=True``; refuse foreign or damaged files."""
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # torch raises several types for damaged or foreign files
        raise CheckpointError(
            f"{path} is not a readable safeoc checkpoint ({type(err).__name__})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != kind:
        raise CheckpointError(f"{path} is not a {kind} checkpoint")
    return state


def train_deep(
    out: str | os.PathLike[str],
    cfg: PPOCConfig | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    tensorboard: bool = True,
    max_updates: int | None = None,
    echo: Callable[[str], None] | None = None,
    total_steps: int | None = None,
) -> SafePPOC:
    """Train (or resume) Safe-PPOC in the run folder ``out``.

    ``max_updates`` stops this call after that many updates (with a checkpoint), for
    time-boxed jobs; ``resume=True`` continues from there. ``echo`` gets a note when the
    environment cannot be snapshotted (a resume then restarts the running episodes).
    ``total_steps`` on resume extends (or shortens, not below the steps done) the run: the
    learning rate then follows the schedule of a run of that length, lr0 (1 - update /
    n_updates), from the update reached (``docs/deep.md``).
    """
    folder, run = Path(out), RunFolder(out)
    if resume:
        cfg = run.load_config(PPOCConfig)
        state = load_checkpoint(run.checkpoint_file(TRAINER))
        cfg = extended(cfg, total_steps, int(state["global_step"]))
        agent = SafePPOC(cfg)
        agent.load_state_dict(state)
        if total_steps is not None:
            with run_lock(folder):
                run.write_config(asdict(cfg), TRAINER)
    else:
        if cfg is None:
            raise ValueError("a new run needs a configuration")
        agent = SafePPOC(cfg)  # checks the environment before anything is written
        note_risk_seeking(cfg.psi, echo)
    note_snapshots(agent, echo)
    try:
        if not resume:
            run.prepare(overwrite)
        with run_lock(folder):
            if resume:
                truncate_progress(run.progress_file, agent.update)
            else:
                with removed_on_failure(folder):
                    run.write_config(asdict(cfg), TRAINER)
                    save_checkpoint(run.checkpoint_file(TRAINER), agent)  # resumable from its start
            return run_updates(folder, agent, progress, tensorboard, max_updates, echo)
    finally:
        agent.envs.close()


def extended(cfg: PPOCConfig, total_steps: int | None, done: int) -> PPOCConfig:
    """A resumed run's settings with its new length ``total_steps`` (None: as it was); one
    shorter than the ``done`` steps is refused."""
    if total_steps is None:
        return cfg
    if total_steps < done:
        raise ValueError(f"--steps {total_steps} is below the {done} steps the run has done")
    return replace(cfg, total_steps=total_steps)


def note_snapshots(agent: SafePPOC, echo: Callable[[str], None] | None) -> None:
    """``echo`` a note when the agent's environments cannot be snapshotted."""
    if echo is not None and not agent.envs.exact_snapshots():
        echo(
            f"note: {agent.cfg.env} cannot be snapshotted: checkpoints keep everything but the "
            "running episodes, which a resumed run starts anew"
        )


def run_updates(
    folder: Path,
    agent: SafePPOC,
    progress: bool,
    tensorboard: bool,
    max_updates: int | None,
    echo: Callable[[str], None] | None = None,
) -> SafePPOC:
    """Collect and learn until the run's last update (or ``max_updates`` more), logging every
    update and checkpointing every ``checkpoint_every``; ``echo`` gets a note when the run waits
    for its compiled update to be built, or (``compile_start="eager"``) when it is being built in
    the background and when the run switches to it."""
    cfg, run = agent.cfg, RunFolder(folder)
    writer = None
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run.tensorboard_folder))
    bar = tqdm(
        total=cfg.n_updates * cfg.batch_size,
        initial=agent.global_step,
        unit="step",
        disable=not progress,
        file=sys.stderr,
        desc=f"{cfg.env} psi={cfg.psi} W={cfg.n_options}",
        leave=False,
    )
    with bar:
        if echo is not None and agent.fused.ahead is not None:
            agent.fused.ahead.notify = lambda note: write_above(bar, echo, note)
        stop = (
            cfg.n_updates if max_updates is None else min(cfg.n_updates, agent.update + max_updates)
        )
        saved = agent.update
        while agent.update < stop:
            start = time.perf_counter()
            rollout = agent.collect()
            middle = time.perf_counter()
            pending = agent.fused.pending
            stats = agent.learn(rollout)
            end = time.perf_counter()
            message = compiled_path_note(agent, pending)
            if echo is not None and message is not None:
                write_above(bar, echo, message)
            check_finite(folder, agent, stats, saved)
            row = progress_row(agent, stats, (start, middle, end))
            log_update(run, writer, row)
            if agent.update % cfg.checkpoint_every == 0 or agent.update == stop:
                save_checkpoint(run.checkpoint_file(TRAINER), agent)
                saved = agent.update
            recent = row["episodic_return"]
            bar.set_postfix_str(f"return {recent:.1f}, {row['steps_per_second']:.0f} steps/s")
            bar.update(cfg.batch_size)
    if writer is not None:
        writer.close()
    return agent


def progress_row(
    agent: SafePPOC, stats: dict[str, float], times: tuple[float, float, float], seeds: int = 1
) -> dict[str, Any]:
    """progress.csv's row of the update just done: the step count, the mean undiscounted return
    of the last 100 episodes, speed (``times``: the clock before the rollout, after it and after
    the update; ``seeds`` agents shared them, each stepping ``batch_size`` of its own) and
    ``stats``."""
    start, middle, end = times
    recent = agent.recent_returns
    row = {
        "update": agent.update,
        "global_step": agent.global_step,
        "episodic_return": float(np.mean(recent)) if recent else float("nan"),
        "steps_per_second": agent.cfg.batch_size / (end - start),
        "rollout_seconds": middle - start,
        "update_seconds": end - middle,
    }
    if seeds > 1:
        row["seeds_in_batch"] = seeds
    return row | stats


def log_update(run: RunFolder, writer: Any, row: dict[str, Any]) -> None:
    """Append ``row`` to the run's progress.csv and to TensorBoard (``writer``, or None)."""
    append_progress(run.progress_file, row)
    if writer is not None:
        for key, value in row.items():
            writer.add_scalar(f"{metric_group(key)}/{key}", value, row["global_step"])


def write_above(bar: tqdm, echo: Callable[[str], None], note: str) -> None:
    """``echo`` a note on its own line, the progress bar redrawn below it."""
    with bar.external_write_mode():
        echo(note)


def compiled_path_note(agent: SafePPOC, pending: Path | None) -> str | None:
    """A note when an update started the background build of the compiled update (``pending``:
    the package awaited before it) and when the run switched to the package; else None."""
    fused = agent.fused
    if fused.pending is not None and pending is None:
        return (
            "note: the compiled update of these settings is not in the cache yet: it is being "
            f"built in the background (log: {fused.pending.with_suffix('.log')}), and updates "
            "run eagerly until it is there"
        )
    if pending is not None and fused.pending is None and fused.kind == "aot":
        return f"note: the compiled update is built: update {agent.update} and later ones run it"
    return None


def check_finite(folder: Path, agent: SafePPOC, stats: dict[str, float], saved: int) -> None:
    """Stop (``Diverged``, naming the update) when a loss, a weight, an Adam moment or an
    observation statistic became NaN or infinite; the checkpoint of update ``saved`` stays."""
    values: dict[str, Any] = {f"loss {k}": v for k, v in stats.items() if k in LOSS_TERMS}
    values |= {f"weight {k}": p.detach() for k, p in agent.net.named_parameters()}
    for moments in agent.optimizer.state.values():
        values |= {f"Adam {k}": v for k, v in moments.items() if torch.is_tensor(v)}
    values |= {f"observation {k}": v for k, v in agent.obs_rms.state().items()}
    found = first_non_finite(values)
    if found is not None:
        raise Diverged(
            f"{folder}: {found} became NaN or infinite in update {agent.update}; the run keeps "
            f"its checkpoint at update {saved} (a smaller learning rate, or observations and "
            "rewards free of NaN, avoid this)"
        )


LOSS_TERMS = frozenset(
    {"total", "variance", "variance_raw", "policy", "option_policy", "value", "termination"}
    | {"entropy", "option_entropy"}
)


def metric_group(key: str) -> str:
    """TensorBoard group of a logged value: charts, losses or diagnostics."""
    if key in ("episodic_return", "steps_per_second", "rollout_seconds", "update_seconds"):
        return "charts"
    return "losses" if key in LOSS_TERMS else "diagnostics"


def append_progress(path: Path, row: dict[str, Any]) -> None:
    """Append one row to the CSV log (header on first write), in the log's column order, empty
    where the row lacks one. A log without some of the row's columns (a run begun by an older
    safeoc, which logged fewer diagnostics) is rewritten first with the columns of both, the
    old first, the cells it lacks empty."""
    header = read_header(path)
    if header is not None and not set(row) <= set(header):
        columns = header + [k for k in row if k not in header]
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))

        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=columns, restval="")
                writer.writeheader()
                writer.writerows(rows)

        atomic_write(path, write)
        header = columns
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header or list(row), restval="")
        if header is None:
            writer.writeheader()
        writer.writerow(row)


def read_header(path: Path) -> list[str] | None:
    """The column names of a CSV log, or None when there is none yet."""
    if not path.exists():
        return None
    with path.open(newline="") as f:
        return next(csv.reader(f), None)


def truncate_progress(path: Path, update: int) -> None:
    """Drop log rows written after the checkpoint (a run killed between checkpoints)."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    kept = [r for r in rows if int(r["update"]) <= update]
    if len(kept) != len(rows) and rows:

        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(kept)

        atomic_write(path, write)


def check_run_config(folder: Path, cfg: PPOCConfig) -> None:
    """Refuse (``RunMismatch``, one line naming the fields) to keep or resume the run in
    ``folder`` when it was started with settings other than ``cfg``; nothing to check when the
    folder holds no run yet. A finished run is not extended by a larger ``total_steps``: the
    learning-rate schedule depends on it, so that is another run."""
    run = RunFolder(folder)
    if run.has_config():
        saved = asdict(run.load_config(PPOCConfig))
        check_same_settings(folder, saved, asdict(cfg), OPERATIONAL_FIELDS)


# -- many seeds in one process -----------------------------------------------------------------

BATCH_FILE = "batch.json"
BATCH_CHECKPOINT_KIND = "safeoc-ppoc-seeds-v1"
BATCH_CHECKPOINT_FILE = "checkpoint.pt"  # in the batch's folder, beside batch.json


def seed_folder(out: Path, seed: int) -> Path:
    """The run folder of ``seed`` in a seed batch's folder ``out``: ``out/seed_K``."""
    return out / f"seed_{seed}"


def batch_settings(
    out: Path, cfg: PPOCConfig, seeds: tuple[int, ...], folders: Sequence[Path]
) -> dict[str, Any]:
    """What ``out/batch.json`` holds: the seeds, the settings they share (the seed aside) and
    each seed's run folder, relative to ``out``."""
    settings = asdict(cfg)
    del settings["seed"]
    places = [os.path.relpath(f, out) for f in folders]
    return {"trainer": TRAINER, "seeds": list(seeds), "settings": settings, "folders": places}


def read_batch(out: Path) -> tuple[PPOCConfig, tuple[int, ...], list[Path]]:
    """The shared settings, the seeds and the seeds' run folders of the seed batch in ``out``."""
    path = out / BATCH_FILE
    if not path.is_file():
        raise CheckpointError(f"{out} holds no seed batch (no {BATCH_FILE})")
    data = read_json(path)
    seeds = tuple(int(k) for k in data["seeds"])
    folders = [out / f for f in data.get("folders", [f"seed_{k}" for k in seeds])]
    return PPOCConfig.from_dict({**data["settings"], "seed": seeds[0]}), seeds, folders


def batch_of(run_folder: Path) -> Path | None:
    """The folder of the seed batch that trains the run in ``run_folder`` (its batch.json), or
    None for a run trained on its own."""
    path = run_folder / BATCH_FILE
    if not path.is_file():
        return None
    return (run_folder / read_json(path)["batch"]).resolve()


def save_batch_checkpoint(out: Path, batch: SeedBatch, folders: Sequence[Path]) -> None:
    """The batch's checkpoint (every agent's ``state_dict``, one file, written atomically), then
    a copy of each agent's in its seed's run folder, where ``safeoc evaluate`` and
    ``check-critic`` read it. A kill between the two leaves the batch file the one a resume
    reads."""
    state = {
        "format": BATCH_CHECKPOINT_KIND,
        "seeds": torch.tensor(batch.seeds),
        "agents": [agent.state_dict() for agent in batch.agents],
    }
    atomic_write(out / BATCH_CHECKPOINT_FILE, lambda tmp: torch.save(state, tmp))
    for folder, agent_state in zip(folders, state["agents"], strict=True):
        path = RunFolder(folder).checkpoint_file(TRAINER)
        atomic_write(path, lambda tmp, s=agent_state: torch.save(s, tmp))


def load_batch_checkpoint(out: Path, seeds: tuple[int, ...]) -> list[dict[str, Any]]:
    """Every agent's state from the seed batch's checkpoint in ``out`` (of ``seeds``)."""
    path = out / BATCH_CHECKPOINT_FILE
    state = load_checkpoint(path, BATCH_CHECKPOINT_KIND)
    if tuple(state["seeds"].tolist()) != seeds:
        raise CheckpointError(f"{path} holds seeds {state['seeds'].tolist()}, not {list(seeds)}")
    return list(state["agents"])


def train_deep_seeds(
    out: str | os.PathLike[str],
    cfg: PPOCConfig | None = None,
    seeds: tuple[int, ...] = (),
    *,
    folders: Sequence[str | os.PathLike[str]] | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    tensorboard: bool = True,
    max_updates: int | None = None,
    echo: Callable[[str], None] | None = None,
    total_steps: int | None = None,
) -> SeedBatch:
    """Train (or resume) one agent per seed of ``seeds`` in one process (``seeds.SeedBatch``),
    each in its own run folder (config.json with its seed, progress.csv, tb/, a copy of its
    checkpoint, and batch.json naming the batch), as ``train_deep`` trains one.

    ``out`` holds the batch's settings (batch.json) and its checkpoint; the run folders are
    ``folders`` (one per seed; a sweep's own run folders) or ``out/seed_K``. ``resume=True``
    resumes every seed from ``out``. The other arguments are ``train_deep``'s."""
    folder = Path(out)
    if resume:
        cfg, seeds, places = read_batch(folder)
        states = load_batch_checkpoint(folder, seeds)
        cfg = extended(cfg, total_steps, int(states[0]["global_step"]))
        batch = SeedBatch(cfg, seeds)
        for agent, state in zip(batch.agents, states, strict=True):
            agent.load_state_dict(state)
    else:
        if cfg is None or not seeds:
            raise ValueError("a new seed batch needs a configuration and seeds")
        places = (
            [seed_folder(folder, k) for k in seeds] if folders is None else list(map(Path, folders))
        )
        if len(places) != len(seeds):
            raise ValueError(f"{len(seeds)} seeds need as many run folders, got {len(places)}")
        batch = SeedBatch(cfg, seeds)
        note_risk_seeking(cfg.psi, echo)
    note_snapshots(batch.agents[0], echo)
    try:
        if not resume:
            prepare_output_folder(
                folder, "seed batch", overwrite, "pass --resume to continue it or --overwrite"
            )
            for place in places:
                RunFolder(place).prepare(overwrite)
        with run_lock(folder):
            if resume:
                for place, agent in zip(places, batch.agents, strict=True):
                    truncate_progress(RunFolder(place).progress_file, agent.update)
                if total_steps is not None:
                    write_batch_files(folder, batch, places)
            else:
                with removed_on_failure(folder):
                    write_batch_files(folder, batch, places)
                    save_batch_checkpoint(folder, batch, places)  # resumable from its start
            return run_batch_updates(folder, batch, places, progress, tensorboard, max_updates)
    finally:
        batch.close()


def write_batch_files(out: Path, batch: SeedBatch, folders: Sequence[Path]) -> None:
    """batch.json in ``out``, and in each seed's run folder its config.json and a batch.json
    that says it was trained in this batch (the batch's folder, relative, and its seeds)."""
    write_json(out / BATCH_FILE, batch_settings(out, batch.cfg, batch.seeds, folders))
    for place, agent in zip(folders, batch.agents, strict=True):
        run = RunFolder(place)
        run.path.mkdir(parents=True, exist_ok=True)
        run.write_config(asdict(agent.cfg), TRAINER)
        batch_place = os.path.relpath(out, place)
        write_json(run.path / BATCH_FILE, {"batch": batch_place, "seeds": list(batch.seeds)})


def run_batch_updates(
    out: Path,
    batch: SeedBatch,
    folders: Sequence[Path],
    progress: bool,
    tensorboard: bool,
    max_updates: int | None,
) -> SeedBatch:
    """``run_updates`` for a seed batch: every update, each seed's row in its own progress.csv
    and TensorBoard; a checkpoint of the whole batch every ``checkpoint_every`` updates."""
    cfg, lead = batch.cfg, batch.agents[0]
    runs = [RunFolder(place) for place in folders]
    writers: list[Any] = [None] * len(runs)
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        writers = [SummaryWriter(str(run.tensorboard_folder)) for run in runs]
    S = len(batch.seeds)
    bar = tqdm(
        total=cfg.n_updates * cfg.batch_size * S,
        initial=lead.global_step * S,
        unit="step",
        disable=not progress,
        file=sys.stderr,
        desc=f"{cfg.env} psi={cfg.psi} W={cfg.n_options} x{S} seeds",
        leave=False,
    )
    with bar:
        stop = cfg.n_updates if max_updates is None else lead.update + max_updates
        stop = min(cfg.n_updates, stop)
        saved = lead.update
        while lead.update < stop:
            start = time.perf_counter()
            rollouts = batch.collect()
            middle = time.perf_counter()
            stats = batch.learn(rollouts)
            times = (start, middle, time.perf_counter())
            for s, (run, agent) in enumerate(zip(runs, batch.agents, strict=True)):
                check_finite(run.path, agent, stats[s], saved)
                log_update(run, writers[s], progress_row(agent, stats[s], times, S))
            if lead.update % cfg.checkpoint_every == 0 or lead.update == stop:
                save_batch_checkpoint(out, batch, folders)
                saved = lead.update
            bar.set_postfix_str(f"{S * cfg.batch_size / (times[2] - start):.0f} steps/s")
            bar.update(cfg.batch_size * S)
    for writer in writers:
        if writer is not None:
            writer.close()
    return batch
