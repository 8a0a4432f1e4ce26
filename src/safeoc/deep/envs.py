"""Batches of environments for Safe-PPOC's rollouts: stepped in turn in this process, or the
first here and each other one in a child process, stepped at the same time.

Both step the same environments the same way (an episode that ends resets in the same step and
its last observation is returned apart, as Gymnasium's vector environments do in same-step
autoreset mode), so the choice changes the speed of a run, never its numbers; both snapshot and
restore every environment's state, so a resumed run continues exactly
(``tests/test_deep.py::test_subprocess_environments_equal_in_process_ones``).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from typing import Any, NamedTuple, Protocol

import gymnasium as gym
import numpy as np

from safeoc.deep.envstate import can_snapshot, restore, snapshot
from safeoc.envs import make_env as safeoc_make_env

Step = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class Environments(Protocol):
    single_observation_space: gym.spaces.Space[Any]
    single_action_space: gym.spaces.Space[Any]
    image: Image | None

    def reset(self, seed: list[int]) -> np.ndarray: ...
    def step(self, actions: np.ndarray) -> Step: ...
    def snapshots(self) -> list[dict[str, np.ndarray]]: ...
    def exact_snapshots(self) -> bool: ...
    def restore(self, snapshots: list[dict[str, np.ndarray]]) -> list[Any]: ...
    def close(self) -> None: ...


class Image(NamedTuple):
    """An image observation before flattening: its shape H x W x C and the largest value of a
    pixel (1 for MinAtar's booleans, 255 for bytes)."""

    shape: tuple[int, int, int]
    high: float


def image_of(env: gym.Env) -> Image | None:
    """The image behind a flattened observation (a ``Box`` of three dimensions), or None."""
    if not isinstance(env, gym.wrappers.FlattenObservation):
        return None
    space = env.env.observation_space
    if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 3):
        return None
    high = float(np.max(space.high))
    return Image(tuple(int(n) for n in space.shape), high if np.isfinite(high) else 1.0)


ATARI_FRAME_SKIP = 4
ATARI_FRAME_STACK = 4
ATARI_NOOP_MAX = 30
ATARI_SCREEN = 84


def is_atari(env_id: str) -> bool:
    """Whether ``env_id`` is an Arcade Learning Environment game (``ALE/Name-v5``)."""
    return env_id.startswith("ALE/")


def make_atari(env_id: str, env_kwargs: dict[str, Any], **extra: Any) -> gym.Env:
    """An ALE game with the standard preprocessing (Machado et al., 2018; Mnih et al., 2015):
    up to 30 no-op actions at each reset, frame skip 4 (max over the last two frames), 84 x 84
    grey frames, the last 4 stacked, channel last (84 x 84 x 4 bytes). Sticky actions (0.25
    in v5) and the game's full episode stay as ``gymnasium.make`` sets them; rewards are left
    as the game's here (training clips their sign: ``PPOCConfig.sign_rewards``)."""
    if "frameskip" in env_kwargs:
        raise ValueError(
            f"{env_id!r}: env_kwargs frameskip is not accepted: ALE games are preprocessed "
            f"with a frame skip of {ATARI_FRAME_SKIP}"
        )
    env = safeoc_make_env(env_id, frameskip=1, **env_kwargs, **extra)
    env = gym.wrappers.AtariPreprocessing(
        env,
        noop_max=ATARI_NOOP_MAX,
        frame_skip=ATARI_FRAME_SKIP,
        screen_size=ATARI_SCREEN,
        grayscale_obs=True,
    )
    env = gym.wrappers.FrameStackObservation(env, ATARI_FRAME_STACK)
    stacked = env.observation_space
    space = gym.spaces.Box(0, 255, (*stacked.shape[1:], stacked.shape[0]), np.uint8)
    return gym.wrappers.TransformObservation(env, channel_last, space)


def channel_last(frames: np.ndarray) -> np.ndarray:
    """Stacked frames (C, H, W) as an H x W x C image."""
    return np.moveaxis(frames, 0, -1)


def make_env(env_id: str, env_kwargs: dict[str, Any], **extra: Any) -> gym.Env:
    """The environment as Safe-PPOC sees it: ``gymnasium.make(env_id, **env_kwargs)`` (a
    ``module:Id`` imports the module; an ALE game is preprocessed by ``make_atari``), with
    observations that are not a flat ``Box`` (a ``Discrete`` one, an image, a ``Dict`` or
    ``Tuple``) flattened by Gymnasium's ``FlattenObservation``: one-hot codes for the
    discrete parts, the rest concatenated."""
    if is_atari(env_id):
        env = make_atari(env_id, env_kwargs, **extra)
    else:
        env = safeoc_make_env(env_id, **env_kwargs, **extra)
    space = env.observation_space
    if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
        try:
            env = gym.wrappers.FlattenObservation(env)
        except (NotImplementedError, TypeError, ValueError) as err:
            env.close()
            raise ValueError(
                f"{env_id!r}: its {type(space).__name__} observations cannot be flattened ({err})"
            ) from None
    return env


