"""Snapshots of environment state as arrays, so that a resumed run continues exactly.

Exact: MuJoCo environments (``qpos``, ``qvel``, ``act``, ``ctrl``, ``qacc_warmstart``,
``time``), classic-control environments with a ``state`` array, toy-text ones (``s``) and
MinAtar's games (their variables as JSON text and arrays, their ``RandomState``), with the
``TimeLimit`` step counter and the environment's generator. Any other environment is
snapshotted by its generator only: on restore it starts a new episode. An environment with more
state of its own (a counter) may define ``extra_state() -> dict[str, np.ndarray]`` and
``set_extra_state(arrays)``; its arrays travel under ``extra_NAME`` keys (the risky MuJoCo
tasks keep their episode's penalty count so).
"""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import numpy as np

from safeoc.checkpoint import generator_from_state, generator_state

MUJOCO_FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart")
EXTRA_PREFIX = "extra_"


def _time_limit(env: gym.Env) -> Any:
    while env is not None:
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        env = getattr(env, "env", None)
    return None


def snapshot(env: gym.Env) -> dict[str, np.ndarray]:
    """Arrays that restore ``env`` (see the module docstring)."""
    base = env.unwrapped
    out: dict[str, np.ndarray] = {"rng": generator_state(base.np_random)}
    if hasattr(base, "data") and hasattr(base, "model"):
        for name in MUJOCO_FIELDS:
            out[name] = np.array(getattr(base.data, name), dtype=np.float64)
        out["time"] = np.array(base.data.time, dtype=np.float64)
    elif is_minatar(base):
        out |= minatar_snapshot(base.game)
    elif getattr(base, "state", None) is not None:
        out["state"] = np.array(base.state, dtype=np.float64)
        steps_beyond = getattr(base, "steps_beyond_terminated", None)
        out["steps_beyond"] = np.array(-1 if steps_beyond is None else steps_beyond)
    elif is_toy_text(base):
        out["s"] = np.array(int(base.s), dtype=np.int64)
        last = getattr(base, "lastaction", None)
        out["lastaction"] = np.array(-1 if last is None else int(last), dtype=np.int64)
    else:
        out["restart"] = np.array(1, dtype=np.int64)
    extra = getattr(base, "extra_state", None)
    if callable(extra):
        out |= {EXTRA_PREFIX + k: np.asarray(v) for k, v in extra().items()}
    limit = _time_limit(env)
    if limit is not None:
        out["elapsed"] = np.array(limit._elapsed_steps or 0, dtype=np.int64)
    return out


def is_toy_text(base: gym.Env) -> bool:
    return isinstance(getattr(base, "P", None), dict) and hasattr(base, "s")


def is_minatar(base: gym.Env) -> bool:
    """A MinAtar game behind Gymnasium (``minatar.gym.BaseEnv``: ``game.env`` is the game)."""
    game = getattr(base, "game", None)
    return type(base).__module__.startswith("minatar") and hasattr(game, "env")


MINATAR_FIXED = ("channels", "action_map", "random")  # set by the game's constructor


def minatar_snapshot(game: Any) -> dict[str, np.ndarray]:
    """A MinAtar game's state: its variables (ints, bools, lists: JSON text as bytes; arrays
    apart), the wrapper's last action for sticky actions, and the ``RandomState`` that draws
    spawns and sticky actions (``get_state``: the Mersenne Twister's key, position and the
    cached Gaussian)."""
    plain, arrays = {"last_action": int(game.last_action)}, {}
    for name, value in vars(game.env).items():
        if name in MINATAR_FIXED:
            continue
        if isinstance(value, np.ndarray):
            arrays["minatar_array_" + name] = value.copy()
        else:
            plain[name] = value
    kind, key, pos, has_gauss, gauss = game.random.get_state()
    if kind != "MT19937":
        raise ValueError(f"MinAtar's generator is {kind}, not MT19937: it cannot be snapshotted")
    text = json.dumps(plain, sort_keys=True, default=numpy_scalar).encode()
    return {
        "minatar_state": np.frombuffer(text, dtype=np.uint8).copy(),
        "minatar_rng_key": np.asarray(key, dtype=np.uint32).copy(),
        "minatar_rng_rest": np.array([pos, has_gauss, gauss], dtype=np.float64),
        **arrays,
    }


