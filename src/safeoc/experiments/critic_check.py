"""A Monte Carlo oracle for Safe-PPOC's critics: ``safeoc check-critic RUN``.

Q(s, w) is the mean and every variance head sigma(s, w) an estimate of the variance of the
discounted return G with option w in control at s (after the termination decision there). This
module measures both by brute force at states the agent itself visits (docs/critic-check.md):

1. The agent of a run folder is loaded with its observation and reward statistics frozen at the
   checkpoint's values; every return is in the scaled-reward units the critics learn
   (r / sqrt(var + 1e-8) of the return statistics, clipped to +-reward_clip; unscaled when
   ``scale_rewards`` is off).
2. ``sample_states``: episodes of the agent's stochastic behaviour (terminations by beta,
   re-choices by mu, actions from pi) from seeded resets, with the normal time limit; K of the
   visited steps drawn uniformly (reservoir sampling), each with the environment's snapshot,
   the normalised observation and the option in control after the termination decision.
3. ``rollout_returns``: from each state M copies of the environment without a time limit, each
   restored to the snapshot and reseeded (``envstate.reseed``: the environment's noise varies
   across roll-outs), stepped together with batched acting. The first step keeps w (the
   termination decision at s is already made); later steps terminate by beta, re-choose by mu
   and act by pi. A switch (re-choice after a termination) costs xi = ``deliberation_cost``,
   subtracted from the reward of the step that arrived there (docs/deep.md). A roll-out ends at
   an episode's termination or after H steps, H the smallest with gamma^H < 1e-4;
   G = sum_t gamma^t r'_t.
4. ``mc_moments``: per state the Monte Carlo mean and variance (ddof 1) with standard errors
   se(mean) = sqrt(s^2 / M) and se(s^2) = sqrt((m4 - s^4 (M - 3) / (M - 1)) / M), m4 the
   sample fourth central moment.
5. ``summarise``: per estimator (Q against the MC mean; every variance head, and a constant
   predictor equal to the mean MC variance over the K states, against the MC variance) the
   median ratio estimate / MC with its interquartile range, the share of states within a
   factor 2, the Spearman rank correlation; and the median (Q - MC mean)^2 / MC variance.
   ``calibrated`` is the verdict: median ratio in [0.67, 1.5] and >= 70% within a factor 2.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from safeoc.checks import check_int
from safeoc.deep.acting import act_compiled, act_reference
from safeoc.deep.config import PPOCConfig
from safeoc.deep.envs import make_env
from safeoc.deep.envstate import can_snapshot, reseed, restore, snapshot
from safeoc.deep.networks import NumpyHeads
from safeoc.io import write_json, written_together
from safeoc.plotting.calibration import save_calibration_figure
from safeoc.returns import head_target, sample_moments
from safeoc.runs import RunFolder

if TYPE_CHECKING:
    from safeoc.deep.ppoc import SafePPOC

RESULT_FILE = "critic_check.json"
FIGURE_FILE = "calibration.png"
OUT_FOLDER = "critic_check"
HORIZON_TOLERANCE = 1e-4  # the discounted tail after H steps: gamma^H < this
NO_TIME_LIMIT = 10**9  # the roll-outs' time limit: none in practice
MIN_EPISODES = 5  # episodes at least from which states are drawn ...
STEPS_PER_STATE = 10  # ... and at least this many visited steps per state drawn
MAX_SAMPLING_STEPS = 100_000  # unless the episodes run longer than this in all
BASELINE = "constant"  # the predictor that says the mean MC variance everywhere
FACTOR = 2.0
# Independent random streams, each a SeedSequence of (seed, stream, ...).
RESETS, SAMPLE_ACTING, PICKING, ROLLOUT_ACTING, ROLLOUT_ENV = range(5)


def stream(seed: int, *keys: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([seed, *keys])


def default_horizon(gamma: float, tolerance: float = HORIZON_TOLERANCE) -> int:
    """The smallest H with gamma^H < ``tolerance`` (917 for gamma 0.99 and 1e-4)."""
    if gamma <= 0.0:
        return 1
    if gamma >= 1.0:
        raise ValueError("gamma is 1, so the return has no natural horizon: give --horizon")
    h = max(1, math.ceil(math.log(tolerance) / math.log(gamma)))
    while gamma**h >= tolerance:
        h += 1
    while h > 1 and gamma ** (h - 1) < tolerance:
        h -= 1
    return h


def check_settings(states: Any, rollouts: Any, horizon: Any, prefix: str = "") -> None:
    """K >= 2 states (a rank correlation needs two), M >= 2 roll-outs (a variance needs two),
    H >= 1; ``prefix`` "--" names them as command-line options."""
    check_int(f"{prefix}states", states, 2)
    check_int(f"{prefix}rollouts", rollouts, 2)
    if horizon is not None:
        check_int(f"{prefix}horizon", horizon, 1)


def require_restorable(cfg: PPOCConfig) -> None:
    """Refuse an environment whose state ``envstate.snapshot`` cannot hold whole (asked after
    a reset: classic control and toy text have no state before their first)."""
    env = make_env(cfg.env, cfg.env_kwargs)
    try:
        env.reset(seed=0)
        if not can_snapshot(env):
            raise ValueError(
                "check-critic needs an environment whose state can be restored (MuJoCo, "
                f"MinAtar, classic control, toy text); {cfg.env} cannot"
            )
    finally:
        env.close()


# -- acting and rewards as in training, with every statistic frozen ---------------------------


def scaled_rewards(agent: SafePPOC, reward: np.ndarray) -> np.ndarray:
    """The rewards in the units the critics learn: divided by the std of the discounted return
    frozen at the checkpoint (``running.scale_rewards`` without its update) and clipped to
    +-reward_clip; unchanged when ``scale_rewards`` is off (signed first where
    ``cfg.signed_rewards``, as in training)."""
    cfg = agent.cfg
    reward = np.asarray(reward, dtype=np.float64)
    if cfg.signed_rewards:
        reward = np.sign(reward)
    if not cfg.scale_rewards:
        return reward
    scale = np.sqrt(float(agent.ret_rms.var) + 1e-8)
    return np.clip(reward / scale, -cfg.reward_clip, cfg.reward_clip)


def act(
    agent: SafePPOC,
    heads: Any,
    option: np.ndarray,
    episode_start: np.ndarray,
    obs: np.ndarray,
    rng: np.random.Generator,
    terminate: bool,
) -> dict[str, np.ndarray]:
    """One step of the option policy for every row (``SafePPOC.act`` on given options):
    compiled for the network's own heads, ``act_reference`` for any other (test fakes)."""
    if isinstance(heads, NumpyHeads):
        return act_compiled(heads, option, episode_start, obs, rng, terminate, agent.discrete)
    std = None if agent.discrete else heads.std
    return act_reference(heads(obs), std, option, episode_start, rng, terminate)


