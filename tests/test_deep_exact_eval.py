"""`safeoc evaluate RUN --exact` for deep runs: the network tabulated on an exact model, its
policy's mean and variance of return against Monte Carlo roll-outs of the agent, and its
critics' errors against a case computed by hand."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import deep_envs
from safeoc.cli import main
from safeoc.deep.envs import make_env
from safeoc.deep.evaluate import choose
from safeoc.deep.networks import NumpyHeads
from safeoc.deep.ppoc import PPOCConfig, SafePPOC
from safeoc.experiments.evaluation import exact_agent, relative_error, start_moments, state_inputs
from safeoc.tabular.exact import evaluate

GAMMA = 0.9


def random_policy_agent(seed: int = 0, beta_seed: int | None = None, **kw: object) -> SafePPOC:
    """An untrained agent whose actor heads are drawn far from uniform, rewards scaled by a
    frozen return std of sqrt(3); ``beta_seed``: the termination head drawn again from a
    generator of its own."""
    cfg = PPOCConfig(
        env="safeoc_test/NoisyChain-v0",
        n_options=2,
        psi=0.1,
        gamma=GAMMA,
        num_envs=1,
        n_steps=8,
        n_minibatches=1,
        total_steps=8,
        compile=False,
        seed=seed,
        **kw,  # type: ignore[arg-type]
    )
    agent = SafePPOC(cfg)
    g = torch.Generator().manual_seed(seed)
    heads = ((agent.net.pi_head, 3.0), (agent.net.option_head, 1.0), (agent.net.beta_head, 1.0))
    with torch.no_grad():
        for lin, scale in heads:
            lin.weight.copy_(scale * torch.randn(lin.weight.shape, generator=g))
            lin.bias.zero_()
    if beta_seed is not None:
        g = torch.Generator().manual_seed(beta_seed)
        with torch.no_grad():
            weight = agent.net.beta_head.weight
            weight.copy_(torch.randn(weight.shape, generator=g))
    agent.ret_rms.moments[1] = 3.0  # the variance row
    return agent


def discounted_returns(
    agent: SafePPOC, episodes: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Monte Carlo: the agent acts in its own environment (``deep.evaluate.choose``, stochastic),
    options drawn at the start and after each termination, as in training. Returns each
    episode's discounted return, its start state and its length."""
    env = make_env(agent.cfg.env, agent.cfg.env_kwargs)
    heads, rng = NumpyHeads(agent.net), np.random.default_rng(seed)
    returns, starts = np.empty(episodes), np.empty(episodes, dtype=int)
    lengths = np.zeros(episodes)
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        starts[k] = int(np.argmax(obs))
        option, ret, discount, done = None, 0.0, 1.0, False
        while not done:
            action, option = choose(agent, heads, obs, option, False, rng, env.action_space)
            obs, reward, term, trunc, _ = env.step(action)
            ret += discount * reward
            discount *= GAMMA
            lengths[k] += 1
            done = term or trunc
        returns[k] = ret
    return returns, starts, lengths


def test_the_exact_mean_and_variance_of_the_networks_policy_match_its_roll_outs() -> None:
    # 9,000 episodes of the agent itself, about 3,000 from each of the three start states. Per
    # start state, the exact mean against the Monte Carlo one: the sum of the three squared
    # z-scores must stay below 16.27 (chi-square, 3 degrees of freedom, p = 0.001); from the
    # start distribution, mean and variance within 4 standard errors (the variance's from the
    # fourth central moment), and so the expected steps per episode. Seed 8's options differ
    # (its termination head drawn again: beta (0.12, 1.00) and (0.08, 0.97) in states 1 and 2)
    # and its mu is far from 0 and 1, so that with beta as 1 - beta, mu at temperature 2, mu's
    # or beta's options swapped, or the policy tabulated one state off, the sum is 3,688, 53,
    # 1,282, 3,328 and 730 (by the exact evaluator; each fails it). (The law of total variance
    # is checked by hand below.)
    agent = random_policy_agent(seed=8, beta_seed=108)
    summary, arrays = exact_agent(agent)
    g, starts, lengths = discounted_returns(agent, 9000, seed=1)
    chi2 = 0.0
    for s in range(3):
        x = g[starts == s]
        assert len(x) > 2500
        chi2 += ((x.mean() - arrays["start_mean"][s]) / (x.std(ddof=1) / np.sqrt(len(x)))) ** 2
    assert chi2 < 16.27
    n = len(g)
    se_mean = g.std(ddof=1) / np.sqrt(n)
    se_var = np.sqrt((np.mean((g - g.mean()) ** 4) - g.var() ** 2) / n)
    assert abs(summary["mean_return"] - g.mean()) < 4 * se_mean
    assert abs(summary["variance_of_return"] - g.var(ddof=1)) < 4 * se_var
    # The undiscounted occupancy: the expected length of an episode.
    se_length = lengths.std(ddof=1) / np.sqrt(n)
    assert abs(summary["steps_per_episode"] - lengths.mean()) < 4 * se_length


