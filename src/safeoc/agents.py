"""The Python interface in the style of Stable-Baselines3: an agent object that learns, acts
and loads, over the same run folders as the command line.

    agent = SafePPOC("Pendulum-v1", psi=0.1, n_options=2, seed=0)
    agent.learn(100_000)
    env = agent.make_env()
    obs, _ = env.reset(seed=0)
    action, option = agent.predict(obs)            # option None: the episode starts
    action, option = agent.predict(obs, option)    # the running option goes on or terminates
    agent = SafePPOC.load("runs/my_run")

    oc = SafeOptionCritic("safeoc/FrozenFourRooms-v0", psi=0.1, trials=5, seed=0)
    oc.learn(500)                                   # episodes of every trial
    action, option = oc.predict(state)
    oc.evaluate_exact()                             # mean and variance of return per start state

Each agent trains into a run folder (``run_dir``; a new temporary folder by default, which
``save`` copies to a place of your choice), so an agent can also be resumed, evaluated and
swept with ``safeoc`` commands.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from safeoc.deep.envs import make_env as make_deep_env
from safeoc.deep.evaluate import choose, load_agent
from safeoc.deep.networks import NumpyHeads
from safeoc.deep.ppoc import PPOCConfig
from safeoc.deep.training import TRAINER as DEEP
from safeoc.deep.training import train_deep
from safeoc.envs import make_env as make_tabular_env
from safeoc.io import MARKER_FILE, prepare_output_folder
from safeoc.runs import RunFolder
from safeoc.tabular.exact import ExactValues, OptionPolicy, evaluate
from safeoc.tabular.soc import SOCConfig, draw
from safeoc.tabular.train import RunState, TabularRunConfig, load_run, make_problem, train_tabular


def new_run_dir(run_dir: str | Path | None) -> Path:
    """The run folder of a new agent: ``run_dir``, or a new temporary folder.

    Args:
        run_dir: the folder to train into; None makes a new temporary folder (``safeoc-*``).

    Returns:
        The run folder's path (a given ``run_dir`` is not created here).
    """
    return Path(run_dir) if run_dir is not None else Path(tempfile.mkdtemp(prefix="safeoc-"))


def copy_run(source: Path, path: str | Path) -> Path:
    """Copy the run folder ``source`` to ``path`` (refused where ``path`` holds files).

    Args:
        source: the run folder to copy: its top-level files but the lock file and safeoc's
            folder marker (subfolders such as ``eval/`` and ``tb/`` are not copied).
        path: the target folder, new or empty; it is created and marked as safeoc's.

    Returns:
        The target folder, ``path`` as a ``Path``.

    Raises:
        ValueError: where ``path`` is a file or a folder that already holds files.
    """
    target = Path(path)
    prepare_output_folder(target, "run", False, "choose an empty or new folder")
    for item in source.iterdir():
        if item.is_file() and item.name not in (".lock", MARKER_FILE):
            shutil.copy2(item, target / item.name)
    return target


class SafePPOC:
    """Safe-PPOC (psi > 0), PPOC (psi = 0) or PPO (``n_options=1``) on a Gymnasium
    environment; ``settings`` are ``PPOCConfig`` fields (``psi``, ``n_options``, ``seed``,
    ``n_steps``, ``learning_rate``, ...).

    Args:
        env: Gymnasium environment id, ``Id`` or ``module:Id`` (the module is imported first).
        run_dir: the run folder to train into (default: a new temporary folder).
        env_kwargs: keyword arguments of the environment (default: none).
        **settings: ``PPOCConfig`` fields; ``total_steps`` is set by each ``learn`` call.

    Raises:
        ValueError: where a setting is out of range (``PPOCConfig``'s checks).
    """

    def __init__(
        self,
        env: str,
        *,
        run_dir: str | Path | None = None,
        env_kwargs: dict[str, Any] | None = None,
        **settings: Any,
    ) -> None:
        probe = PPOCConfig(env=env, env_kwargs=env_kwargs or {}, **settings)
        self.config = replace(probe, total_steps=max(probe.total_steps, probe.batch_size))
        self.run_dir = new_run_dir(run_dir)
        self._agent: Any = None
        self._heads: NumpyHeads | None = None
        self._action_space: gym.spaces.Space[Any] | None = None

    @property
    def steps_done(self) -> int:
        """Environment steps trained so far, over all parallel environments.

        Returns:
            The agent's global step count; 0 before ``learn`` or ``load``.
        """
        return 0 if self._agent is None else int(self._agent.global_step)

    def learn(self, steps: int, progress: bool = False) -> SafePPOC:
        """Train ``steps`` more environment steps (whole rollouts: rounded down to a multiple
        of ``n_steps x num_envs``, at least one).

        Args:
            steps: how many more environment steps to train.
            progress: show a progress bar while training.

        Returns:
            This agent, trained further; its run folder holds the new checkpoint and logs.
        """
        total = self.steps_done + steps
        if self._agent is None:
            cfg = replace(self.config, total_steps=steps)
            self._agent = train_deep(self.run_dir, cfg, progress=progress, tensorboard=False)
        else:
            self._agent = train_deep(
                self.run_dir, resume=True, total_steps=total, progress=progress, tensorboard=False
            )
        self._ready(self._agent)
        return self

    def _ready(self, agent: Any) -> None:
        self._agent, self.config = agent, agent.cfg
        self._heads = NumpyHeads(agent.net)
        env = self.make_env()
        self._action_space = env.action_space
        env.close()

    def make_env(self, **kwargs: Any) -> gym.Env:
        """The environment as the agent sees it (observations flattened where needed).

        Args:
            **kwargs: further keyword arguments of ``gymnasium.make`` (e.g.
                ``render_mode="rgb_array"``), on top of the agent's ``env_kwargs``.

        Returns:
            A new environment (``deep.envs.make_env``); the caller closes it.

        Raises:
            ValueError: where the environment cannot be made or its observations cannot be
                flattened.
        """
        return make_deep_env(self.config.env, self.config.env_kwargs, **kwargs)

    def predict(
        self,
        obs: Any,
        option: int | None = None,
        deterministic: bool = True,
        rng: np.random.Generator | None = None,
    ) -> tuple[Any, int]:
        """The action and the option for observation ``obs`` of ``make_env()``'s environment
        with ``option`` running (None at an episode's start); see ``deep.evaluate.choose``.

        Args:
            obs: one observation of ``make_env()``'s environment (not batched).
            option: the running option, or None at an episode's start.
            deterministic: act greedily (terminate where beta > 1/2, the mode of mu, the mean
                of pi, or its mode for discrete actions) instead of sampling.
            rng: the generator of the draws where not ``deterministic`` (default: a fresh
                unseeded one).

        Returns:
            ``(action, option)``: the action (clipped to a ``Box`` action space) and the
            option in control after the termination decision.

        Raises:
            ValueError: before ``learn`` or ``load``.
        """
        if self._heads is None or self._action_space is None:
            raise ValueError("the agent has not learned yet: call learn() or load()")
        generator = rng if rng is not None else np.random.default_rng()
        return choose(
            self._agent, self._heads, obs, option, deterministic, generator, self._action_space
        )

    def save(self, path: str | Path) -> Path:
        """Copy the run folder (config, checkpoint, logs) to ``path``.

        Args:
            path: the target folder, new or empty (``copy_run``).

        Returns:
            The target folder.

        Raises:
            ValueError: where ``path`` is a file or a folder that already holds files.
        """
        return copy_run(self.run_dir, path)

    @classmethod
    def load(cls, run_dir: str | Path) -> SafePPOC:
        """The agent of a deep run folder (trained by ``learn`` or ``safeoc train deep``);
        ``learn`` goes on training it there.

        Args:
            run_dir: a deep run folder with its ``config.json`` and ``checkpoint.pt``.

        Returns:
            The agent, ready to ``predict``, training into ``run_dir``.

        Raises:
            ValueError: where ``run_dir`` holds no Safe-PPOC checkpoint, or its config or
                checkpoint does not load (``CheckpointError``).
        """
        folder = Path(run_dir)
        checkpoint = RunFolder(folder).checkpoint_file(DEEP)
        if not checkpoint.is_file():
            raise ValueError(f"{folder} holds no Safe-PPOC checkpoint ({checkpoint.name})")
        agent = cls.__new__(cls)
        agent.run_dir = folder
        agent._ready(load_agent(folder))
        return agent


class SafeOptionCritic:
    """Tabular Safe Option-Critic (Algorithm 1; psi = 0 is option-critic) on an environment
    with an exact model; ``settings`` are ``SOCConfig`` fields (``psi``, ``n_options``,
    ``temperature``, step sizes, ...) and ``trials`` independent learners run at once.

    Args:
        env: Gymnasium environment id with ``Discrete`` spaces and an exact model
            (docs/own-environment.md).
        trials: number of independent learners, each its own tables and generator (>= 1).
        seed: seed of every trial's generator (``trial_generators``), >= 0.
        run_dir: the run folder to train into (default: a new temporary folder).
        env_kwargs: keyword arguments of the environment (default: none).
        max_episode_steps: time limit in steps (None: the environment's own).
        **settings: ``SOCConfig`` fields.

    Raises:
        ValueError: where a setting is out of range (the checks of ``SOCConfig`` and
            ``TabularRunConfig``).
    """

    def __init__(
        self,
        env: str = "safeoc/FrozenFourRooms-v0",
        *,
        trials: int = 1,
        seed: int = 0,
        run_dir: str | Path | None = None,
        env_kwargs: dict[str, Any] | None = None,
        max_episode_steps: int | None = None,
        **settings: Any,
    ) -> None:
        self.config = TabularRunConfig(
            env=env,
            env_kwargs=env_kwargs or {},
            trials=trials,
            seed=seed,
            max_episode_steps=max_episode_steps,
            soc=SOCConfig(**settings),
        )
        self.run_dir = new_run_dir(run_dir)
        self._state: RunState | None = None

    def learn(self, episodes: int, progress: bool = False) -> SafeOptionCritic:
        """Train ``episodes`` more episodes of every trial.

        Args:
            episodes: how many more episodes each trial trains.
            progress: show a progress bar while training.

        Returns:
            This learner, trained further; its run folder holds the new checkpoint and metrics.
        """
        if self._state is None:
            cfg = replace(self.config, episodes=episodes)
            self._state = train_tabular(self.run_dir, cfg, progress=progress)
        else:
            total = self._state.episode + episodes
            self._state = train_tabular(
                self.run_dir, resume=True, episodes=total, progress=progress
            )
        self.config = self._state.cfg
        return self

    @property
    def tables(self) -> Any:
        """The learned tables (``SOCTables``, leading trial axis).

        Returns:
            ``SOCTables`` of shapes theta, Q, sigma (trials, S, W, A) and nu, kappa
            (trials, S, W).

        Raises:
            ValueError: before ``learn`` or ``load``.
        """
        return self._learned().tables

    def policy(self) -> OptionPolicy:
        """pi, beta and mu of every trial (leading trial axis).

        Returns:
            ``OptionPolicy`` with pi (trials, S, W, A), beta and mu (trials, S, W), from the
            tables at the configured temperature.

        Raises:
            ValueError: before ``learn`` or ``load``.
        """
        t = self._learned().tables
        return OptionPolicy.from_tables(t.theta, t.nu, t.kappa, self.config.soc.temperature)

    def predict(
        self,
        state: int,
        option: int | None = None,
        trial: int = 0,
        deterministic: bool = True,
        rng: np.random.Generator | None = None,
    ) -> tuple[int, int]:
        """The action and option of trial ``trial`` in model state ``state`` with ``option``
        running (None at an episode's start): terminate by beta, choose by mu, act by pi
        (deterministic: beta > 1/2 terminates, modes of mu and pi).

        Args:
            state: the model state (an observation of ``make_env()``'s environment).
            option: the running option, or None at an episode's start.
            trial: which trial's policy acts, in [0, trials).
            deterministic: act greedily (as above) instead of sampling.
            rng: the generator of the draws where not ``deterministic`` (default: a fresh
                unseeded one).

        Returns:
            ``(action, option)``: the action and the option in control after the termination
            decision.

        Raises:
            ValueError: before ``learn`` or ``load``.
        """
        p = self.policy()
        pi, beta, mu = p.pi[trial], p.beta[trial], p.mu[trial]
        generator = rng if rng is not None else np.random.default_rng()
        if option is None or (
            beta[state, option] > 0.5 if deterministic else generator.random() < beta[state, option]
        ):
            option = (
                int(mu[state].argmax()) if deterministic else draw(mu[state], generator.random())
            )
        probs = pi[state, option]
        action = int(probs.argmax()) if deterministic else draw(probs, generator.random())
        return action, int(option)

    def evaluate_exact(self) -> ExactValues:
        """Exact mean and variance of return of every trial's policy (``tabular.exact``).

        Returns:
            ``ExactValues`` with a leading trial axis; ``start_mean`` and ``start_var``
            (trials, S) are the mean and variance of the discounted return per start state.

        Raises:
            ValueError: before ``learn`` or ``load``, or where gamma = 1.
        """
        problem = make_problem(self.config)
        return evaluate(self.policy(), problem.model, self.config.soc.gamma)

    def make_env(self, **kwargs: Any) -> gym.Env:
        """The environment of the run: ``safeoc.envs.make_env`` of its ``env`` and
        ``env_kwargs`` (with the environment's own time limit).

        Args:
            **kwargs: keyword arguments of ``gymnasium.make`` that override or add to the
                run's ``env_kwargs``.

        Returns:
            A new environment; the caller closes it.

        Raises:
            ValueError: where the environment cannot be made (``safeoc.envs.make_env``).
        """
        return make_tabular_env(self.config.env, **{**self.config.env_kwargs, **kwargs})

    def save(self, path: str | Path) -> Path:
        """Copy the run folder (config, checkpoint, metrics) to ``path``.

        Args:
            path: the target folder, new or empty (``copy_run``).

        Returns:
            The target folder.

        Raises:
            ValueError: where ``path`` is a file or a folder that already holds files.
        """
        return copy_run(self.run_dir, path)

    @classmethod
    def load(cls, run_dir: str | Path) -> SafeOptionCritic:
        """The learner of a tabular run folder; ``learn`` goes on training it there.

        Args:
            run_dir: a tabular run folder with its ``config.json`` and ``checkpoint.npz``.

        Returns:
            The learner, ready to ``predict``, training into ``run_dir``.

        Raises:
            ValueError: where ``run_dir`` is not a tabular run folder or its checkpoint is
                damaged or does not fit its config (``CheckpointError``).
        """
        state = load_run(Path(run_dir))
        agent = cls.__new__(cls)
        agent.config, agent.run_dir, agent._state = state.cfg, Path(run_dir), state
        return agent

    def _learned(self) -> RunState:
        if self._state is None:
            raise ValueError("the agent has not learned yet: call learn() or load()")
        return self._state