def env_actions(agent: SafePPOC, space: gym.spaces.Space[Any], action: np.ndarray) -> Any:
    """Actions as the environment takes them: indices, or clipped to a Box (as in training)."""
    return action if agent.discrete else np.clip(action, space.low, space.high)


# -- 2. states from the agent's own trajectories ---------------------------------------------


@dataclass
class Visit:
    """A visited step: the environment before acting there, the normalised observation and
    the option in control after the termination decision there."""

    episode: int
    step: int
    snapshot: dict[str, np.ndarray]
    obs: np.ndarray
    option: int


def sample_states(agent: SafePPOC, count: int, seed: int) -> list[Visit]:
    """``count`` steps drawn uniformly from the steps of at least ``MIN_EPISODES`` episodes
    and ``STEPS_PER_STATE * count`` steps of the agent's stochastic behaviour (reservoir
    sampling: one pass, only the kept steps snapshotted), ordered by episode and step."""
    cfg = agent.cfg
    env = make_env(cfg.env, cfg.env_kwargs)
    heads = agent.acting_heads()
    acting = np.random.default_rng(stream(seed, SAMPLE_ACTING))
    picking = np.random.default_rng(stream(seed, PICKING))
    terminate = cfg.n_options > 1
    wanted = STEPS_PER_STATE * count
    limit = max(MAX_SAMPLING_STEPS, wanted)
    kept: list[Visit] = []
    seen, episode = 0, 0
    try:
        while (episode < MIN_EPISODES or seen < wanted) and seen < limit:
            reset_seed = int(stream(seed, RESETS, episode).generate_state(1)[0])
            raw, _ = env.reset(seed=reset_seed)
            option = np.zeros(1, dtype=np.int64)
            start = np.ones(1, dtype=bool)
            t, done = 0, False
            while not done and seen < limit:
                obs = agent.normalise(np.asarray(raw, dtype=np.float64)[None], update=False)
                step = act(agent, heads, option, start, obs, acting, terminate)
                option = step["option"]
                slot = seen if seen < count else int(picking.integers(seen + 1))
                if slot < count:
                    visit = Visit(episode, t, snapshot(env), obs[0].copy(), int(option[0]))
                    kept[slot : slot + 1] = [visit]
                action = env_actions(agent, env.action_space, step["action"])[0]
                raw, _, terminated, truncated, _ = env.step(action)
                done = bool(terminated or truncated)
                start = np.zeros(1, dtype=bool)
                t, seen = t + 1, seen + 1
            episode += 1
    finally:
        env.close()
    return sorted(kept, key=lambda v: (v.episode, v.step))


