"""The Monte Carlo oracle of Safe-PPOC's critics (`safeoc check-critic`): its mean and variance
against the exact evaluator, the deliberation cost against a linear solve, snapshots that
replay exactly, the summaries and verdict, and the command end to end."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import matplotlib.image as mpimg
import numpy as np
import pytest
import torch

import deep_envs  # noqa: F401  (registers the test environments)
from deep_envs import ModelEnv, noisy_chain_model
from safeoc.cli import main
from safeoc.deep.config import PPOCConfig
from safeoc.deep.envs import make_env
from safeoc.deep.envstate import can_snapshot, snapshot
from safeoc.deep.networks import NumpyHeads
from safeoc.deep.ppoc import SafePPOC, softmax
from safeoc.envs.model import TabularModel
from safeoc.experiments.critic_check import (
    Measurement,
    calibrated,
    default_horizon,
    estimator_summary,
    mc_moments,
    measure,
    rollout_envs,
    summarise,
)
from safeoc.tabular.exact import (
    ExactValues,
    OptionPolicy,
    chain_matrix,
    evaluate,
    nonterminal_P,
    solve_on_chain,
)

GAMMA = 0.9
CHAIN = "safeoc_test/SnapshotNoisyChain-v0"


class TableModelEnv(ModelEnv):
    """``ModelEnv`` with Gymnasium's toy-text table ``P[s][a] = [(p, s', mean reward,
    terminal)]``, so that ``envstate`` snapshots and restores it by its state ``s`` (without a
    step limit, ``s`` is its whole state; its reward noise comes from its generator)."""

    def __init__(self, model: TabularModel, table: dict[int, Any]) -> None:
        super().__init__(model)
        self.P = table
        self._cdf = np.cumsum(model.P, axis=2)
        self._sd = np.sqrt(model.reward_var)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """``ModelEnv.step`` by an inverse-CDF draw (~10x faster than ``choice``)."""
        m, s, a = self._model, self.s, int(action)
        s2 = min(
            int(np.searchsorted(self._cdf[s, a], self.np_random.random(), "right")), m.n_states - 1
        )
        r = float(m.reward_mean[s, a, s2])
        if self._sd[s, a, s2] > 0:
            r += float(self._sd[s, a, s2] * self.np_random.standard_normal())
        terminated = bool(m.terminal[s2])
        self.s = s2
        return self.onehot(), r, terminated, False, {}


def toy_text_table(model: TabularModel) -> dict[int, Any]:
    return {
        s: {
            a: [
                (float(model.P[s, a, t]), t, float(model.reward_mean[s, a, t]), bool(done))
                for t, done in enumerate(model.terminal)
                if model.P[s, a, t] > 0
            ]
            for a in range(model.n_actions)
        }
        for s in range(model.n_states)
    }


MODEL = noisy_chain_model()
TABLE = toy_text_table(MODEL)
if CHAIN not in gym.registry:
    gym.register(CHAIN, entry_point=lambda: TableModelEnv(MODEL, TABLE), disable_env_checker=True)


def chain_agent(**kw: Any) -> SafePPOC:
    """An agent on the noisy chain whose options act differently: random actor, option and
    termination heads (as ``test_deep_exact.train_critics_only``), nothing normalised."""
    settings = dict(
        env=CHAIN,
        n_options=2,
        gamma=GAMMA,
        normalize_obs=False,
        scale_rewards=False,
        compile=False,
        n_steps=64,
        n_minibatches=4,
        total_steps=64,
    )
    agent = SafePPOC(PPOCConfig(**{**settings, **kw}))
    agent.envs.close()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for lin in (agent.net.pi_head, agent.net.option_head, agent.net.beta_head):
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g))
            lin.bias.copy_(torch.randn(lin.bias.shape, generator=g))
    return agent


def network_policy(agent: SafePPOC) -> OptionPolicy:
    """pi, beta and mu of the network at every one-hot state (``test_deep_exact``)."""
    h = NumpyHeads(agent.net)(np.eye(agent.net.critic[0].in_features))
    return OptionPolicy(pi=softmax(h["pi_out"]), beta=h["beta"], mu=softmax(h["option_logits"]))


def states_and_options(m: Measurement) -> tuple[np.ndarray, np.ndarray]:
    s = np.array([v.obs.argmax() for v in m.visits])
    return s, np.array([v.option for v in m.visits])


def z_scores(m: Measurement, mean: np.ndarray, var: np.ndarray | None) -> np.ndarray:
    """(MC - exact) / standard error at every sampled (s, w), for the mean and the variance."""
    mom = m.moments()
    s, w = states_and_options(m)
    out = [(mom["mc_mean"] - mean[s, w]) / mom["se_mean"]]
    if var is not None:
        out.append((mom["mc_var"] - var[s, w]) / mom["se_var"])
    return np.concatenate(out)


def assert_unbiased(z: np.ndarray) -> None:
    """Every |z| < 4 and a mean z^2 (over >= 20 values) that a correct estimator with correct
    standard errors gives: 1 in expectation, with a standard deviation of at most 0.32, so in
    [0.25, 2]; estimates off by a few standard errors, or standard errors off by a factor 2,
    leave it."""
    assert len(z) >= 20 and np.abs(z).max() < 4, z
    assert 0.25 < float((z**2).mean()) < 2.0, z


@pytest.fixture(scope="module")
def chain() -> tuple[SafePPOC, ExactValues, Measurement]:
    agent = chain_agent()
    exact = evaluate(network_policy(agent), MODEL, GAMMA)
    sigma = exact.sigma_sw
    agent.variance_estimates = lambda obs: {  # type: ignore[method-assign]
        "exact": sigma[obs.argmax(axis=1)],
        "four_times": 4.0 * sigma[obs.argmax(axis=1)],
    }
    return agent, exact, measure(agent, states=12, rollouts=500, seed=0)


def test_the_oracle_equals_the_exact_mean_and_variance_of_the_agents_policy(
    chain: tuple[SafePPOC, ExactValues, Measurement],
) -> None:
    # 12 states drawn from the agent's own episodes, 500 roll-outs each: the MC mean and
    # variance per (s, w) against safeoc.tabular.exact for the network's own pi, beta, mu.
    agent, exact, m = chain
    s, w = states_and_options(m)
    assert len(set(s)) >= 3 and len(set(w)) == 2  # several states, both options
    assert_unbiased(z_scores(m, exact.Q_sw, exact.sigma_sw))
    # The options differ, so a wrong option (or a termination decision at s) would show.
    live = ~MODEL.terminal
    assert np.abs(exact.Q_sw[live, 0] - exact.Q_sw[live, 1]).max() > 0.5
    # Q is read from the network at the sampled observation and option.
    assert np.allclose(m.q, NumpyHeads(agent.net)(np.eye(5))["q"][s, w])
    assert m.horizon == default_horizon(GAMMA) == 88


def test_returns_are_in_the_frozen_scaled_reward_units() -> None:
    # Reward scaling on, with the return statistics frozen at variance 4: every reward is
    # halved, so the mean is Q / 2 and the variance sigma / 4 (the clip at 10 never binds).
    agent = chain_agent(scale_rewards=True)
    agent.ret_rms.moments[1, 0] = 4.0
    exact = evaluate(network_policy(agent), MODEL, GAMMA)
    m = measure(agent, states=10, rollouts=400, seed=1)
    scale = np.sqrt(4.0 + 1e-8)
    assert_unbiased(z_scores(m, exact.Q_sw / scale, exact.sigma_sw / scale**2))
    assert agent.ret_rms.moments[1, 0] == 4.0  # frozen: not updated by the roll-outs


def q_with_deliberation_cost(policy: OptionPolicy, model: TabularModel, xi: float) -> np.ndarray:
    """Q(s, w) when each termination at a non-terminal arrival s' costs xi in the reward of the
    step that arrived there: (I - gamma M) Q = r_pi - xi E[beta(S', w) | s, w]."""
    P_nt = nonterminal_P(model)
    r_sa = model.expected_reward() * (~model.terminal)[:, None]
    rhs = np.einsum("swa,sa->sw", policy.pi, r_sa)
    rhs -= xi * np.einsum("swa,sat,tw->sw", policy.pi, P_nt, policy.beta)
    return solve_on_chain(chain_matrix(policy, P_nt), GAMMA, rhs)


def test_the_deliberation_cost_is_charged_at_each_switch() -> None:
    # The exact evaluator has no deliberation cost; the mean with it is one linear solve
    # (checked against the evaluator at xi = 0). xi = 2 moves Q by far more than the MC error,
    # and charging it one step late (gamma xi) would move it by ~4 standard errors.
    xi = 2.0
    agent = chain_agent(deliberation_cost=xi)
    model, policy = MODEL, network_policy(agent)
    assert np.allclose(
        q_with_deliberation_cost(policy, model, 0.0), evaluate(policy, model, GAMMA).Q_sw
    )
    want = q_with_deliberation_cost(policy, model, xi)
    m = measure(agent, states=20, rollouts=400, seed=2)
    assert_unbiased(z_scores(m, want, None))
    z_free = z_scores(m, q_with_deliberation_cost(policy, model, 0.0), None)
    assert np.median(np.abs(z_free)) > 8


def test_the_verdict_passes_the_exact_sigma_and_fails_four_times_it(
    chain: tuple[SafePPOC, ExactValues, Measurement],
) -> None:
    _, _, m = chain
    mom = m.moments()
    summary = summarise(m.q, m.estimates, mom["mc_mean"], mom["mc_var"], mom["se_var"], 500)
    heads = summary["variance"]
    assert set(heads) == {"exact", "four_times", "constant"}
    assert calibrated(heads["exact"]) and heads["exact"]["calibrated"]
    assert 0.9 < heads["exact"]["median_ratio"] < 1.1 and heads["exact"]["within_factor_2"] == 1
    assert not calibrated(heads["four_times"]) and not heads["four_times"]["calibrated"]
    assert heads["four_times"]["median_ratio"] == pytest.approx(4 * heads["exact"]["median_ratio"])
    # The baseline predicts the mean MC variance over the states everywhere.
    baseline = mom["mc_var"].mean()
    assert summary["constant_baseline"] == pytest.approx(baseline)
    ratio = baseline / mom["mc_var"]
    assert heads["constant"]["median_ratio"] == pytest.approx(np.median(ratio))
    assert heads["constant"]["within_factor_2"] == pytest.approx(
        ((ratio >= 0.5) & (ratio <= 2)).mean()
    )
    assert np.isnan(heads["constant"]["spearman"]) and heads["exact"]["spearman"] > 0.9
    # Q here is an untrained critic: far off, and the floor says how far against sigma.
    error = (m.q - mom["mc_mean"]) ** 2 / mom["mc_var"]
    assert summary["q_squared_error_over_variance_median"] == pytest.approx(np.median(error))


def test_summary_by_hand_and_the_verdicts_thresholds() -> None:
    s = estimator_summary(np.array([1.0, 2.0, 3.0, 4.0]), np.ones(4))
    assert s["median_ratio"] == 2.5 and s["ratio_iqr"] == [1.75, 3.25]
    assert s["within_factor_2"] == 0.5 and np.isnan(s["spearman"]) and s["states"] == 4
    s = estimator_summary(np.array([-1.0, 1.0, 1.4, 0.9]), np.array([1.0, 2.0, 1.0, 0.0]))
    assert s["states"] == 3 and s["within_factor_2"] == pytest.approx(2 / 3)  # -1: wrong sign
    assert s["median_ratio"] == 0.5
    ok = {"median_ratio": 0.67, "within_factor_2": 0.7}
    assert calibrated(ok) and calibrated({**ok, "median_ratio": 1.5})
    assert not calibrated({**ok, "median_ratio": 0.66}) and not calibrated(
        {**ok, "median_ratio": 1.51}
    )
    assert not calibrated({**ok, "within_factor_2": 0.69})
    assert calibrated({**ok, "median_ratio": 3.0}, high=4.0)
    assert not calibrated({"median_ratio": float("nan"), "within_factor_2": 1.0})
    mom = mc_moments(np.array([1.0, 2.0, 3.0, 4.0]))  # m4 = 2.5625, s^2 = 5/3
    assert mom["mc_mean"] == 2.5 and mom["mc_var"] == pytest.approx(5 / 3)
    assert mom["se_mean"] == pytest.approx(np.sqrt(5 / 12))
    assert mom["se_var"] == pytest.approx(np.sqrt((2.5625 - (5 / 3) ** 2 / 3) / 4))
    # Equal returns: variance 0 exactly (0.7 x 3 leaves 1.8e-32 after subtracting the rounded
    # mean), so that the summaries leave the state out as they leave out any zero variance.
    same = mc_moments(np.array([[0.7, 0.7, 0.7], [1.0, 2.0, 3.0]]))
    assert same["mc_var"][0] == 0.0 and same["se_var"][0] == 0.0
    assert same["mc_var"][1] == pytest.approx(1.0)
    assert [default_horizon(g) for g in (0.99, 0.9, 0.0)] == [917, 88, 1]
    assert 0.99**917 < 1e-4 <= 0.99**916
    with pytest.raises(ValueError, match="give --horizon"):
        default_horizon(1.0)


def replay(env_id: str, kwargs: dict[str, Any], burn: int, steps: int) -> tuple[bool, bool]:
    """Record ``steps`` random actions, rewards and observations after ``burn`` steps; replay
    the actions in a copy without a time limit restored to the snapshot (its own generator
    restored too). Returns whether the replay matched exactly and whether a copy given a
    fresh generator, as the oracle's roll-outs are, took another path."""
    env = make_env(env_id, kwargs)
    env.action_space.seed(0)
    env.reset(seed=3)
    for _ in range(burn):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    snap = snapshot(env)
    actions, record = [], []
    for _ in range(steps):
        actions.append(env.action_space.sample())
        o, r, term, trunc, _ = env.step(actions[-1])
        record.append((np.array(o), r, term))
        if term or trunc:
            break
    (copy, other) = rollout_envs(PPOCConfig(env=env_id, env_kwargs=kwargs), 2)
    from safeoc.deep.envstate import reseed, restore

    restore(copy, snap)
    restore(other, snap)
    reseed(other, np.random.SeedSequence(12345))
    same, differs = True, False
    for a, (o, r, term) in zip(actions, record, strict=False):
        o2, r2, term2, _, _ = copy.step(a)
        same &= bool(np.array_equal(np.array(o2), o) and r2 == r and term2 == term)
        o3, r3, _, _, _ = other.step(a)
        differs |= not (np.array_equal(np.array(o3), o) and r3 == r)
    for e in (env, copy, other):
        e.close()
    return same, differs


@pytest.mark.parametrize(
    ("env_id", "kwargs", "stochastic"),
    [
        ("Hopper-v5", {}, False),
        ("FrozenLake-v1", {"is_slippery": True}, True),
        ("safeoc/FrozenFourRooms-v0", {}, True),
        ("MinAtar/Breakout-v1", {}, True),
        ("MinAtar/Asterix-v1", {}, True),
    ],
)
def test_a_restored_snapshot_replays_the_recorded_rewards_exactly(
    env_id: str, kwargs: dict[str, Any], stochastic: bool
) -> None:
    if env_id.startswith("MinAtar/"):
        pytest.importorskip("minatar")
    env = make_env(env_id, kwargs)
    env.reset(seed=0)
    assert can_snapshot(env)
    same, differs = replay(env_id, kwargs, burn=15, steps=60)
    assert same
    # Slippery transitions and frozen rewards come from the environment's generator, MinAtar's
    # spawns and sticky actions from the game's RandomState; the oracle renews both per
    # roll-out. Hopper's steps use none.
    assert differs == stochastic


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "deep"
    args = ["train", "deep", "--env", CHAIN, "--steps", "128", "--n-steps", "64"]
    args += ["--minibatches", "4", "--gamma", "0.9", "--out", str(out), "--no-progress"]
    assert main([*args, "--no-tensorboard", "--side-variance-heads"]) == 0
    return out


def test_the_command_writes_the_json_and_the_figure(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "check"
    args = ["check-critic", str(tiny_run), "--states", "3", "--rollouts", "4", "--seed", "1"]
    assert main([*args, "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "sigma td" in printed and "sigma constant" in printed and "Q (mean)" in printed
    result = json.loads((out / "critic_check.json").read_text())
    assert result["settings"]["states"] == 3 and result["settings"]["horizon"] == 88
    # Every head the agent reports (the acting one and the side heads) and the baseline.
    heads = {"td", "deviation", "dve", "moment"}
    assert len(result["rows"]) == 3 and set(result["summary"]["variance"]) == {*heads, "constant"}
    assert all(set(r["variance_estimates"]) == heads for r in result["rows"])
    image = mpimg.imread(out / "calibration.png")
    assert image.ndim == 3 and image.shape[0] > 200
    assert sorted(p.name for p in tmp_path.iterdir()) == ["check"]  # no staging left over
    # The default folder is RUN/critic_check.
    assert main(["check-critic", str(tiny_run), "--states", "2", "--rollouts", "2"]) == 0
    assert (tiny_run / "critic_check" / "critic_check.json").is_file()


def test_the_figure_counts_the_lower_error_bars_it_cuts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A log axis cannot show x - se <= 0: bars whose lower end lies below 0.1x are cut there
    # and the title says how many (here the 2nd and 3rd states'; the 1st ends at 0.4x).
    from matplotlib.axes import Axes

    from safeoc.plotting.calibration import save_calibration_figure

    titles: list[str] = []
    set_title = Axes.set_title
    monkeypatch.setattr(
        Axes,
        "set_title",
        lambda ax, label, **kw: titles.append(label) or set_title(ax, label, **kw),
    )
    stats = {"median_ratio": 1.0, "within_factor_2": 1.0, "spearman": 1.0, "calibrated": True}
    x = np.array([1.0, 2.0, 4.0])
    save_calibration_figure(
        tmp_path / "c.png",
        q=x,
        mc_mean=x,
        se_mean=0.1 * x,
        mc_var=x,
        se_var=np.array([0.6, 1.9, 5.0]),
        estimates={"td": x, "deviation": 2 * x},
        summary={
            "constant_baseline": None,
            "variance": {"td": stats, "deviation": stats},
            "q": stats,
        },
        title="t",
    )
    assert [t.count("2 lower error bars below 0.1x cut there") for t in titles] == [1, 1, 0]


def write_config(folder: Path, data: dict[str, Any]) -> Path:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(data))
    return folder


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--states", "1"], "--states must be an int >= 2, got 1"),
        (["--rollouts", "0"], "--rollouts must be an int >= 2, got 0"),
        (["--horizon", "0"], "--horizon must be an int >= 1, got 0"),
        (["--seed", "-1"], "--seed must be >= 0, got -1"),
    ],
)
def test_bad_values_are_one_line_and_exit_2(
    tiny_run: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    message: str,
) -> None:
    out = tmp_path / "check"
    assert main(["check-critic", str(tiny_run), *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_folders_that_cannot_be_checked_are_refused_in_one_line(
    tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    saved = json.loads((tiny_run / "config.json").read_text())
    cases = [
        (tmp_path / "empty", "is not a safeoc run folder"),
        (write_config(tmp_path / "tabular", {"trainer": "tabular"}), "needs a deep run folder"),
        (
            write_config(tmp_path / "model", {**saved, "env": "safeoc_test/NoisyChain-v0"}),
            "check-critic needs an environment whose state can be restored (MuJoCo, MinAtar, "
            "classic control, toy text); safeoc_test/NoisyChain-v0 cannot",
        ),
    ]
    (tmp_path / "empty").mkdir()
    for folder, message in cases:
        assert main(["check-critic", str(folder), "--states", "2", "--rollouts", "2"]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert not (folder / "critic_check").exists()


def test_a_verdict_failed_on_the_share_alone_at_few_rollouts_suggests_more() -> None:
    from safeoc.experiments.critic_check import noise_hints

    def head(median: float, within: float) -> dict[str, object]:
        ok = 0.67 <= median <= 1.5 and within >= 0.7
        return {"median_ratio": median, "within_factor_2": within, "calibrated": ok}

    variance = {
        "deviation": head(0.8, 0.62),  # the median passes, the share fails: a hint
        "td": head(3.0, 0.2),  # the median fails: the critic's error, no hint
        "dve": head(1.0, 0.9),  # calibrated
        "constant": head(1.0, 0.5),  # the baseline is not a head
    }
    result = {"settings": {"rollouts": 50}, "summary": {"variance": variance}}
    assert noise_hints(result) == [
        "sigma deviation: median ratio in range but 62% within x2; at 50 roll-outs the Monte "
        "Carlo noise alone can do that: run again with --rollouts 200 and the same --seed (the "
        "same states)"
    ]
    assert noise_hints({**result, "settings": {"rollouts": 200}}) == []
    variance["deviation"] = head(0.6, 0.62)
    assert noise_hints(result) == []


class ExactQHeads:
    """The network's acting heads with Q replaced by the exact Q(s, w) of its policy."""

    def __init__(self, heads: NumpyHeads, q_sw: np.ndarray) -> None:
        self.heads, self.q_sw, self.std = heads, q_sw, heads.std

    def __call__(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {**self.heads(obs), "q": self.q_sw[obs.argmax(axis=1)]}


def test_each_heads_target_is_measured_along_the_rollouts() -> None:
    # With Q exact, the mean over the roll-outs of (G - Q)^2 (the deviation target) and of
    # sum_t gamma^2t delta_t^2 (the paper's td target, its TD errors formed as training forms
    # them along each roll-out) both equal the exact variance of the return (Theorem 1: the
    # TD errors of an exact critic are uncorrelated). Their standard errors from the roll-outs
    # give z-scores as for the MC moments; the dve target (discount (gamma lambda)^2) is
    # below them. The summary says target / MC variance per head.
    agent = chain_agent()
    exact = evaluate(network_policy(agent), MODEL, GAMMA)
    heads = ExactQHeads(NumpyHeads(agent.net), exact.Q_sw)
    agent.acting_heads = lambda: heads  # type: ignore[method-assign]
    agent.variance_estimates = lambda obs: {  # type: ignore[method-assign]
        "deviation": exact.sigma_sw[obs.argmax(axis=1)],
        "td": exact.sigma_sw[obs.argmax(axis=1)],
        "dve": exact.sigma_sw[obs.argmax(axis=1)],
        "moment": exact.sigma_sw[obs.argmax(axis=1)],
    }
    m = measure(agent, states=12, rollouts=500, seed=3)
    targets = m.target_means(variance_lambda=1.0)
    s, w = states_and_options(m)
    want = exact.sigma_sw[s, w]
    deviation = (m.returns - m.q[:, None]) ** 2
    z = [
        (targets["deviation"] - want) / (deviation.std(axis=1, ddof=1) / np.sqrt(500)),
        (targets["td"] - want) / (m.td_sums.std(axis=1, ddof=1) / np.sqrt(500)),
    ]
    assert_unbiased(np.concatenate(z))
    assert (targets["dve"] < 0.9 * targets["td"]).all()  # lambda 0.95 discounts the tail
    assert np.allclose(targets["moment"], (m.returns**2).mean(axis=1) - m.q**2)
    assert np.isnan(m.target_means(variance_lambda=0.9)["deviation"]).all()
    mom = m.moments()
    summary = summarise(m.q, m.estimates, mom["mc_mean"], mom["mc_var"], None, 500, targets)
    td = summary["variance"]["td"]
    assert td["target_median_ratio"] == pytest.approx(np.median(targets["td"] / mom["mc_var"]))
    assert 0.85 < td["target_mean_ratio"] < 1.15
    assert "target_median_ratio" not in summary["variance"]["constant"]
    # Q off by c everywhere: each TD error before the roll-out's last step moves by -(1 -
    # gamma) c, the last (no next value) by -c, and the moves are uncorrelated with the exact
    # TD errors, so E[sum gamma^2t delta_t^2] = sigma + c^2 E[f(L)], f(L) = (1 - gamma)^2
    # sum_{t < L-1} gamma^2t + gamma^2(L-1), L the roll-out's length; (G - Q)^2 gains c^2.
    c = 20.0
    heads.q_sw = exact.Q_sw + c
    m = measure(agent, states=12, rollouts=500, seed=3)
    targets = m.target_means(variance_lambda=1.0)
    length = m.lengths.astype(np.float64)
    g2 = GAMMA**2
    f = (1 - GAMMA) ** 2 * (1 - g2 ** (length - 1)) / (1 - g2) + g2 ** (length - 1)
    s, w = states_and_options(m)
    want_td = exact.sigma_sw[s, w] + c**2 * f.mean(axis=1)
    z_td = (targets["td"] - want_td) / (m.td_sums.std(axis=1, ddof=1) / np.sqrt(500))
    assert np.abs(z_td).max() < 4.5 and float((z_td**2).mean()) < 2.0, z_td
    assert (np.abs(targets["td"] - exact.sigma_sw[s, w]) > 10).all()  # the shift is seen
    assert np.allclose(
        targets["deviation"], ((m.returns - exact.Q_sw[s, w][:, None] - c) ** 2).mean(1)
    )


def test_the_td_target_charges_the_switch_cost_as_the_return_does() -> None:
    # With a deliberation cost xi = 2 and Q the exact mean of the return that pays it
    # (``q_with_deliberation_cost``), the TD errors along the roll-outs (each switch charged to
    # the step that arrived there, as in the return) are uncorrelated with mean zero, so
    # E[sum gamma^2t delta_t^2] is the variance of that return: the MC variance of the same
    # roll-outs. A TD error that left the cost out would be biased at every switch.
    xi = 2.0
    agent = chain_agent(deliberation_cost=xi)
    policy = network_policy(agent)
    q_xi = q_with_deliberation_cost(policy, MODEL, xi)
    agent.acting_heads = lambda: ExactQHeads(NumpyHeads(agent.net), q_xi)  # type: ignore[method-assign]
    agent.variance_estimates = lambda obs: {"td": np.ones((len(obs), 2))}  # type: ignore[method-assign]
    m = measure(agent, states=20, rollouts=500, seed=4)
    td = m.target_means(variance_lambda=1.0)["td"]
    mom = m.moments()
    se = np.sqrt(m.td_sums.var(axis=1, ddof=1) / 500 + mom["se_var"] ** 2)
    z = (td - mom["mc_var"]) / se
    assert np.abs(z).max() < 4 and float((z**2).mean()) < 2.0, z