def test_start_moments_by_the_law_of_total_variance() -> None:
    model = deep_envs.noisy_chain_model()  # start uniform over states 0, 1, 2
    mean, var = np.array([1.0, 2.0, 6.0, 0.0, 0.0]), np.array([1.0, 1.0, 4.0, 0.0, 0.0])
    m, v = start_moments(model, mean, var)
    assert m == pytest.approx(3.0) and v == pytest.approx(2.0 + (4 + 1 + 9) / 3)


def test_the_critics_errors_are_in_the_critics_units_and_weighted_by_visits() -> None:
    # Constant critics: q(s, w) = b_w and sigma(s, w) = k, by zero weights and set biases. The
    # error of each, by a plain loop over the live (s, w), against the exact values divided by
    # the reward scale c = sqrt(3) (Q) and c^2 (sigma), with the policy's discounted visits
    # from the start distribution as weights.
    agent = random_policy_agent(seed=2)
    b, k = np.array([0.4, -0.7]), 1.5
    with torch.no_grad():
        agent.net.q_head.weight.zero_()
        agent.net.q_head.bias.copy_(torch.tensor(b))
        agent.net.sigma_head.weight.zero_()
        agent.net.sigma_head.bias.fill_(float(np.log(np.expm1(k))))  # softplus^-1(k)
    summary, arrays = exact_agent(agent)
    model = deep_envs.noisy_chain_model()
    from safeoc.tabular.exact import OptionPolicy

    policy = OptionPolicy(pi=arrays["pi"], beta=arrays["beta"], mu=arrays["mu"])
    exact = evaluate(policy, model, GAMMA)
    # rho by summing gamma^t Pr(S_t, W_t) forward (the chain ends at state 4).
    p = model.start[:, None] * policy.mu
    O = policy.option_transition()
    rho = np.zeros_like(p)
    for t in range(400):
        rho += GAMMA**t * p
        p_next = np.zeros_like(p)
        for s in range(4):
            for w in range(2):
                for a in range(2):
                    for s2 in range(4):  # state 4 ends the episode
                        p_next[s2] += p[s, w] * policy.pi[s, w, a] * model.P[s, a, s2] * O[s2, w]
        p = p_next
    c = np.sqrt(3.0 + 1e-8)
    num_q = den_q = num_s = den_s = 0.0
    for s in range(4):
        for w in range(2):
            num_q += rho[s, w] * abs(b[w] - exact.Q_sw[s, w] / c)
            den_q += rho[s, w] * abs(exact.Q_sw[s, w] / c)
            num_s += rho[s, w] * abs(k - exact.sigma_sw[s, w] / c**2)
            den_s += rho[s, w] * exact.sigma_sw[s, w] / c**2
    errors = summary["critic_relative_error"]
    assert summary["reward_scale"] == pytest.approx(c)
    assert errors["q"] == pytest.approx(num_q / den_q, rel=1e-6)
    assert errors["deviation"] == pytest.approx(num_s / den_s, rel=1e-6)
    assert np.allclose(arrays["visits"][:4], rho[:4], rtol=1e-6)