# -- 3. roll-outs from a state ---------------------------------------------------------------


def rollout_envs(cfg: PPOCConfig, count: int) -> list[gym.Env]:
    """``count`` copies of the environment without a time limit, reset once (Gymnasium
    refuses a step before the first reset; ``restore`` then sets their state)."""
    kwargs = {**cfg.env_kwargs, "max_episode_steps": NO_TIME_LIMIT}
    envs = [make_env(cfg.env, kwargs) for _ in range(count)]
    for j, env in enumerate(envs):
        env.reset(seed=j)
    return envs


@dataclass
class Rollouts:
    """The roll-outs from one state: return G (scaled-reward units), steps taken, whether each
    ended by the episode's termination (else: at the horizon, or truncated by the environment
    itself), and sum_k c^k delta_k^2 of the mean critic's TD errors along each, for c = gamma^2
    (``td_sums``: the fixed point of the paper's target) and c = (gamma lambda)^2
    (``dve_sums``: of the dve target)."""

    returns: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    td_sums: np.ndarray
    dve_sums: np.ndarray


def rollout_returns(
    agent: SafePPOC, visit: Visit, envs: list[gym.Env], horizon: int, seed: int, index: int
) -> Rollouts:
    """One roll-out per environment of ``envs`` from ``visit`` (state number ``index``), all
    stepped together: G = sum_t gamma^t r'_t, r'_t the scaled reward less xi where the option
    is switched at the next step (see the module docstring). Along each, the TD errors of
    the mean critic as training forms them, delta_t = r'_t + gamma Q(s_{t+1}, w_{t+1}) -
    Q(s_t, w_t) (the next option sampled; no next value after termination or at the horizon,
    where the weight left is below gamma^(2H) < 1e-8), summed as sum_t c^t delta_t^2."""
    cfg = agent.cfg
    m = len(envs)
    for j, env in enumerate(envs):
        restore(env, visit.snapshot)
        reseed(env, stream(seed, ROLLOUT_ENV, index, j))
    rng = np.random.default_rng(stream(seed, ROLLOUT_ACTING, index))
    heads = agent.acting_heads()
    space = envs[0].action_space
    gamma, xi = cfg.gamma, cfg.deliberation_cost
    terminate = cfg.n_options > 1
    obs = np.repeat(visit.obs[None], m, axis=0)
    option = np.full(m, visit.option, dtype=np.int64)
    not_start = np.zeros(m, dtype=bool)
    returns, lengths = np.zeros(m), np.zeros(m, dtype=np.int64)
    terminated = np.zeros(m, dtype=bool)
    live = np.arange(m)
    discount, previous = 1.0, 0.0
    c = np.array([gamma**2, (gamma * cfg.gae_lambda) ** 2])  # td, dve
    sums, weight = np.zeros((2, m)), np.ones(2)  # weight: c^(t-1) at step t
    q_prev, r_prev = np.zeros(m), np.zeros(m)  # Q(s_{t-1}, w_{t-1}) and r'_{t-1}
    for t in range(horizon):
        # At s itself (t = 0) the termination decision is made: w stays in control.
        step = act(
            agent, heads, option[live], not_start[: len(live)], obs[live], rng, terminate and t > 0
        )
        if t > 0 and xi != 0.0:
            returns[live] -= xi * previous * step["switch"]
            r_prev[live] -= xi * step["switch"]
        if t > 0:
            delta = r_prev[live] + gamma * step["q"] - q_prev[live]
            sums[:, live] += weight[:, None] * delta**2
            weight = weight * c
        q_prev[live] = step["q"]
        option[live] = step["option"]
        actions = env_actions(agent, space, step["action"])
        rewards = np.empty(len(live))
        done = np.zeros(len(live), dtype=bool)
        raws = []
        for k, j in enumerate(live):
            raw, reward, term, trunc, _ = envs[j].step(actions[k])
            rewards[k], done[k] = reward, term or trunc
            terminated[j] = term
            raws.append(raw)
        r_prev[live] = scaled_rewards(agent, rewards)
        returns[live] += discount * r_prev[live]
        lengths[live] += 1
        obs[live] = agent.normalise(np.asarray(raws, dtype=np.float64), update=False)
        ended = live[done]  # their last TD error: no next value
        sums[:, ended] += weight[:, None] * (r_prev[ended] - q_prev[ended]) ** 2
        live = live[~done]
        if not len(live):
            break
        previous, discount = discount, discount * gamma
    else:  # at the horizon
        sums[:, live] += weight[:, None] * (r_prev[live] - q_prev[live]) ** 2
    return Rollouts(returns, lengths, terminated, sums[0], sums[1])


