"""Snapshots of environment state as arrays, so that a resumed run continues exactly.

Supported: MuJoCo environments (``qpos``, ``qvel``, ``act``, ``ctrl``, ``qacc_warmstart``,
``time``), classic-control environments with a ``state`` array, the ``TimeLimit`` step counter
and the environment's generator.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from safeoc.checkpoint import generator_from_state, generator_state

MUJOCO_FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart")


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
    elif getattr(base, "state", None) is not None:
        out["state"] = np.array(base.state, dtype=np.float64)
        steps_beyond = getattr(base, "steps_beyond_terminated", None)
        out["steps_beyond"] = np.array(-1 if steps_beyond is None else steps_beyond)
    else:
        raise ValueError(
            f"cannot snapshot {type(base).__name__}: resume needs MuJoCo or a "
            "classic-control environment"
        )
    limit = _time_limit(env)
    if limit is not None:
        out["elapsed"] = np.array(limit._elapsed_steps or 0, dtype=np.int64)
    return out


def restore(env: gym.Env, snap: dict[str, np.ndarray]) -> None:
    """Put ``env`` back in the state of ``snapshot``."""
    base = env.unwrapped
    base._np_random = generator_from_state(snap["rng"])
    if "qpos" in snap:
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
    limit = _time_limit(env)
    if limit is not None and "elapsed" in snap:
        limit._elapsed_steps = int(snap["elapsed"])
