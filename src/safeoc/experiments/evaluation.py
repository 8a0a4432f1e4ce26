"""Evaluating a trained run exactly: tabular runs (exact or Monte Carlo mean and variance per
start state) and deep runs on an environment with an exact model (``evaluate_deep_exact``).

Outputs in the evaluation folder (default ``RUN/eval_exact`` or ``RUN/eval_mc``):

``variance_map.npz``
    ``start_mean``, ``start_var`` (trials, S): mean and variance of the discounted return from
    each start state, the first option drawn from mu; ``se_mean``, ``se_var`` (Monte Carlo
    only): their standard errors; ``start_states`` (the states evaluated); ``method``.
``variance_map.json``
    ``run`` (the run folder's name: ``safeoc evaluate --out`` refuses a folder of another
    run's evaluation), ``method``, ``gamma``, ``n_rollouts`` and ``horizon`` (Monte Carlo),
    ``trials``, and per trial ``mean_return`` and ``mean_variance`` (averages over the start
    states), with ``mean_over_trials`` of both.
``variance_map.png``, ``mean_map.png``
    heat maps over the grid of the variance and mean per start state, averaged over trials
    (grid worlds only).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from safeoc.checkpoint import save_arrays
from safeoc.checks import check_memory
from safeoc.envs.model import TabularModel
from safeoc.io import write_json, written_together
from safeoc.tabular.exact import OptionPolicy, episode_visits, evaluate, occupancy, softmax
from safeoc.tabular.montecarlo import default_horizon, monte_carlo
from safeoc.tabular.train import load_run, make_problem

Method = Literal["exact", "monte-carlo"]


def run_policy(run_dir: Path) -> tuple[Any, OptionPolicy, Any]:
    """The run's state, its policies (all trials) and its problem (model, time limit)."""
    state = load_run(run_dir)
    t = state.tables
    policy = OptionPolicy.from_tables(t.theta, t.nu, t.kappa, state.cfg.soc.temperature)
    return state, policy, make_problem(state.cfg)


