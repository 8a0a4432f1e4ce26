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
    definition that result.json, the Fig. 5 psi rule and the Fig. 5 report use.

    Args:
        episodic_returns: progress.csv's ``episodic_return`` column, one value per update in
            order (NaN where an update logged none); any array-like of floats.

    Returns:
        The mean, or NaN where none of the last ``FINAL_UPDATES`` updates logged a return.
    """
    tail = np.asarray(episodic_returns, dtype=float)[-FINAL_UPDATES:]
    logged = tail[~np.isnan(tail)]
    return float(logged.mean()) if logged.size else float("nan")


if TYPE_CHECKING:
    import pandas as pd

C = TypeVar("C")


def refuse_two_runs_of_one_setting(runs_dir: Path, keyed: list[tuple[tuple, str]]) -> None:
    """Stop with a ``ValueError`` naming both folders where two finished runs of the
    experiment's folder ``runs_dir`` share the settings that tell its runs apart (``keyed``:
    those settings and the folder's name, per run): they differ in another setting, and either
    could be the experiment's, so a report must not count both."""
    seen: dict[tuple, str] = {}
    for key, name in keyed:
        if key in seen:
            raise ValueError(
                f"{runs_dir} holds two runs of {' '.join(map(str, key))}: {seen[key]} and "
                f"{name} (move the one that is not the experiment's)"
            )
        seen[key] = name


