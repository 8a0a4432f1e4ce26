"""Run folders: the one place that knows what a run of either trainer leaves on disk.

A run folder holds::

    config.json          every setting, the trainer ("tabular" or "deep"), safeoc's version
                         and the format's (``io.CONFIG_VERSION``)
    checkpoint.npz       tabular: the tables, every trial's generator state, the episode count
    checkpoint.pt        deep: network, optimiser, normalisers, generators, environments
    metrics.parquet      tabular: one row per trial and episode
    progress.csv         deep: one row per update
    result.json          written by a sweep when the run is finished (its result row)
    eval/evaluation.json deep: ``safeoc evaluate``'s roll-outs of the final policy
    tb/                  deep: TensorBoard logs

Every file is written atomically (``io.atomic_write``); the trainers, the evaluators, the
sweeps and the reproductions reach these files only through ``RunFolder``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

import safeoc
from safeoc.checkpoint import CheckpointError
from safeoc.io import (
    CONFIG_VERSION,
    prepare_output_folder,
    read_config,
    read_json,
    read_parquet,
    read_table,
    write_json,
)

CONFIG_FILE = "config.json"
RESULT_FILE = "result.json"
METRICS_FILE = "metrics.parquet"
PROGRESS_FILE = "progress.csv"
EVAL_FOLDER = "eval"
EVALUATION_FILE = "evaluation.json"
TENSORBOARD_FOLDER = "tb"
CHECKPOINT_FILES = {"tabular": "checkpoint.npz", "deep": "checkpoint.pt"}
TRAINERS = tuple(CHECKPOINT_FILES)
FINAL_UPDATES = 50
"""A deep run's final return averages its last ``FINAL_UPDATES`` logged returns."""


def deep_final_return(episodic_returns: Any) -> float:
    """A deep run's final return: the mean of the last ``FINAL_UPDATES`` values of
    progress.csv's ``episodic_return`` (each the mean undiscounted return of the last 100
    training episodes at that update), updates that logged none (NaN) left out. The one
    definition that result.json, the Fig. 5 psi rule and the Fig. 5 report use."""
    tail = np.asarray(episodic_returns, dtype=float)[-FINAL_UPDATES:]
    logged = tail[~np.isnan(tail)]
    return float(logged.mean()) if logged.size else float("nan")


if TYPE_CHECKING:
    import pandas as pd

C = TypeVar("C")


@dataclass(frozen=True)
class RunFolder:
    """The files of one run (see the module docstring); ``trainer`` is known once the config
    is written or read."""

    path: Path

    def __init__(self, path: str | os.PathLike[str]) -> None:
        object.__setattr__(self, "path", Path(path))

    def __str__(self) -> str:
        return str(self.path)

    @property
    def config_file(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def result_file(self) -> Path:
        return self.path / RESULT_FILE

    @property
    def metrics_file(self) -> Path:
        return self.path / METRICS_FILE

    @property
    def progress_file(self) -> Path:
        return self.path / PROGRESS_FILE

    @property
    def eval_folder(self) -> Path:
        return self.path / EVAL_FOLDER

    @property
    def evaluation_file(self) -> Path:
        return self.eval_folder / EVALUATION_FILE

    @property
    def tensorboard_folder(self) -> Path:
        return self.path / TENSORBOARD_FOLDER

    def checkpoint_file(self, trainer: str) -> Path:
        return self.path / CHECKPOINT_FILES[trainer]

    # -- what the folder holds -----------------------------------------------------------

    def has_config(self) -> bool:
        return self.config_file.is_file()

    def has_checkpoint(self, trainer: str) -> bool:
        return self.checkpoint_file(trainer).is_file()

    def is_finished(self) -> bool:
        """A sweep's run is finished once its result row is written."""
        return self.result_file.is_file()

    def require_config(self) -> None:
        if not self.has_config():
            raise CheckpointError(f"{self.path} is not a safeoc run folder (no {CONFIG_FILE})")

    def trainer(self) -> str:
        """Which trainer made the run, from ``config.json``."""
        self.require_config()
        trainer = read_table(self.config_file).get("trainer")
        if trainer not in TRAINERS:
            raise CheckpointError(
                f"{self.config_file} does not say which trainer made the run "
                f"(trainer {trainer!r}, expected one of {list(TRAINERS)})"
            )
        return str(trainer)

    # -- config ----------------------------------------------------------------------------

    def read_settings(self) -> dict[str, Any]:
        """The saved settings as a plain table (``io.read_config``), without building the
        trainer's config (which needs that trainer's dependencies)."""
        self.require_config()
        return read_config(self.config_file)

    def load_config(self, cls: type[C]) -> C:
        """The saved configuration as ``cls``, whose ``from_dict(data, where)`` checks every
        field and names this file in its errors."""
        self.require_config()
        saved = read_config(self.config_file)
        return cls.from_dict(saved, str(self.config_file))  # type: ignore[attr-defined, no-any-return]

    def write_config(self, settings: dict[str, Any], trainer: str) -> Path:
        """``config.json``: the settings, the trainer, safeoc's and the format's versions."""
        data = {**settings, "trainer": trainer, "safeoc_version": safeoc.__version__}
        return write_json(self.config_file, data | {"config_version": CONFIG_VERSION})

    def prepare(self, overwrite: bool) -> None:
        """Make the folder for a new run: an existing one is refused unless ``overwrite``,
        and then replaced only if safeoc made it (``io.prepare_output_folder``)."""
        prepare_output_folder(
            self.path, "run", overwrite, "pass --resume to continue it or --overwrite to replace it"
        )

    # -- results ---------------------------------------------------------------------------

    def read_result(self) -> dict[str, Any]:
        return read_table(self.result_file)

    def write_result(self, row: dict[str, Any]) -> Path:
        return write_json(self.result_file, row)

    def read_metrics(self) -> pd.DataFrame:
        """Tabular: one row per trial and episode."""
        return read_parquet(self.metrics_file)

    def read_progress(self) -> pd.DataFrame:
        """Deep: one row per update (columns as ``deep.training`` logs them)."""
        import pandas as pd  # ~0.4 s to import: only where a table is read

        return pd.read_csv(self.progress_file)

    def read_evaluation(self) -> dict[str, Any] | None:
        """Deep: the final policy's evaluation, or None before ``safeoc evaluate``."""
        return read_json(self.evaluation_file) if self.evaluation_file.is_file() else None
