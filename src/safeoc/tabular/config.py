"""Settings of a tabular run: the environment, trials, episodes, seed and the algorithm's
``SOCConfig``; one docstring per field (its first line is the field's command-line help)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from safeoc.checks import check_int
from safeoc.io import require_fields
from safeoc.tabular.soc import SOCConfig


@dataclass(frozen=True)
class TabularRunConfig:
    """Everything that determines a tabular run's result (field docstrings: as ``SOCConfig``)."""

    env: str = "safeoc/FrozenFourRooms-v0"
    """Environment id (Discrete spaces and an exact model; docs/own-environment.md)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Environment arguments, as JSON on the command line, e.g. '{"is_slippery": false}'."""
    trials: int = 50
    """Independent trials (each its own tables and generator)."""
    episodes: int = 2000
    """Episodes per trial."""
    seed: int = 0
    """Seed of every trial's generator (``trial_generators``)."""
    max_episode_steps: int | None = None
    """Time limit in steps (none: the environment's own)."""
    checkpoint_every: int = 100
    """Episodes between checkpoints."""
    soc: SOCConfig = field(default_factory=SOCConfig)
    """The algorithm's settings."""

    def __post_init__(self) -> None:
        if not isinstance(self.env, str):
            raise ValueError(f"env must be an environment id, got {self.env!r}")
        if not isinstance(self.env_kwargs, dict):
            raise ValueError(f"env_kwargs must be a table of arguments, got {self.env_kwargs!r}")
        for name in ("trials", "episodes", "checkpoint_every"):
            check_int(name, getattr(self, name), 1)
        check_int("seed", self.seed, 0)
        if self.max_episode_steps is not None:
            check_int("max_episode_steps", self.max_episode_steps, 1)
        if not isinstance(self.soc, SOCConfig):
            raise ValueError(f"soc must be the algorithm's settings, got {self.soc!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_settings(cls, flat: dict[str, Any]) -> TabularRunConfig:
        """The config of flat settings: ``SOCConfig`` fields go to ``soc``, the rest to the
        run (a sweep's table, the command line's options)."""
        soc_names = {f.name for f in fields(SOCConfig)}
        soc = SOCConfig(**{k: v for k, v in flat.items() if k in soc_names})
        return cls(**{k: v for k, v in flat.items() if k not in soc_names}, soc=soc)

    def settings(self) -> dict[str, Any]:
        """Inverse of ``from_settings``: every field, flat."""
        data = self.to_dict()
        soc = data.pop("soc")
        return {**data, **soc}

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "the config") -> TabularRunConfig:
        """The config of a saved ``to_dict`` (every field present: none is defaulted)."""
        data = {k: v for k, v in data.items() if k not in ("trainer", "safeoc_version")}
        data.pop("config_version", None)
        require_fields(data, {f.name for f in fields(cls)}, OPERATIONAL, where)
        soc = data.pop("soc")
        if not isinstance(soc, dict):
            raise ValueError(f"{where}: soc must be a table of settings, got {soc!r}")
        require_fields(soc, {f.name for f in fields(SOCConfig)}, frozenset(), f"{where} (soc)")
        try:
            return cls(**data, soc=SOCConfig(**soc))
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None


# Fields that change how a run goes, not what it computes: a saved config may lack them.
OPERATIONAL = frozenset({"checkpoint_every"})