@dataclass(frozen=True)
class RunFolder:
    """The files of one run (see the module docstring); ``trainer`` is known once the config
    is written or read.

    Args:
        path: the run folder (it need not exist yet); kept as ``path``, a ``Path``.
    """

    path: Path

    def __init__(self, path: str | os.PathLike[str]) -> None:
        object.__setattr__(self, "path", Path(path))

    def __str__(self) -> str:
        return str(self.path)

    @property
    def config_file(self) -> Path:
        """The run's settings, trainer and versions.

        Returns:
            ``path / "config.json"``.
        """
        return self.path / CONFIG_FILE

    @property
    def result_file(self) -> Path:
        """A sweep's result row, written when the run is finished.

        Returns:
            ``path / "result.json"``.
        """
        return self.path / RESULT_FILE

    @property
    def metrics_file(self) -> Path:
        """Tabular: one row per trial and episode.

        Returns:
            ``path / "metrics.parquet"``.
        """
        return self.path / METRICS_FILE

    @property
    def progress_file(self) -> Path:
        """Deep: one row per update.

        Returns:
            ``path / "progress.csv"``.
        """
        return self.path / PROGRESS_FILE

    @property
    def eval_folder(self) -> Path:
        """Deep: what ``safeoc evaluate`` writes.

        Returns:
            ``path / "eval"``.
        """
        return self.path / EVAL_FOLDER

    @property
    def evaluation_file(self) -> Path:
        """Deep: ``safeoc evaluate``'s roll-outs of the final policy.

        Returns:
            ``path / "eval" / "evaluation.json"``.
        """
        return self.eval_folder / EVALUATION_FILE

    @property
    def tensorboard_folder(self) -> Path:
        """Deep: TensorBoard logs.

        Returns:
            ``path / "tb"``.
        """
        return self.path / TENSORBOARD_FOLDER

    def checkpoint_file(self, trainer: str) -> Path:
        """The checkpoint of a run of ``trainer``.

        Args:
            trainer: ``"tabular"`` or ``"deep"``.

        Returns:
            ``path / "checkpoint.npz"`` (tabular) or ``path / "checkpoint.pt"`` (deep).

        Raises:
            KeyError: where ``trainer`` is neither.
        """
        return self.path / CHECKPOINT_FILES[trainer]

    # -- what the folder holds -----------------------------------------------------------

    def has_config(self) -> bool:
        """Whether the folder holds a run's settings.

        Returns:
            True where ``config.json`` is a file.
        """
        return self.config_file.is_file()

    def has_checkpoint(self, trainer: str) -> bool:
        """Whether the folder holds a checkpoint of ``trainer``.

        Args:
            trainer: ``"tabular"`` or ``"deep"``.

        Returns:
            True where ``checkpoint_file(trainer)`` is a file.

        Raises:
            KeyError: where ``trainer`` is neither.
        """
        return self.checkpoint_file(trainer).is_file()

    def is_finished(self) -> bool:
        """A sweep's run is finished once its result row is written.

        Returns:
            True where ``result.json`` is a file.
        """
        return self.result_file.is_file()

    def require_config(self) -> None:
        """Refuse a folder that is not a run folder.

        Raises:
            CheckpointError: (a ``ValueError``) where the folder holds no ``config.json``.
        """
        if not self.has_config():
            raise CheckpointError(f"{self.path} is not a safeoc run folder (no {CONFIG_FILE})")

    def trainer(self) -> str:
        """Which trainer made the run, from ``config.json``.

        Returns:
            ``"tabular"`` or ``"deep"``.

        Raises:
            CheckpointError: where there is no ``config.json`` or it names no known trainer.
            ValueError: where ``config.json`` is not a JSON object.
        """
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
        trainer's config (which needs that trainer's dependencies).

        Returns:
            The settings, field name -> value, with ``config_version`` (without ``trainer``
            and ``safeoc_version``).

        Raises:
            CheckpointError: where there is no ``config.json``.
            ValueError: where it is not a JSON object or comes from a newer safeoc.
        """
        self.require_config()
        return read_config(self.config_file)

    def load_config(self, cls: type[C]) -> C:
        """The saved configuration as ``cls``, whose ``from_dict(data, where)`` checks every
        field and names this file in its errors.

        Args:
            cls: the config class (``TabularRunConfig``, ``PPOCConfig``).

        Returns:
            The configuration, an instance of ``cls``.

        Raises:
            CheckpointError: where there is no ``config.json``.
            ValueError: where it is damaged, comes from a newer safeoc, or a field is missing
                or bad (``cls.from_dict``).
        """
        self.require_config()
        saved = read_config(self.config_file)
        return cls.from_dict(saved, str(self.config_file))  # type: ignore[attr-defined, no-any-return]

    def write_config(self, settings: dict[str, Any], trainer: str) -> Path:
        """``config.json``: the settings, the trainer, safeoc's and the format's versions.

        Args:
            settings: the configuration's fields (its ``to_dict()``), JSON-serialisable.
            trainer: ``"tabular"`` or ``"deep"``.

        Returns:
            The path of the written ``config.json``.
        """
        data = {**settings, "trainer": trainer, "safeoc_version": safeoc.__version__}
        return write_json(self.config_file, data | {"config_version": CONFIG_VERSION})

    def prepare(self, overwrite: bool) -> None:
        """Make the folder for a new run: an existing one is refused unless ``overwrite``,
        and then replaced only if safeoc made it (``io.prepare_output_folder``).

        Args:
            overwrite: replace an existing folder that holds files.

        Raises:
            ValueError: where the path is a file, or the folder holds files and ``overwrite``
                is false, or it may not be removed (not safeoc's, in use, or the current
                directory or one of its parents).
        """
        prepare_output_folder(
            self.path, "run", overwrite, "pass --resume to continue it or --overwrite to replace it"
        )

    # -- results ---------------------------------------------------------------------------

    def read_result(self) -> dict[str, Any]:
        """A sweep's result row of the run, from ``result.json``.

        Returns:
            The row, column name -> value.

        Raises:
            ValueError: where ``result.json`` is not a JSON object.
        """
        return read_table(self.result_file)

    def write_result(self, row: dict[str, Any]) -> Path:
        """Write the run's result row, marking it finished (``is_finished``).

        Args:
            row: the result row, column name -> value, JSON-serialisable.

        Returns:
            The path of the written ``result.json``.
        """
        return write_json(self.result_file, row)

    def read_metrics(self) -> pd.DataFrame:
        """Tabular: one row per trial and episode.

        Returns:
            The table of ``metrics.parquet``.
        """
        return read_parquet(self.metrics_file)

    def read_progress(self) -> pd.DataFrame:
        """Deep: one row per update (columns as ``deep.training`` logs them).

        Returns:
            The table of ``progress.csv``.
        """
        import pandas as pd  # ~0.4 s to import: only where a table is read

        return pd.read_csv(self.progress_file)

    def read_evaluation(self) -> dict[str, Any] | None:
        """Deep: the final policy's evaluation, or None before ``safeoc evaluate``.

        Returns:
            The object of ``eval/evaluation.json``, or None where that file does not exist.
        """
        return read_json(self.evaluation_file) if self.evaluation_file.is_file() else None