# -- 4. per-state moments --------------------------------------------------------------------


def mc_moments(returns: np.ndarray) -> dict[str, float]:
    """Mean and variance (ddof 1) of the returns along the last axis, with standard errors
    sqrt(s^2 / M) and sqrt((m4 - s^4 (M - 3) / (M - 1)) / M) (``returns.sample_moments``:
    returns all equal have variance exactly 0)."""
    mean, var, se_mean, se_var = sample_moments(np.asarray(returns, dtype=np.float64))
    return {"mc_mean": mean, "mc_var": var, "se_mean": se_mean, "se_var": se_var}


@dataclass
class Measurement:
    """The oracle's raw material: K sampled states, the critics' estimates there (Q and every
    variance head at the state's option) and the M roll-outs' returns from each."""

    visits: list[Visit]
    q: np.ndarray  # (K,)
    estimates: dict[str, np.ndarray]  # name -> (K,)
    returns: np.ndarray  # (K, M)
    lengths: np.ndarray  # (K, M)
    terminated: np.ndarray  # (K, M)
    horizon: int
    seconds: float  # wall time of the roll-outs
    td_sums: np.ndarray  # (K, M): sum_t gamma^2t delta_t^2 along each roll-out
    dve_sums: np.ndarray  # (K, M): sum_t (gamma lambda)^2t delta_t^2

    def moments(self) -> dict[str, np.ndarray]:
        return mc_moments(self.returns)  # type: ignore[return-value]

    def target_means(self, variance_lambda: float) -> dict[str, np.ndarray]:
        """Per head (as ``estimates``), the mean over the roll-outs of the target it is
        trained on, as a variance, (K,): what the head converges to at these states, against
        which its fit is judged apart from its target's bias (``returns.head_target``):

            deviation (lambda 1)   mean (G - Q)^2
            td                     mean sum_t gamma^2t delta_t^2
            dve                    mean sum_t (gamma lambda)^2t delta_t^2
            moment                 mean G^2 - Q^2

        nan for a deviation target of lambda < 1 (its bootstrapped mixture is not measured)."""
        g, q = self.returns, self.q[:, None]
        by_target = {
            "deviation": ((g - q) ** 2).mean(axis=1)
            if variance_lambda == 1.0
            else np.full(len(self.q), np.nan),
            "td": self.td_sums.mean(axis=1),
            "dve": self.dve_sums.mean(axis=1),
            "moment": (g**2).mean(axis=1) - self.q**2,
        }
        return {name: by_target[head_target(name)] for name in self.estimates}


def measure(
    agent: SafePPOC,
    states: int,
    rollouts: int,
    seed: int = 0,
    horizon: int | None = None,
    progress: bool = False,
) -> Measurement:
    """Sample ``states`` states, read the critics there and roll out ``rollouts`` returns from
    each (steps 2-4 of the module docstring)."""
    check_settings(states, rollouts, horizon)
    cfg = agent.cfg
    h = default_horizon(cfg.gamma) if horizon is None else horizon
    visits = sample_states(agent, states, seed)
    obs = np.stack([v.obs for v in visits])
    rows = np.arange(len(visits))
    options = np.array([v.option for v in visits], dtype=np.int64)
    q = np.asarray(agent.acting_heads()(obs)["q"])[rows, options]
    estimates = {
        str(name): np.asarray(values, dtype=np.float64)[rows, options]
        for name, values in agent.variance_estimates(obs).items()
    }
    if BASELINE in estimates:
        raise ValueError(f"a variance head may not be named {BASELINE!r} (the baseline's name)")
    envs = rollout_envs(cfg, rollouts)
    results = []
    start = time.perf_counter()
    try:
        bar = tqdm(visits, desc="states", unit="state", disable=not progress, leave=False)
        for i, visit in enumerate(bar):
            results.append(rollout_returns(agent, visit, envs, h, seed, i))
    finally:
        for env in envs:
            env.close()
    return Measurement(
        visits=visits,
        q=q,
        estimates=estimates,
        returns=np.stack([r.returns for r in results]),
        lengths=np.stack([r.lengths for r in results]),
        terminated=np.stack([r.terminated for r in results]),
        horizon=h,
        seconds=time.perf_counter() - start,
        td_sums=np.stack([r.td_sums for r in results]),
        dve_sums=np.stack([r.dve_sums for r in results]),
    )