def test_relative_error_by_hand() -> None:
    w = np.array([1.0, 3.0])
    assert relative_error(np.array([1.1, 1.8]), np.array([1.0, 2.0]), w) == pytest.approx(
        (0.1 + 0.6) / (1 + 6)
    )


def test_the_four_rooms_network_sees_at_each_state_what_it_is_tabulated_with() -> None:
    # The one-hot code FlattenObservation gives the four rooms' Discrete observation of each
    # free cell, read by the network in training, is the row the tabulation uses for the state
    # the environment is in.
    raw = gym.make("safeoc/FrozenFourRooms-v0")
    model = raw.unwrapped.model()
    inputs = state_inputs(raw, model)
    env = make_env("safeoc/FrozenFourRooms-v0", {})
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    seen = set()
    for _ in range(300):
        state = env.unwrapped.state
        assert np.array_equal(obs, inputs[state])
        seen.add(state)
        obs, _, term, trunc, _ = env.step(int(rng.integers(4)))
        if term or trunc:
            obs, _ = env.reset()
    assert len(seen) > 20 and inputs.shape == (104, 104)


def test_evaluate_exact_on_a_deep_four_rooms_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    args = ["train", "deep", "--env", "safeoc/FrozenFourRooms-v0", "--options", "2"]
    args += ["--steps", "512", "--num-envs", "2", "--n-steps", "256", "--no-compile"]
    args += ["--no-tensorboard", "--no-progress", "--out", str(run)]
    assert main(args) == 0
    assert main(["evaluate", str(run), "--exact"]) == 0
    out = capsys.readouterr().out
    assert "variance of return" in out and "relative error" in out
    summary = json.loads((run / "eval_exact" / "exact.json").read_text())
    assert summary["global_step"] == 512 and summary["variance_of_return"] > 0
    with np.load(run / "eval_exact" / "exact.npz", allow_pickle=False) as arrays:
        assert arrays["start_var"].shape == (104,) and arrays["critic_q"].shape == (104, 2)
        assert arrays["start_var"][62] == 0.0  # the goal
    assert (run / "eval_exact" / "variance_map.png").is_file()
    # `--from-tables` reads no checkpoint: the tables the first evaluation saved give the same
    # summary and arrays again, bit for bit.
    with np.load(run / "eval_exact" / "exact.npz", allow_pickle=False) as a:
        saved = {k: a[k] for k in a.files}
    for checkpoint in run.rglob("*.pt"):
        checkpoint.unlink()
    assert main(["evaluate", str(run), "--exact", "--from-tables"]) == 0
    assert json.loads((run / "eval_exact" / "exact.json").read_text()) == summary
    with np.load(run / "eval_exact" / "exact.npz", allow_pickle=False) as a:
        assert sorted(a.files) == sorted(saved)
        for k in a.files:
            np.testing.assert_array_equal(a[k], saved[k])
    capsys.readouterr()
    assert main(["evaluate", str(run), "--from-tables"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--from-tables goes with --exact" in err[0]


def test_evaluate_exact_refuses_a_deep_run_without_a_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    args = ["train", "deep", "--env", "CartPole-v1", "--steps", "64", "--num-envs", "1"]
    args += ["--n-steps", "64", "--no-compile", "--no-tensorboard", "--no-progress"]
    assert main([*args, "--out", str(run)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(run), "--exact"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no exact model" in err[0]
    assert not (run / "eval_exact").exists()


def evaluated_four_rooms_run(
    tmp_path: Path, start: list[int], time_limit: int, episodes: int
) -> tuple[Path, dict, dict]:
    """A barely trained two-option agent on the four rooms started at cell ``start`` with a
    time limit, its exact evaluation and ``episodes`` stochastic episodes of `safeoc evaluate`:
    (the run, exact.json, the stochastic part of evaluation.json)."""
    run = tmp_path / "run"
    kwargs = json.dumps({"start_cells": [start], "max_episode_steps": time_limit})
    args = ["train", "deep", "--env", "safeoc/FrozenFourRooms-v0", "--env-kwargs", kwargs]
    args += ["--options", "2", "--steps", "512", "--num-envs", "2", "--n-steps", "256"]
    args += ["--no-compile", "--no-tensorboard", "--no-progress", "--out", str(run)]
    assert main(args) == 0
    assert main(["evaluate", str(run), "--exact"]) == 0
    assert main(["evaluate", str(run), "--episodes", str(episodes)]) == 0
    exact = json.loads((run / "eval_exact" / "exact.json").read_text())
    mc = json.loads((run / "eval" / "evaluation.json").read_text())["stochastic"]
    return run, exact, mc


def test_the_monte_carlo_evaluation_agrees_with_the_exact_one_on_the_four_rooms(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A barely trained agent started north of the goal, with no time limit to speak of (5,000
    # steps: gamma^5000 ~ 1e-22): the discounted return's mean and the steps in the frozen
    # patch of 300 stochastic episodes of `safeoc evaluate` within 4 standard errors of the
    # exact evaluation's; the variance within 4 of its (from the fourth central moment).
    _, exact, mc = evaluated_four_rooms_run(tmp_path, [6, 9], 5000, 300)
    capsys.readouterr()
    g, frozen = np.array(mc["discounted_returns"]), np.array(mc["frozen_steps"])
    n = len(g)
    assert abs(g.mean() - exact["mean_return"]) < 4 * g.std(ddof=1) / np.sqrt(n)
    se_var = np.sqrt((np.mean((g - g.mean()) ** 4) - g.var() ** 2) / n)
    assert abs(g.var(ddof=1) - exact["variance_of_return"]) < 4 * se_var
    assert abs(frozen.mean() - exact["frozen_steps_per_episode"]) < 4 * frozen.std(
        ddof=1
    ) / np.sqrt(n)
    assert frozen.mean() > 0.5  # the patch is visited, so the count is tested


def test_the_frozen_steps_and_the_length_count_as_the_episodes_do_within_a_time_limit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A barely trained agent started in a frozen cell (2, 4) with a time limit of 5 steps that
    # cuts its episodes: the exact arrivals in the frozen patch (the steps that pay its random
    # reward; the start is not one) and the expected length, both within the limit, against
    # 2,000 stochastic episodes of `safeoc evaluate`, within 4 standard errors (about 0.1
    # step). Counted uncut, or with the start as a visit (1 - Pr(S_5 frozen) more, about 0.5),
    # the exact numbers miss.
    run, exact, mc = evaluated_four_rooms_run(tmp_path, [2, 4], 5, 2000)
    capsys.readouterr()
    frozen = np.array(mc["frozen_steps"])
    from safeoc.deep.evaluate import load_agent

    _, _, lengths = discounted_returns(load_agent(run), 2000, seed=5)
    assert exact["time_limit"] == 5 and (lengths == 5).mean() > 0.5  # the limit binds
    se_frozen = frozen.std(ddof=1) / len(frozen) ** 0.5
    assert abs(frozen.mean() - exact["frozen_steps_per_episode"]) < 4 * se_frozen
    se_length = lengths.std(ddof=1) / len(lengths) ** 0.5
    assert abs(lengths.mean() - exact["steps_per_episode"]) < 4 * se_length + 1e-9


def test_a_moment_side_head_is_tabulated_as_its_variance() -> None:
    # A side head of the "moment" target learns E[G^2 | s, w]; its variance is that minus
    # q^2 (at least 0), as the agent itself reads it, not the raw output.
    from safeoc.experiments.evaluation import network_tables

    agent = random_policy_agent(seed=3, side_variance_heads=True)
    assert "moment" in agent.cfg.side_targets
    tables = network_tables(agent)
    raw = gym.make("safeoc_test/NoisyChain-v0")
    obs = agent.normalise(state_inputs(raw, deep_envs.noisy_chain_model()), update=False)
    with torch.no_grad():
        side = agent.net.side_sigma(torch.as_tensor(obs, dtype=torch.float32)).double().numpy()
    k = agent.cfg.side_targets.index("moment")
    q = NumpyHeads(agent.net)(obs)["q"]
    np.testing.assert_allclose(tables.critics["moment"], np.maximum(side[:, k] - q**2, 0.0))