CHECK_WRAPPERS = (gym.wrappers.PassiveEnvChecker, gym.wrappers.OrderEnforcing)


def without_step_checks(env: gym.Env) -> gym.Env:
    """``env`` without Gymnasium's per-step checking wrappers, for an environment already reset
    and stepped: ``PassiveEnvChecker`` (its checks run at the first reset and the first step
    only) and ``OrderEnforcing`` (it refuses a step before the first reset). Every other wrapper
    (the time limit, observation transforms) stays where it was, so the steps are the same."""
    while isinstance(env, CHECK_WRAPPERS):
        env = env.env
    outer = env
    while isinstance(outer, gym.Wrapper):
        inner = outer.env
        if isinstance(inner, CHECK_WRAPPERS):
            outer.env = inner.env
        else:
            outer = inner
    return env


def step_and_reset(env: gym.Env, action: Any) -> tuple[Any, float, bool, bool, Any]:
    """One step; an episode that ends is reset at once. Returns the next observation (after
    any reset), reward, terminated, truncated and the final observation (None if it went on)."""
    obs, reward, term, trunc, _ = env.step(action)
    if term or trunc:
        final = obs
        obs, _ = env.reset()
        return obs, float(reward), bool(term), bool(trunc), final
    return obs, float(reward), False, False, None