def numpy_scalar(value: Any) -> Any:
    """A NumPy scalar of a game's lists as the Python number JSON writes."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"a MinAtar game variable of type {type(value).__name__} cannot be saved")


def minatar_restore(game: Any, snap: dict[str, np.ndarray]) -> None:
    """Put a MinAtar game back in the state of ``minatar_snapshot``."""
    plain = json.loads(bytes(snap["minatar_state"]).decode())
    game.last_action = plain.pop("last_action")
    for name, value in plain.items():
        setattr(game.env, name, value)
    for key, value in snap.items():
        if key.startswith("minatar_array_"):
            setattr(game.env, key.removeprefix("minatar_array_"), value.copy())
    pos, has_gauss, gauss = snap["minatar_rng_rest"]
    game.random.set_state(("MT19937", snap["minatar_rng_key"], int(pos), int(has_gauss), gauss))


def reseed(env: gym.Env, seed: np.random.SeedSequence) -> None:
    """Give ``env`` fresh randomness from ``seed`` and leave its state as it is: Gymnasium's
    generator ``np_random`` (``default_rng(seed)``) and, for a MinAtar game, the
    ``RandomState`` that draws its spawns and sticky actions (seeded by the first 32-bit word
    of ``seed``), so that copies restored to one snapshot and reseeded differently draw their
    noise independently."""
    base = env.unwrapped
    base._np_random = np.random.default_rng(seed)
    if is_minatar(base):
        base.game.seed(int(seed.generate_state(1)[0]))


def can_snapshot(env: gym.Env) -> bool:
    """Whether ``snapshot`` holds the whole state of ``env`` (MuJoCo, classic control with a
    ``state`` array, toy text), so that a resumed run continues its episodes exactly."""
    base = env.unwrapped
    mujoco_like = hasattr(base, "data") and hasattr(base, "model")
    known = mujoco_like or is_toy_text(base) or is_minatar(base)
    return known or getattr(base, "state", None) is not None


def restore(env: gym.Env, snap: dict[str, np.ndarray]) -> Any:
    """Put ``env`` back in the state of ``snapshot``; return None, or for an environment that
    cannot be snapshotted the observation of a new episode (reset with the restored
    generator), which replaces the episode that was running."""
    base = env.unwrapped
    base._np_random = generator_from_state(snap["rng"])
    if "restart" in snap:
        obs, _ = env.reset()
        return obs
    if "minatar_state" in snap:
        minatar_restore(base.game, snap)
    elif "s" in snap:
        base.s = int(snap["s"])
        last = int(snap["lastaction"])
        base.lastaction = None if last < 0 else last
    elif "qpos" in snap:
        import mujoco

        for name in MUJOCO_FIELDS:
            getattr(base.data, name)[:] = snap[name]
        base.data.time = float(snap["time"])
        mujoco.mj_forward(base.model, base.data)
        base.data.qacc_warmstart[:] = snap["qacc_warmstart"]
    else:
        base.state = np.array(
            snap["state"],
            dtype=np.asarray(base.state).dtype if base.state is not None else np.float64,
        )
        if hasattr(base, "steps_beyond_terminated"):
            sb = int(snap["steps_beyond"])
            base.steps_beyond_terminated = None if sb < 0 else sb
    extra = {k.removeprefix(EXTRA_PREFIX): v for k, v in snap.items() if k.startswith(EXTRA_PREFIX)}
    if extra and callable(getattr(base, "set_extra_state", None)):
        base.set_extra_state(extra)
    limit = _time_limit(env)
    if limit is not None and "elapsed" in snap:
        limit._elapsed_steps = int(snap["elapsed"])
    return None