# -- 5. summaries and the verdict ------------------------------------------------------------


def rank_correlation(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (``scipy.stats.spearmanr``); nan for a constant input."""
    from scipy.stats import spearmanr

    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(spearmanr(x, y).statistic)


def estimator_summary(estimate: np.ndarray, target: np.ndarray) -> dict[str, Any]:
    """Ratio estimate / target over the states where the target is finite and non-zero: its
    median and interquartile range, the share within a factor 2 (a ratio of the wrong sign is
    outside), and the Spearman rank correlation over all states."""
    estimate = np.asarray(estimate, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    ok = np.isfinite(estimate) & np.isfinite(target) & (target != 0)
    ratio = estimate[ok] / target[ok]
    nan = float("nan")
    if ratio.size:
        q25, median, q75 = (float(v) for v in np.percentile(ratio, [25, 50, 75]))
        within = float(((ratio >= 1 / FACTOR) & (ratio <= FACTOR)).mean())
    else:
        q25 = median = q75 = within = nan
    return {
        "median_ratio": median,
        "ratio_iqr": [q25, q75],
        "within_factor_2": within,
        "spearman": rank_correlation(estimate, target),
        "states": int(ok.sum()),
    }


def target_ratios(target: np.ndarray, mc_var: np.ndarray) -> dict[str, float]:
    """A head's training target against the MC variance: the median over the states of
    target / MC variance and mean target / mean MC variance (nan where none is finite)."""
    ok = np.isfinite(target) & (mc_var > 0)
    if not ok.any():
        return {"target_median_ratio": math.nan, "target_mean_ratio": math.nan}
    return {
        "target_median_ratio": float(np.median(target[ok] / mc_var[ok])),
        "target_mean_ratio": float(target[ok].mean() / mc_var[ok].mean()),
    }


def calibrated(
    summary: dict[str, Any], low: float = 0.67, high: float = 1.5, within: float = 0.7
) -> bool:
    """The verdict on one estimator's summary: median ratio in [low, high] and at least
    ``within`` of the states within a factor 2 of the Monte Carlo value."""
    median, share = summary["median_ratio"], summary["within_factor_2"]
    return bool(
        np.isfinite(median) and low <= median <= high and np.isfinite(share) and share >= within
    )


def summarise(
    q: np.ndarray,
    estimates: dict[str, np.ndarray],
    mc_mean: np.ndarray,
    mc_var: np.ndarray,
    se_var: np.ndarray | None = None,
    rollouts: int | None = None,
    targets: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Q against the MC mean, every variance estimate and the constant baseline (the mean MC
    variance over the states) against the MC variance, each with its verdict; the median of
    (Q - MC mean)^2 / MC variance (how far an estimator that regresses (G - Q)^2 sits above
    the variance, since E[(G - Q)^2] = Var + (Q - mean)^2; Monte Carlo noise alone adds 1/M).
    With ``targets`` (``Measurement.target_means``), each head's summary also holds its own
    target's mean over the MC variance (median over the states, ``target_median_ratio``, and
    the ratio of the means, ``target_mean_ratio``): a head whose target is near 1 but which
    is not fits badly; one whose target is off learns a biased target."""
    mc_var = np.asarray(mc_var, dtype=np.float64)
    baseline = float(mc_var.mean())
    heads = {name: np.asarray(v, dtype=np.float64) for name, v in estimates.items()}
    heads[BASELINE] = np.full(mc_var.shape, baseline)
    variance = {name: estimator_summary(v, mc_var) for name, v in heads.items()}
    q_summary = estimator_summary(q, mc_mean)
    for s in (q_summary, *variance.values()):
        s["calibrated"] = calibrated(s)
    for name, target in (targets or {}).items():
        variance[name] |= target_ratios(np.asarray(target, dtype=np.float64), mc_var)
    positive = mc_var > 0
    error = (np.asarray(q) - np.asarray(mc_mean)) ** 2
    out: dict[str, Any] = {
        "q": q_summary,
        "variance": variance,
        "constant_baseline": baseline,
        "q_squared_error_over_variance_median": (
            float(np.median(error[positive] / mc_var[positive])) if positive.any() else math.nan
        ),
    }
    if rollouts is not None:
        out["q_squared_error_over_variance_mc_noise"] = 1.0 / rollouts
    if se_var is not None and positive.any():
        out["mc_variance_relative_se_median"] = float(
            np.median(np.asarray(se_var)[positive] / mc_var[positive])
        )
    return out


def state_rows(m: Measurement, targets: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """One JSON row per state: where it was visited, its option, the critics' estimates and
    their targets' means (``Measurement.target_means``), the Monte Carlo moments and how its
    roll-outs ended."""
    mom = m.moments()
    rows = []
    for i, v in enumerate(m.visits):
        rows.append(
            {
                "episode": v.episode,
                "step": v.step,
                "option": v.option,
                "q": float(m.q[i]),
                "variance_estimates": {k: float(e[i]) for k, e in m.estimates.items()},
                "target_means": {k: float(e[i]) for k, e in targets.items()},
                **{k: float(mom[k][i]) for k in ("mc_mean", "se_mean", "mc_var", "se_var")},
                "rollouts_terminated": int(m.terminated[i].sum()),
                "mean_rollout_length": float(m.lengths[i].mean()),
            }
        )
    return rows


def json_safe(x: Any) -> Any:
    """nan and infinities as null (JSON has neither)."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# -- the command -----------------------------------------------------------------------------


def check_critic(
    run: str | Path,
    states: int = 30,
    rollouts: int = 50,
    seed: int = 0,
    horizon: int | None = None,
    out: str | Path | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Check the critics of the deep run ``run`` at its checkpoint against Monte Carlo
    roll-outs (module docstring); write ``critic_check.json`` and ``calibration.png`` to
    ``out`` (default ``RUN/critic_check``) together; return the JSON's content with the
    output folder under ``"folder"``."""
    check_settings(states, rollouts, horizon)
    check_int("seed", seed, 0)
    folder = RunFolder(run)
    trainer = folder.trainer()
    if trainer != "deep":
        raise ValueError(f"check-critic needs a deep run folder; {run} is a {trainer} run")
    cfg = folder.load_config(PPOCConfig)
    require_restorable(cfg)
    h = default_horizon(cfg.gamma) if horizon is None else horizon
    from safeoc.deep.evaluate import load_agent

    agent = load_agent(Path(run))
    m = measure(agent, states, rollouts, seed, h, progress)
    mom = m.moments()
    targets = m.target_means(cfg.variance_lambda)
    summary = summarise(
        m.q, m.estimates, mom["mc_mean"], mom["mc_var"], mom["se_var"], rollouts, targets
    )
    steps = int(m.lengths.sum())
    result: dict[str, Any] = {
        "run": str(Path(run).resolve()),  # so --out tells this run's check from another's
        "env": cfg.env,
        "global_step": agent.global_step,
        "update": agent.update,
        "settings": {
            "states": states,
            "rollouts": rollouts,
            "seed": seed,
            "horizon": h,
            "gamma": cfg.gamma,
            "deliberation_cost": cfg.deliberation_cost,
            "scale_rewards": cfg.scale_rewards,
            "reward_divisor": (
                float(np.sqrt(float(agent.ret_rms.var) + 1e-8)) if cfg.scale_rewards else 1.0
            ),
            "reward_clip": cfg.reward_clip,
            "normalize_obs": cfg.normalize_obs,
            "units": "scaled reward" if cfg.scale_rewards else "reward",
            "variance_standard_error": "sqrt((m4 - s^4 (M-3)/(M-1)) / M)",
            "verdict": "median ratio in [0.67, 1.5] and >= 70% of states within a factor 2",
        },
        "rows": state_rows(m, targets),
        "summary": summary,
        "cost": {
            "env_steps": steps,
            "rollout_seconds": m.seconds,
            "seconds_per_env_step": m.seconds / max(steps, 1),
            "rollouts_terminated": int(m.terminated.sum()),
            "rollouts_at_horizon": int((m.lengths == h).sum()),
        },
    }
    result = json_safe(result)
    out_folder = Path(out) if out is not None else folder.path / OUT_FOLDER
    with written_together(out_folder) as staging:
        write_json(staging / RESULT_FILE, result)
        save_calibration_figure(
            staging / FIGURE_FILE,
            q=m.q,
            mc_mean=mom["mc_mean"],
            se_mean=mom["se_mean"],
            mc_var=mom["mc_var"],
            se_var=mom["se_var"],
            estimates=m.estimates,
            summary=result["summary"],
            title=f"{cfg.env} at step {agent.global_step}: {states} states x {rollouts} "
            f"roll-outs, horizon {h}",
        )
    return {**result, "folder": str(out_folder)}


ENOUGH_ROLLOUTS = 200  # where an exact head is within a factor 2 at >= 87% of states


def noise_hints(result: dict[str, Any]) -> list[str]:
    """A line per variance head whose verdict failed on the factor-2 share alone, with a median
    ratio in range, at fewer than ``ENOUGH_ROLLOUTS`` roll-outs: there the Monte Carlo noise can
    put even an exact head outside a factor 2 at up to 40% of the states for skewed returns
    (benchmarks/oracle_noise.py), so the same states with more roll-outs tell."""
    rollouts = result["settings"]["rollouts"]
    if rollouts >= ENOUGH_ROLLOUTS:
        return []
    lines = []
    for name, e in result["summary"]["variance"].items():
        median, share = e["median_ratio"], e["within_factor_2"]
        if name == BASELINE or e["calibrated"] or median is None or share is None:
            continue
        if calibrated({**e, "within_factor_2": 1.0}):  # the median alone passes
            lines.append(
                f"sigma {name}: median ratio in range but {100 * share:.0f}% within x2; at "
                f"{rollouts} roll-outs the Monte Carlo noise alone can do that: run again with "
                f"--rollouts {ENOUGH_ROLLOUTS} and the same --seed (the same states)"
            )
    return lines


def summary_table(result: dict[str, Any]) -> str:
    """The estimators' summaries as a short plain-text table."""

    def num(x: Any, fmt: str = ".3g") -> str:
        return "nan" if x is None else format(x, fmt)

    s, cfg = result["summary"], result["settings"]
    lines = [
        f"check-critic {result['run']}: {result['env']} at step {result['global_step']}; "
        f"{cfg['states']} states x {cfg['rollouts']} roll-outs, horizon {cfg['horizon']}, "
        f"returns in {cfg['units']} units",
        f"{'estimator':<20} {'median ratio':>12} {'IQR of ratio':>18} {'within x2':>9} "
        f"{'Spearman':>8} {'target/MC':>9}  verdict",
    ]
    named = [("Q (mean)", s["q"])]
    named += [(f"sigma {k}", v) for k, v in s["variance"].items()]
    for name, e in named:
        low, high = e["ratio_iqr"]
        share = "nan" if e["within_factor_2"] is None else f"{100 * e['within_factor_2']:.0f}%"
        target = num(e["target_median_ratio"]) if "target_median_ratio" in e else "-"
        lines.append(
            f"{name:<20} {num(e['median_ratio']):>12} {f'[{num(low)}, {num(high)}]':>18} "
            f"{share:>9} {num(e['spearman'], '.2f'):>8} {target:>9}  "
            f"{'calibrated' if e['calibrated'] else 'NOT calibrated'}"
        )
    noise = s.get("q_squared_error_over_variance_mc_noise")
    lines.append(
        f"median (Q - MC mean)^2 / MC variance: {num(s['q_squared_error_over_variance_median'])}"
        + (f" (Monte Carlo noise alone: {num(noise)})" if noise is not None else "")
    )
    lines.append(
        "target/MC: the median over the states of the head's own training target (its mean "
        "over the roll-outs) / MC variance: near 1 with a ratio far from 1, the head does not "
        "fit its target; far from 1, the target itself is biased"
    )
    lines += noise_hints(result)
    cost = result["cost"]
    lines.append(
        f"{cost['env_steps']} environment steps in {cost['rollout_seconds']:.1f} s "
        f"({1e6 * cost['seconds_per_env_step']:.0f} us per step)"
    )
    return "\n".join(lines)
