"""Running a saved Safe-PPOC policy: returns, their spread and the option trace.

Stochastic: options, terminations and actions are sampled as in training. Deterministic: the
option with the largest mu, termination when beta > 1/2, the mean (or most likely) action.
Observations are normalised with the statistics saved in the checkpoint, which stay fixed.
Beside the mean and spread of the returns, each mode reports their CVaR at 10% (``cvar``) and
the penalty events of environments that put ``penalty`` in ``info`` (the risky MuJoCo tasks,
docs/risky-envs.md; 0 elsewhere).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

from safeoc.deep.acting import softmax
from safeoc.deep.envs import make_env
from safeoc.deep.networks import NumpyHeads
from safeoc.deep.ppoc import PPOCConfig, SafePPOC
from safeoc.deep.training import TRAINER, load_checkpoint
from safeoc.io import write_json, written_together
from safeoc.runs import EVALUATION_FILE, RunFolder

CVAR_ALPHA = 0.1
"""The tail of ``cvar_10``: the worst 10% of the evaluation episodes."""


def cvar(returns: Any, alpha: float = CVAR_ALPHA) -> float:
    """Conditional value at risk of a sample of returns at level ``alpha`` (the lower tail).

    The mean of the ``k = max(1, ceil(alpha * n))`` smallest of the ``n`` returns: the worst
    ``alpha`` share of the episodes, at least one (n = 10 at alpha = 0.1: the worst episode;
    n = 25: the mean of the worst 3). ``alpha = 1`` is the mean. ``alpha * n`` is rounded to
    9 decimals before the ceiling, so that 0.07 * 100 (7.000000000000001 in floating point)
    counts 7 episodes, not 8.

    Raises:
        ValueError: if ``returns`` is empty or not one-dimensional, or ``alpha`` is not in
            (0, 1].
    """
    x = np.asarray(returns, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"cvar needs a non-empty 1-D sample of returns, got shape {x.shape}")
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
    k = max(1, math.ceil(round(alpha * x.size, 9)))
    return float(np.sort(x)[:k].mean())


class Episode(NamedTuple):
    """One evaluation episode: its undiscounted return, the option of every step, the number
    of steps whose ``info["penalty"]`` was non-zero (0 without the key), its discounted return
    sum_t gamma^t r_{t+1} (the run's gamma) and the number of steps that arrived where
    ``info["frozen"]`` is true (the four rooms' patch; 0 without the key)."""

    ret: float
    trace: list[int]
    penalty_events: int
    discounted: float = 0.0
    frozen_steps: int = 0


def load_agent(run: Path) -> SafePPOC:
    """The agent of a deep run folder, restored from its checkpoint."""
    folder = RunFolder(run)
    agent = SafePPOC(folder.load_config(PPOCConfig))
    agent.load_state_dict(load_checkpoint(folder.checkpoint_file(TRAINER)))
    agent.envs.close()
    return agent


def choose(
    agent: SafePPOC,
    heads: NumpyHeads,
    raw: np.ndarray,
    option: int | None,
    deterministic: bool,
    rng: np.random.Generator,
    action_space: gym.spaces.Space[Any],
) -> tuple[Any, int]:
    """The agent's action and option for one observation ``raw`` (as the environment of
    ``deep.envs.make_env`` gives it) with ``option`` running (None at an episode's start): the
    option terminates with probability beta (deterministic: when beta > 1/2) and a new one is
    drawn from mu (deterministic: its mode); the action is drawn from pi (deterministic: its
    mean, or its mode for discrete actions), clipped to a Box action space."""
    h = heads(agent.normalise(np.asarray(raw, dtype=np.float64)[None, :], update=False))
    mu = softmax(h["option_logits"])[0]
    if option is None or (
        h["beta"][0, option] > 0.5 if deterministic else rng.random() < h["beta"][0, option]
    ):
        option = int(mu.argmax()) if deterministic else int(rng.choice(len(mu), p=mu))
    out = h["pi_out"][0, option]
    if agent.discrete:
        action = int(out.argmax()) if deterministic else int(rng.choice(len(out), p=softmax(out)))
        return action, option
    action = out if deterministic else out + heads.std[option] * rng.standard_normal(out.shape)
    return np.clip(action, action_space.low, action_space.high), option


EPISODE_STEP_CAP = 108_000  # steps of an evaluation episode where the env has no time limit


def step_cap(env: gym.Env) -> int | None:
    """The most steps an evaluation episode may take: none where the environment has a time
    limit, ``EPISODE_STEP_CAP`` where it has none (MinAtar's games), so that a policy that
    never ends an episode stops the evaluation with an error instead of running forever."""
    spec = env.spec
    return None if spec is not None and spec.max_episode_steps is not None else EPISODE_STEP_CAP


def run_episode(
    agent: SafePPOC,
    env: gym.Env,
    heads: NumpyHeads,
    deterministic: bool,
    rng: np.random.Generator,
    seed: int,
    frames: list[np.ndarray] | None = None,
    max_steps: int | None = None,
) -> Episode:
    """One episode: its undiscounted return, the option of every step and its penalty events
    (steps with ``info["penalty"] != 0``); ``ValueError`` if it runs ``max_steps`` steps
    without ending."""
    raw, _ = env.reset(seed=seed)
    option: int | None = None
    total, trace, penalties, done = 0.0, [], 0, False
    discounted, discount, frozen = 0.0, 1.0, 0
    while not done:
        if max_steps is not None and len(trace) >= max_steps:
            env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
            raise ValueError(
                f"an evaluation episode of {env_id} ran {max_steps:,} steps without ending, and "
                "the environment has no time limit: give it one with --env-kwargs "
                "'{\"max_episode_steps\": N}'"
            )
        action, option = choose(agent, heads, raw, option, deterministic, rng, env.action_space)
        raw, reward, terminated, truncated, info = env.step(action)
        if frames is not None:
            frames.append(env.render())
        total += float(reward)
        discounted += discount * float(reward)
        discount *= agent.cfg.gamma
        trace.append(option)
        penalties += int(info.get("penalty", 0.0) != 0.0)
        frozen += int(bool(info.get("frozen", False)))
        done = terminated or truncated
    return Episode(total, trace, penalties, discounted, frozen)


def option_segments(trace: list[int]) -> list[list[int]]:
    """Run-length encoding of an option trace: [[option, steps], ...]."""
    segments: list[list[int]] = []
    for w in trace:
        if segments and segments[-1][0] == w:
            segments[-1][1] += 1
        else:
            segments.append([w, 1])
    return segments


def evaluate_deep(
    run: str | Path, episodes: int = 10, seed: int = 10_000, gif: bool = False
) -> dict[str, Any]:
    """Evaluate the saved policy of ``run`` both ways; write ``RUN/eval/evaluation.json``.

    Per mode: ``mean_return``, ``std_return``, ``returns``, ``option_share``,
    ``first_episode_option_segments``, ``cvar_10`` (``cvar`` at alpha 0.1) and
    ``penalty_events``: ``total``, ``per_episode`` (the mean) and ``episodes`` (the count of
    each episode), from ``info["penalty"] != 0``; ``discounted_returns`` (each
    episode's, with the run's gamma), their mean ``discounted_mean`` and sample variance
    ``discounted_var`` (of the discounted return from the start distribution), and
    ``frozen_steps`` (each episode's steps arriving where ``info["frozen"]``) with their mean
    ``frozen_steps_per_episode``."""
    folder = Path(run)
    agent = load_agent(folder)
    heads = NumpyHeads(agent.net)
    out: dict[str, Any] = {
        "env": agent.cfg.env,
        "global_step": agent.global_step,
        "episodes": episodes,
    }
    for mode in ("deterministic", "stochastic"):
        env = make_env(agent.cfg.env, agent.cfg.env_kwargs)
        rng = np.random.default_rng(seed)
        cap = step_cap(env)
        results = [
            run_episode(agent, env, heads, mode == "deterministic", rng, seed + k, max_steps=cap)
            for k in range(episodes)
        ]
        returns = np.array([e.ret for e in results])
        traces = [e.trace for e in results]
        events = [e.penalty_events for e in results]
        discounted = np.array([e.discounted for e in results])
        out[mode] = {
            "mean_return": float(returns.mean()),
            "std_return": float(returns.std(ddof=1)) if len(returns) > 1 else float("nan"),
            "returns": returns.tolist(),
            "option_share": np.bincount(
                np.concatenate(traces), minlength=agent.cfg.n_options
            ).tolist(),
            "first_episode_option_segments": option_segments(traces[0]),
            "cvar_10": cvar(returns, CVAR_ALPHA),
            "penalty_events": {
                "total": int(sum(events)),
                "per_episode": float(np.mean(events)),
                "episodes": events,
            },
            "discounted_mean": float(discounted.mean()),
            "discounted_var": float(discounted.var(ddof=1)) if episodes > 1 else float("nan"),
            "discounted_returns": discounted.tolist(),
            "frozen_steps_per_episode": float(np.mean([e.frozen_steps for e in results])),
            "frozen_steps": [e.frozen_steps for e in results],
        }
        env.close()
    eval_folder = RunFolder(folder).eval_folder
    with written_together(eval_folder) as staging:
        if gif:
            failed = write_gif(agent, heads, staging / "episode.gif", seed)
            out["gif"] = failed or str(eval_folder / "episode.gif")
        write_json(staging / EVALUATION_FILE, out)
    return out


def write_gif(agent: SafePPOC, heads: NumpyHeads, path: Path, seed: int) -> str | None:
    """Write a GIF of one deterministic episode; None, or the reason why rendering failed."""
    try:
        env = make_env(agent.cfg.env, agent.cfg.env_kwargs, render_mode="rgb_array")
        frames: list[np.ndarray] = []
        rng = np.random.default_rng(seed)
        run_episode(agent, env, heads, True, rng, seed, frames, max_steps=step_cap(env))
        env.close()
        from PIL import Image

        images = [Image.fromarray(f) for f in frames[::2]]
        images[0].save(path, save_all=True, append_images=images[1:], duration=40, loop=0)
        return None
    except Exception as err:  # rendering needs an OpenGL context that headless machines lack
        return f"not written: rendering failed ({type(err).__name__}: {err})"
