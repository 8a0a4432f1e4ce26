"""Environments of safeoc and their registration with Gymnasium."""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types

import gymnasium as gym

from safeoc.envs.fourrooms import (
    DEFAULT_GOAL,
    FOUR_ROOMS_LAYOUT,
    FROZEN_FOUR_ROOMS_LAYOUT,
    FourRoomsEnv,
    GridLayout,
    parse_layout,
)
from safeoc.envs.model import TabularModel, tabular_model

ENV_IDS = ("safeoc/FrozenFourRooms-v0", "safeoc/FourRooms-v0")
MAX_EPISODE_STEPS = 500

POINT_ENV_ID = "safeoc/PointFourRooms-v0"
"""The continuous frozen four rooms (``envs/point.py``), ``POINT_MAX_EPISODE_STEPS`` steps."""
POINT_MAX_EPISODE_STEPS = 1000

RISKY_ENV_IDS = ("safeoc/RiskyHalfCheetah-v0", "safeoc/RiskyHopper-v0", "safeoc/RiskyWalker2d-v0")
"""The risky MuJoCo tasks of O-RAAC (``envs/risky.py``, docs/risky-envs.md); they need MuJoCo
(the ``deep`` extra), which is imported only when one is made."""
RISKY_MAX_EPISODE_STEPS = 1000


def register_envs() -> None:
    """Register the safeoc environments (idempotent).

    Registers ``ENV_IDS`` (the four rooms, ``MAX_EPISODE_STEPS`` steps), ``POINT_ENV_ID``
    (``POINT_MAX_EPISODE_STEPS``) and ``RISKY_ENV_IDS`` (``RISKY_MAX_EPISODE_STEPS`` steps)
    with Gymnasium, each one only if it is not registered yet.
    """
    entry = "safeoc.envs.fourrooms:FourRoomsEnv"
    layouts = {ENV_IDS[0]: FROZEN_FOUR_ROOMS_LAYOUT, ENV_IDS[1]: FOUR_ROOMS_LAYOUT}
    for env_id, layout in layouts.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=entry,
                max_episode_steps=MAX_EPISODE_STEPS,
                kwargs={"layout": layout},
            )
    if POINT_ENV_ID not in gym.registry:
        gym.register(
            id=POINT_ENV_ID,
            entry_point="safeoc.envs.point:PointFourRoomsEnv",
            max_episode_steps=POINT_MAX_EPISODE_STEPS,
        )
    classes = ("RiskyHalfCheetahEnv", "RiskyHopperEnv", "RiskyWalker2dEnv")
    for env_id, name in zip(RISKY_ENV_IDS, classes, strict=True):
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=f"safeoc.envs.risky:{name}",
                max_episode_steps=RISKY_MAX_EPISODE_STEPS,
            )


register_envs()


def check_env_id(env_id: str) -> None:
    """``env_id`` has one of the forms ``gymnasium.make`` accepts: ``Id`` (``Hopper-v5``,
    ``safeoc/FourRooms-v0``) or ``module:Id`` (the module is imported first).

    Args:
        env_id: the environment id to check (only its form: whether it is registered is
            ``make_env``'s concern).

    Raises:
        ValueError: where ``env_id`` is not a string, or has more than one ``:`` or a blank
            part.
    """
    parts = env_id.split(":") if isinstance(env_id, str) else []
    if not parts or len(parts) > 2 or not all(p.strip() for p in parts):
        raise ValueError(
            f"bad environment id {env_id!r}: expected Id (e.g. 'Hopper-v5', "
            "'safeoc/FourRooms-v0') or module:Id (e.g. 'my_envs:MyEnv-v0')"
        )


def register_minatar(env_id: str) -> None:
    """Register MinAtar's games (``MinAtar/Breakout-v1``, ...) with Gymnasium.

    Args:
        env_id: the id asked for, named in the error.

    Raises:
        ValueError: where the ``minatar`` package is not installed (naming the extra).
    """
    missing = ValueError(f"{env_id} needs the MinAtar package: pip install -e '.[minatar]'")
    if importlib.util.find_spec("minatar") is None:
        raise missing
    for name in MINATAR_PLOTTING:
        import_lazily(name)
    try:
        import minatar.gym
    except ImportError:
        raise missing from None
    minatar.gym.register_envs()