def gather(n: int, obs_shape: tuple[int, ...], results: list[tuple[Any, ...]]) -> Step:
    """Per-environment step results as arrays; the final observations of the rows whose
    episode did not end are a copy of their observations."""
    obs = np.empty((n, *obs_shape))
    reward, term, trunc = np.empty(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    final = None
    for i, (o, r, te, tr, last) in enumerate(results):
        obs[i], reward[i], term[i], trunc[i] = o, r, te, tr
        if last is not None:
            final = np.empty_like(obs) if final is None else final
            final[i] = last
    if final is None:
        return obs, reward, term, trunc, obs
    done = term | trunc
    final[~done] = obs[~done]
    return obs, reward, term, trunc, final


class EnvBatch:
    """N environments stepped in turn in this process."""

    def __init__(self, env_id: str, n: int, env_kwargs: dict[str, Any] | None = None) -> None:
        self.envs = [make_env(env_id, env_kwargs or {}) for _ in range(n)]
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.image = image_of(self.envs[0])
        self.lean = False  # whether Gymnasium's step checks are gone (``without_step_checks``)

    def reset(self, seed: list[int]) -> np.ndarray:
        return np.stack([env.reset(seed=s)[0] for env, s in zip(self.envs, seed, strict=True)])

    def step(self, actions: np.ndarray) -> Step:
        """Observations (after any reset), rewards, terminated, truncated, final observations
        (rows of ended episodes; the others are a copy of the observations)."""
        shape = self.single_observation_space.shape or ()
        if len(self.envs) == 1:  # the common case, without the loop's overhead
            o, r, te, tr, last = step_and_reset(self.envs[0], actions[0])
            obs = np.array(o, dtype=np.float64)[None]
            final = obs if last is None else np.array(last, dtype=np.float64)[None]
            step: Step = (obs, np.array([r]), np.array([te]), np.array([tr]), final)
        else:
            step = gather(
                len(self.envs),
                shape,
                [step_and_reset(env, a) for env, a in zip(self.envs, actions, strict=True)],
            )
        if not self.lean:  # checked at the first reset and step: the checks go
            self.envs, self.lean = [without_step_checks(env) for env in self.envs], True
        return step

    def snapshots(self) -> list[dict[str, np.ndarray]]:
        return [snapshot(env) for env in self.envs]

    def exact_snapshots(self) -> bool:
        return all(can_snapshot(env) for env in self.envs)

    def restore(self, snapshots: list[dict[str, np.ndarray]]) -> list[Any]:
        """Restore every environment; the new episodes' first observations of those that
        cannot be snapshotted, None for the others (``envstate.restore``)."""
        return [restore(env, snap) for env, snap in zip(self.envs, snapshots, strict=True)]

    def close(self) -> None:
        for env in self.envs:
            env.close()


def serve(env_id: str, fd: int, env_kwargs_json: str = "{}") -> None:
    """A child process's loop: one environment, commands from the parent over the socket
    ``fd`` (``python -c "from safeoc.deep.envs import serve; serve(ENV_ID, FD, KWARGS)"``)."""
    pipe = Connection(fd)
    env = make_env(env_id, json.loads(env_kwargs_json))
    lean = False
    try:
        while True:
            command, arg = pipe.recv()
            if command == "step":
                pipe.send(step_and_reset(env, arg))
                if not lean:  # checked at the first reset and step: the checks go
                    env, lean = without_step_checks(env), True
            elif command == "reset":
                pipe.send(env.reset(seed=arg)[0])
            elif command == "snapshot":
                pipe.send(snapshot(env))
            elif command == "restore":
                pipe.send(restore(env, arg))
            else:
                break
    except (EOFError, OSError, KeyboardInterrupt):
        pass
    finally:
        env.close()


class SubprocessEnvBatch:
    """N environments: the first in this process, each other one in a child process of its
    own, all stepped at the same time (the children are started as plain interpreters that
    import only Gymnasium and the environment; the calling script needs no main guard)."""

    def __init__(self, env_id: str, n: int, env_kwargs: dict[str, Any] | None = None) -> None:
        self.local = EnvBatch(env_id, 1, env_kwargs)
        self.single_observation_space = self.local.single_observation_space
        self.single_action_space = self.local.single_action_space
        self.image = self.local.image
        self.pipes: list[Connection] = []
        self.processes: list[subprocess.Popen[bytes]] = []
        code = (
            "import sys; sys.path.insert(0, sys.argv[4]); from safeoc.deep.envs import serve; "
            "serve(sys.argv[1], int(sys.argv[2]), sys.argv[3])"
        )
        kwargs = json.dumps(env_kwargs or {})
        for _ in range(n - 1):
            ours, theirs = socket.socketpair()
            process = subprocess.Popen(
                [sys.executable, "-c", code, env_id, str(theirs.fileno()), kwargs, os.getcwd()],
                pass_fds=[theirs.fileno()],
            )
            theirs.close()
            self.pipes.append(Connection(ours.detach()))
            self.processes.append(process)

    def send(self, command: str, args: list[Any] | None = None) -> None:
        """One command to every child, with its own argument (``args[i]`` for child i)."""
        try:
            for i, pipe in enumerate(self.pipes):
                pipe.send((command, None if args is None else args[i]))
        except OSError:  # a broken pipe: the child died
            raise RuntimeError("an environment process ended unexpectedly") from None

    def answers(self) -> list[Any]:
        try:
            return [pipe.recv() for pipe in self.pipes]
        except (EOFError, OSError):
            raise RuntimeError("an environment process ended unexpectedly") from None

    def reset(self, seed: list[int]) -> np.ndarray:
        self.send("reset", list(seed[1:]))
        first = self.local.reset(seed[:1])
        return np.concatenate([first, np.stack(self.answers())]) if self.pipes else first

    def step(self, actions: np.ndarray) -> Step:
        self.send("step", list(actions[1:]))
        o, r, te, tr, last = step_and_reset(self.local.envs[0], actions[0])
        if not self.local.lean:
            self.local.envs[0], self.local.lean = without_step_checks(self.local.envs[0]), True
        shape = self.single_observation_space.shape or ()
        return gather(len(self.pipes) + 1, shape, [(o, r, te, tr, last), *self.answers()])

    def snapshots(self) -> list[dict[str, np.ndarray]]:
        self.send("snapshot")
        return [*self.local.snapshots(), *self.answers()]

    def exact_snapshots(self) -> bool:
        return self.local.exact_snapshots()  # the children run the same environment

    def restore(self, snapshots: list[dict[str, np.ndarray]]) -> list[Any]:
        self.send("restore", snapshots[1:])
        first = self.local.restore(snapshots[:1])
        return [*first, *self.answers()]

    def close(self) -> None:
        for pipe in self.pipes:
            with contextlib.suppress(OSError):
                pipe.send(("close", None))
        for process in self.processes:
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        for pipe in self.pipes:
            pipe.close()
        self.local.close()


def make_envs(
    env_id: str, n: int, subprocesses: bool, env_kwargs: dict[str, Any] | None = None
) -> Environments:
    """``n`` copies of the environment (``make_env``), checked for the spaces Safe-PPOC
    handles."""
    batch = SubprocessEnvBatch if subprocesses else EnvBatch
    envs: Environments = batch(env_id, n, env_kwargs)
    if not isinstance(envs.single_action_space, (gym.spaces.Box, gym.spaces.Discrete)):
        envs.close()
        raise ValueError(
            f"{env_id!r}: actions must be Box or Discrete, got "
            f"{type(envs.single_action_space).__name__}"
        )
    return envs