def evaluate_run(
    run_dir: str | Path,
    method: Method,
    n_rollouts: int = 100,
    seed: int = 0,
    horizon: int | None = None,
    out: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate every trial of a run; write the files above; return the JSON summary."""
    run = Path(run_dir)
    state, policy, problem = run_policy(run)
    gamma = state.cfg.soc.gamma
    starts = np.flatnonzero(problem.model.start > 0)
    arrays: dict[str, np.ndarray] = {"start_states": starts, "method": np.array(method)}
    summary: dict[str, Any] = {
        "run": run.resolve().name,
        "method": method,
        "gamma": gamma,
        "trials": state.cfg.trials,
    }
    if method == "exact":
        values = evaluate(policy, problem.model, gamma)
        mean, var = values.start_mean, values.start_var
    else:
        steps = horizon or problem.max_steps or default_horizon(gamma)
        check_memory(
            f"{n_rollouts:,} roll-outs per start state",
            8.0 * state.cfg.trials * len(starts) * n_rollouts,
        )
        est = monte_carlo(
            policy,
            problem.model,
            gamma,
            n_rollouts=n_rollouts,
            seed=seed,
            starts=starts,
            horizon=steps,
        )
        mean, var = est.mean, est.var
        arrays |= {"se_mean": est.se_mean, "se_var": est.se_var}
        summary |= {"n_rollouts": n_rollouts, "horizon": steps, "seed": seed}
    arrays |= {"start_mean": mean, "start_var": var}
    per_trial_mean = mean[:, starts].mean(axis=1)
    per_trial_var = var[:, starts].mean(axis=1)
    summary |= {
        "mean_return": per_trial_mean.tolist(),
        "mean_variance": per_trial_var.tolist(),
        "mean_over_trials": {
            "mean_return": float(per_trial_mean.mean()),
            "mean_variance": float(per_trial_var.mean()),
        },
    }
    folder = Path(out) if out else run / ("eval_exact" if method == "exact" else "eval_mc")
    with written_together(folder) as staging:
        save_arrays(staging / "variance_map.npz", arrays, "safeoc-variance-map-v1")
        write_json(staging / "variance_map.json", summary)
        base = gym.make(state.cfg.env, **state.cfg.env_kwargs).unwrapped
        if hasattr(base, "grid"):
            from safeoc.plotting.grid import save_value_maps

            label = "exact" if method == "exact" else f"Monte Carlo, {n_rollouts} roll-outs"
            save_value_maps(
                staging / "variance_map.png",
                base.grid,
                {f"variance of return ({label})": var.mean(axis=0)},
                "variance",
                base.goal_state,
            )
            save_value_maps(
                staging / "mean_map.png",
                base.grid,
                {f"mean return ({label})": mean.mean(axis=0)},
                "mean",
                base.goal_state,
            )
    summary["folder"] = str(folder)
    return summary


def summary_table(summary: dict[str, Any]) -> str:
    """Plain-text table: one row per trial, then the mean over trials."""
    lines = [
        "start-state mean and variance of the discounted return, averaged over start states",
        f"{'trial':>5}  {'mean':>12}  {'variance':>12}",
    ]
    for i, (m, v) in enumerate(zip(summary["mean_return"], summary["mean_variance"], strict=True)):
        lines.append(f"{i:>5}  {m:>12.3f}  {v:>12.3f}")
    over = summary["mean_over_trials"]
    lines.append(f"{'all':>5}  {over['mean_return']:>12.3f}  {over['mean_variance']:>12.3f}")
    return "\n".join(lines)


def state_inputs(env: gym.Env, model: TabularModel) -> np.ndarray:
    """The network's input at every model state, (S, D): the one-hot code Gymnasium's
    ``FlattenObservation`` gives a ``Discrete`` observation (of ``model.observation[s]``, or of
    s), or e_s where the environment itself observes state s as the one-hot vector e_s."""
    space = env.observation_space
    states = np.arange(model.n_states)
    observed = states if model.observation is None else np.asarray(model.observation)
    if isinstance(space, gym.spaces.Discrete):
        return np.stack([gym.spaces.flatten(space, int(o)) for o in observed]).astype(np.float64)
    if isinstance(space, gym.spaces.Box) and space.shape == (model.n_states,):
        return np.eye(model.n_states)
    raise ValueError(
        f"the observations of {env.spec.id if env.spec else env!r} ({space}) are neither "
        "Discrete nor a one-hot code of the model's states: the network cannot be tabulated"
    )


def relative_error(estimate: np.ndarray, exact: np.ndarray, weights: np.ndarray) -> float:
    """sum rho |estimate - exact| / sum rho |exact|: the weighted mean absolute error over the
    weighted mean size of the exact value."""
    return float((weights * np.abs(estimate - exact)).sum() / (weights * np.abs(exact)).sum())


def start_moments(model: TabularModel, mean: np.ndarray, var: np.ndarray) -> tuple[float, float]:
    """The mean and variance of the return from a start state drawn from ``model.start``: by the
    law of total variance, Var G = E[Var(G | s0)] + Var(E[G | s0])."""
    p = model.start
    m = float(p @ mean)
    return m, float(p @ var + p @ (mean - m) ** 2)


@dataclass(frozen=True)
class NetworkTables:
    """A Safe-PPOC agent's networks tabulated on its environment's exact model: the option
    policy (pi, beta, mu) at every model state, its critics there in the critics' units
    (``q`` and one variance per head, the acting head's name first), the mask of the
    environment's ``frozen_states`` (None where it has none) and its time limit (None where
    it has none)."""

    model: TabularModel
    policy: OptionPolicy
    critics: dict[str, np.ndarray]
    frozen: np.ndarray | None
    horizon: int | None


def environment_model(
    env_id: str, env_kwargs: dict[str, Any]
) -> tuple[TabularModel, np.ndarray, np.ndarray | None, int | None]:
    """The exact model of an environment, the network inputs of its states (``state_inputs``),
    its ``frozen_states`` mask (or None) and its time limit (the spec's ``max_episode_steps``,
    or None)."""
    from safeoc.envs.model import tabular_model

    raw_env = gym.make(env_id, **env_kwargs)
    try:
        model = tabular_model(raw_env)
        inputs = state_inputs(raw_env, model)
        frozen = getattr(raw_env.unwrapped, "frozen_states", None)
        horizon = raw_env.spec.max_episode_steps if raw_env.spec is not None else None
    finally:
        raw_env.close()
    return model, inputs, None if frozen is None else np.asarray(frozen, dtype=bool), horizon


def network_tables(agent: Any) -> NetworkTables:
    """The agent's networks at every state of its environment's exact model (``NetworkTables``):
    pi and mu at temperature 1 as the agent acts, beta, and its critics as
    ``SafePPOC.variance_estimates`` gives them (a moment head as its variance)."""
    from safeoc.deep.networks import NumpyHeads

    cfg = agent.cfg
    if cfg.signed_rewards or not agent.discrete:
        raise ValueError(
            f"{cfg.env}: an exact evaluation needs Discrete actions and rewards that are not signed"
        )
    model, inputs, frozen, horizon = environment_model(cfg.env, cfg.env_kwargs)
    obs = agent.normalise(inputs, update=False)
    h = NumpyHeads(agent.net)(obs)
    policy = OptionPolicy(
        pi=softmax(h["pi_out"], 1.0), beta=h["beta"], mu=softmax(h["option_logits"], 1.0)
    )
    critics = {"q": h["q"]} | agent.variance_estimates(obs)
    return NetworkTables(model, policy, critics, frozen, horizon)


def reward_scale(agent: Any) -> float:
    """c: the critics learn rewards divided by c, the std of the discounted return frozen at
    the checkpoint (1 without ``scale_rewards``)."""
    return float(np.sqrt(agent.ret_rms.var + 1e-8)) if agent.cfg.scale_rewards else 1.0


def exact_tables(
    tables: NetworkTables, gamma: float, c: float
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The exact evaluation of tabulated networks: the policy's mean and variance of return
    from the start distribution, its expected steps per episode and arrivals in the frozen
    patch within the environment's time limit (``episode_visits``), and every critic's
    visit-weighted relative error (Q / c and sigma / c^2); a summary and arrays per state and
    option."""
    model, policy, critics = tables.model, tables.policy, tables.critics
    exact = evaluate(policy, model, gamma)
    rho = occupancy(policy, model, gamma)
    live = ~model.terminal
    mean, var = start_moments(model, exact.start_mean, exact.start_var)
    arrivals, steps = capped_visits(policy, model, tables.horizon)
    errors = {"q": relative_error(critics["q"][live], exact.Q_sw[live] / c, rho[live])}
    errors |= {
        name: relative_error(values[live], exact.sigma_sw[live] / c**2, rho[live])
        for name, values in critics.items()
        if name != "q"
    }
    summary: dict[str, Any] = {
        "method": "exact",
        "gamma": gamma,
        "reward_scale": c,
        "mean_return": mean,
        "variance_of_return": var,
        "mean_variance_over_starts": float(exact.start_var[model.start > 0].mean()),
        "time_limit": tables.horizon,
        "steps_per_episode": steps,
        "critic_relative_error": errors,
    }
    if tables.frozen is not None:
        summary["frozen_steps_per_episode"] = float(arrivals[tables.frozen].sum())
    arrays = {
        "start_mean": exact.start_mean,
        "start_var": exact.start_var,
        "Q_sw": exact.Q_sw,
        "sigma_sw": exact.sigma_sw,
        "visits": rho,
        "arrivals_per_episode": arrivals,
        "pi": policy.pi,
        "beta": policy.beta,
        "mu": policy.mu,
        "reward_scale": np.array(c),
    }
    arrays |= {f"critic_{name}": values for name, values in critics.items()}
    return summary, arrays


def capped_visits(
    policy: OptionPolicy, model: TabularModel, horizon: int | None
) -> tuple[np.ndarray, float]:
    """``episode_visits``, NaN where the episodes are not cut and the policy does not end them
    with probability 1 (the occupancy is then infinite)."""
    if horizon is not None:
        return episode_visits(policy, model, horizon)
    with np.errstate(all="ignore"):
        try:
            arrivals, steps = episode_visits(policy, model, None)
        except np.linalg.LinAlgError:
            return np.full(model.n_states, np.nan), float("nan")
    if not np.isfinite(arrivals).all() or (arrivals < -1e-9).any() or not np.isfinite(steps):
        return np.full(model.n_states, np.nan), float("nan")
    return arrivals, steps


def exact_agent(agent: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The exact evaluation of a Safe-PPOC agent (``evaluate_deep_exact``): its summary and
    its arrays per state and option."""
    summary, arrays = exact_tables(network_tables(agent), agent.cfg.gamma, reward_scale(agent))
    head = {"env": agent.cfg.env, "global_step": int(agent.global_step)}
    return head | summary | {"variance_head": agent.cfg.variance_head}, arrays


EXACT_KIND = "safeoc-deep-exact-v2"  # v2: arrivals within the time limit (v1: visits, uncut)


def evaluate_deep_exact(
    run_dir: str | Path, out: str | Path | None = None, from_tables: bool = False
) -> dict[str, Any]:
    """Evaluate a deep run exactly on its environment's model (``safeoc evaluate RUN --exact``).

    The network's pi, beta and mu at every state make an option policy; the exact evaluator
    gives its Q(s, w), sigma(s, w) and the mean and variance of the return from every start
    state, and from the start distribution (``start_moments``). The learned critics are
    compared with them in the critics' units (Q / c and sigma / c^2, ``reward_scale``; reward
    clipping, which the model does not know, is ignored), each error weighted by the discounted
    visits rho(s, w) = sum_t gamma^t Pr(S_t = s, W_t = w) of the policy from the start
    distribution: ``relative_error`` of Q and of every variance head. The expected steps per
    episode and the arrivals in each state (on the four rooms, those in the frozen patch, the
    steps that pay its random reward) are counted within the environment's time limit
    (``episode_visits``), as its episodes are; the discounted mean and variance are those of
    the uncut return (the time limit's tail, gamma^T of it, is left out). Writes ``exact.json``
    (its ``run``: the run folder's name) and ``exact.npz`` in ``out`` (default
    ``RUN/eval_exact``), and the grid maps of the mean and variance per start cell on a grid
    world. ``from_tables``: no checkpoint is read; the
    tables an earlier exact evaluation saved in ``out`` (its ``exact.npz``) are evaluated again
    with this code, and its files replaced.
    """
    run = Path(run_dir)
    folder = Path(out) if out else run / "eval_exact"
    if from_tables:
        summary, arrays = exact_from_tables(run, folder)
        env_id, env_kwargs = summary["env"], summary.pop("env_kwargs")
    else:
        from safeoc.deep.evaluate import load_agent

        agent = load_agent(run)
        summary, arrays = exact_agent(agent)
        env_id, env_kwargs = agent.cfg.env, agent.cfg.env_kwargs
    summary = {"run": run.resolve().name} | summary
    with written_together(folder) as staging:
        save_arrays(staging / "exact.npz", arrays, EXACT_KIND)
        write_json(staging / "exact.json", summary)
        base = gym.make(env_id, **env_kwargs).unwrapped
        if hasattr(base, "grid"):
            from safeoc.plotting.grid import save_value_maps

            for name, key, kind in (
                ("variance_map", "start_var", "variance"),
                ("mean_map", "start_mean", "mean"),
            ):
                save_value_maps(
                    staging / f"{name}.png",
                    base.grid,
                    {f"{kind} of return (exact)": arrays[key]},
                    kind,
                    base.goal_state,
                )
    summary["folder"] = str(folder)
    return summary


def exact_from_tables(run: Path, folder: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """``exact_tables`` of the tables (pi, beta, mu, the critics, c) an earlier exact
    evaluation of ``run`` saved in ``folder``, on the model of the run's environment; its
    summary keeps the earlier one's step and heads (and carries ``env_kwargs`` for the maps)."""
    from safeoc.checkpoint import CheckpointError, load_arrays
    from safeoc.deep.config import PPOCConfig
    from safeoc.runs import RunFolder

    earlier = folder / "exact.json"
    if not (folder / "exact.npz").is_file() or not earlier.is_file():
        raise ValueError(f"{folder} holds no exact evaluation to evaluate again")
    cfg = RunFolder(run).load_config(PPOCConfig)
    required = ("pi", "beta", "mu", "critic_q", "reward_scale")
    try:
        saved = load_arrays(folder / "exact.npz", EXACT_KIND, required)
    except CheckpointError:
        try:  # the tables of v1 are those of v2
            saved = load_arrays(folder / "exact.npz", "safeoc-deep-exact-v1", required)
        except CheckpointError as err:
            raise ValueError(str(err)) from None
    model, _, frozen, horizon = environment_model(cfg.env, cfg.env_kwargs)
    policy = OptionPolicy(pi=saved["pi"], beta=saved["beta"], mu=saved["mu"])
    critics = {k.removeprefix("critic_"): v for k, v in saved.items() if k.startswith("critic_")}
    critics = {"q": critics.pop("q")} | critics
    tables = NetworkTables(model, policy, critics, frozen, horizon)
    summary, arrays = exact_tables(tables, cfg.gamma, float(saved["reward_scale"]))
    old = json.loads(earlier.read_text())
    head = {"env": cfg.env, "global_step": old["global_step"]}
    tail = {"variance_head": old["variance_head"], "env_kwargs": cfg.env_kwargs}
    return head | summary | tail, arrays


def deep_exact_lines(summary: dict[str, Any]) -> list[str]:
    """What ``safeoc evaluate RUN --exact`` prints for a deep run."""
    errors = ", ".join(f"{k} {v:.1%}" for k, v in summary["critic_relative_error"].items())
    return [
        f"exact, from the start distribution at step {summary['global_step']:,}: mean return "
        f"{summary['mean_return']:.3f}, variance of return {summary['variance_of_return']:.3f} "
        f"(mean over start states {summary['mean_variance_over_starts']:.3f})",
        f"critics' visit-weighted relative error (reward scale {summary['reward_scale']:.3g}): "
        + errors,
        f"wrote {summary['folder']}/exact.json, exact.npz"
        + (" and heat maps" if Path(summary["folder"], "variance_map.png").is_file() else ""),
    ]


POINT_FILE = "point_fourrooms.npz"


def episode_from(
    agent: Any, env: gym.Env, heads: Any, position: np.ndarray, rng: np.random.Generator
) -> tuple[float, np.ndarray, np.ndarray]:
    """One stochastic episode of a Safe-PPOC agent in the continuous four rooms from
    ``position`` at rest (``deep.evaluate.choose``): its discounted return, the positions
    (T + 1, 2) and the option of every step (T,)."""
    from safeoc.deep.evaluate import choose

    env.reset(seed=int(rng.integers(2**31)))
    base = env.unwrapped
    base.state = np.concatenate([position, np.zeros(2)])
    obs = base.observation()
    option, ret, discount, done = None, 0.0, 1.0, False
    positions, options = [base.state[:2].copy()], []
    while not done:
        action, option = choose(agent, heads, obs, option, False, rng, env.action_space)
        obs, reward, term, trunc, _ = env.step(action)
        ret += discount * reward
        discount *= agent.cfg.gamma
        positions.append(base.state[:2].copy())
        options.append(option)
        done = term or trunc
    return ret, np.array(positions), np.array(options)


def point_fourrooms_maps(
    run_dir: str | Path,
    episodes: int = 30,
    paths: int = 3,
    seed: int = 0,
    into: str | Path | None = None,
) -> Path:
    """Monte Carlo maps of a deep run on ``safeoc/PointFourRooms-v0``, filed as
    ``RUN/eval/point_fourrooms.npz``: the mean and sample variance of the discounted return of
    ``episodes`` stochastic episodes from the centre of every free cell other than the goal
    (NaN at walls and the goal), and ``paths`` episodes from cell (2, 2) (positions and options,
    padded with NaN and -1). ``into``: the run folder to file them in, where ``run_dir`` is a
    copy of it trained again (its checkpoint gone)."""
    from safeoc.deep.envs import make_env
    from safeoc.deep.evaluate import load_agent
    from safeoc.deep.networks import NumpyHeads
    from safeoc.runs import RunFolder

    run = Path(run_dir)
    agent = load_agent(run)
    env, heads = make_env(agent.cfg.env, agent.cfg.env_kwargs), NumpyHeads(agent.net)
    rng = np.random.default_rng(seed)
    grid = env.unwrapped.grid
    mean, var = np.full(grid.shape, np.nan), np.full(grid.shape, np.nan)
    for cell in env.unwrapped.start_cells:
        g = [episode_from(agent, env, heads, np.array(cell) + 0.5, rng)[0] for _ in range(episodes)]
        mean[cell], var[cell] = np.mean(g), np.var(g, ddof=1)
    sampled = [episode_from(agent, env, heads, np.array([2.5, 2.5]), rng) for _ in range(paths)]
    env.close()
    longest = max(len(o) for _, _, o in sampled)
    positions = np.full((paths, longest + 1, 2), np.nan)
    options = np.full((paths, longest), -1)
    for k, (_, p, o) in enumerate(sampled):
        positions[k, : len(p)], options[k, : len(o)] = p, o
    folder = RunFolder(into if into is not None else run).eval_folder
    folder.mkdir(exist_ok=True)
    arrays = {"mean": mean, "variance": var, "positions": positions, "options": options}
    arrays["episodes"] = np.array(episodes)
    save_arrays(folder / POINT_FILE, arrays, "safeoc-point-fourrooms-v1")
    return folder / POINT_FILE