MINATAR_PLOTTING = ("seaborn", "matplotlib.pyplot")
"""What ``minatar`` imports to draw its games (~3.5 s: seaborn brings pandas and scipy), read
only when a game is rendered."""


def import_lazily(name: str) -> None:
    """Put a ``DeferredModule`` for module ``name`` into ``sys.modules``; nothing happens where
    ``name`` is imported already or not installed."""
    if name in sys.modules:
        return
    spec = importlib.util.find_spec(name)
    if spec is not None:
        sys.modules[name] = DeferredModule(name, spec)


class DeferredModule(types.ModuleType):
    """A stand-in for module ``name`` that imports it at the first access to an attribute the
    stand-in lacks and from then on hands every such access on to it (the real module replaces
    the stand-in in ``sys.modules``). Unlike ``importlib.util.LazyLoader``'s modules, neither
    an ``import name`` statement (it reads ``__spec__``) nor ``inspect.getmodule``, which the
    compiler calls and which reads every module's ``__file__``, loads it: the stand-in has
    both."""

    def __init__(self, name: str, spec: importlib.machinery.ModuleSpec) -> None:
        super().__init__(name)
        self.__spec__ = spec
        self.__file__ = spec.origin

    def __getattr__(self, attr: str) -> object:
        real = self.__dict__.get("_real")
        if real is None:
            if sys.modules.get(self.__name__) is self:
                del sys.modules[self.__name__]
            real = self.__dict__["_real"] = importlib.import_module(self.__name__)
        return getattr(real, attr)


def register_ale(env_id: str) -> None:
    """Register the Arcade Learning Environment's games (``ALE/Breakout-v5``, ...) with
    Gymnasium; their ROMs ship with ``ale-py``.

    Args:
        env_id: the id asked for, named in the error.

    Raises:
        ValueError: where ``ale-py`` is not installed (naming the extra).
    """
    try:
        import ale_py
    except ImportError:
        raise ValueError(f"{env_id} needs ale-py: pip install -e '.[atari]'") from None
    gym.register_envs(ale_py)


def make_env(env_id: str, **kwargs: object) -> gym.Env:
    """``gymnasium.make`` whose failures are one-line ``ValueError``s: an unknown id, a
    ``module:Id`` whose module does not import, arguments the environment does not take,
    an id of neither accepted form (``check_env_id``).

    Args:
        env_id: the environment id, ``Id`` or ``module:Id``.
        **kwargs: keyword arguments of ``gymnasium.make`` (the environment's arguments, or
            ``max_episode_steps``, ``render_mode``, ...).

    Returns:
        The environment, with the wrappers ``gymnasium.make`` adds (time limit, checks).

    Raises:
        ValueError: where the id is malformed or unknown, its module does not import, or the
            environment does not take ``kwargs``.
    """
    check_env_id(env_id)
    if env_id.startswith("MinAtar/") and env_id not in gym.registry:
        register_minatar(env_id)
    if env_id.startswith("ALE/") and env_id not in gym.registry:
        register_ale(env_id)
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as err:
        raise ValueError(f"unknown environment {env_id!r} ({err})") from None
    except ImportError as err:
        raise ValueError(f"environment {env_id!r}: {str(err).splitlines()[0]}") from None
    except TypeError as err:
        # Gymnasium appends the creator's whole kwargs (a grid layout, say) to the cause.
        cause = str(err).split(" was raised from the environment creator")[0]
        raise ValueError(f"bad env_kwargs {kwargs!r} for {env_id!r} ({cause})") from None


__all__ = [
    "DEFAULT_GOAL",
    "ENV_IDS",
    "FOUR_ROOMS_LAYOUT",
    "FROZEN_FOUR_ROOMS_LAYOUT",
    "MAX_EPISODE_STEPS",
    "POINT_ENV_ID",
    "RISKY_ENV_IDS",
    "RISKY_MAX_EPISODE_STEPS",
    "FourRoomsEnv",
    "GridLayout",
    "TabularModel",
    "check_env_id",
    "make_env",
    "parse_layout",
    "register_envs",
    "tabular_model",
]
