"""Safe-PPOC against the exact evaluator: its critic targets, its trained critics and what psi
does to the learned policy, on small MDPs with noisy rewards and one-hot observations."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

import deep_envs  # noqa: F401  (registers the test environments)
from safeoc.deep.networks import NumpyHeads
from safeoc.deep.ppoc import PPOCConfig, SafePPOC, softmax
from safeoc.tabular.exact import ExactValues, OptionPolicy, evaluate, occupancy

GAMMA = 0.9


def chain_config(**kw: Any) -> PPOCConfig:
    base = dict(
        env="safeoc_test/NoisyChain-v0",
        n_options=2,
        psi=0.1,
        gamma=GAMMA,
        gae_lambda=0.95,
        normalize_obs=False,
        scale_rewards=False,
        compile=False,
    )
    return PPOCConfig(**{**base, **kw})


def network_policy(agent: SafePPOC) -> OptionPolicy:
    """pi, beta and mu of the network at every one-hot state."""
    h = NumpyHeads(agent.net)(np.eye(agent.net.critic[0].in_features))
    return OptionPolicy(pi=softmax(h["pi_out"]), beta=h["beta"], mu=softmax(h["option_logits"]))


@pytest.mark.parametrize("target", ["td", "deviation"])
def test_critic_targets_are_unbiased_at_the_exact_values(target: str) -> None:
    # Act with a fixed option policy and critics equal to its exact Q(s, w) and sigma(s, w):
    # the mean of the Q and sigma targets over the visits of each (s, w) must be the exact
    # value, within 4 standard errors (from 500 rollouts taken as batches) and 3% of the mean
    # |value|. The targets of the last row of every rollout, one-step bootstraps from the
    # arrival moments, are checked on their own as well (4 standard errors). The two options
    # act differently (mostly right, mostly random) and the reward noise is small, so the
    # spread of Q over the next option, which the variance on arrival must hold, is a large
    # part of sigma. Measured: at most 2.1 standard errors and 1.6%.
    agent = SafePPOC(
        chain_config(
            env="safeoc_test/QuietChain-v0",
            n_steps=8,
            num_envs=64,
            n_minibatches=4,
            variance_target=target,
        )
    )
    model = agent.envs.envs[0].unwrapped.model()
    S, W = model.n_states, 2
    pi = np.zeros((S, W, 2))
    pi[:, 0], pi[:, 1] = [0.95, 0.05], [0.1, 0.9]
    rng = np.random.default_rng(0)
    policy = OptionPolicy(
        pi=pi, beta=rng.uniform(0.3, 0.7, (S, W)), mu=softmax(0.5 * rng.normal(size=(S, W)))
    )
    exact = evaluate(policy, model, GAMMA)

    class ExactHeads:
        def __call__(self, obs: np.ndarray) -> dict[str, np.ndarray]:
            s = obs.argmax(axis=1)
            return {
                "q": exact.Q_sw[s],
                "sigma": exact.sigma_sw[s],
                "beta": policy.beta[s],
                "option_logits": np.log(policy.mu[s]),
                "pi_out": np.log(policy.pi[s]),
            }

    agent.acting_heads = ExactHeads  # type: ignore[method-assign]
    means: dict[tuple[str, bool], list[np.ndarray]] = {
        (k, last): [] for k in ("ret_q", "ret_sigma") for last in (False, True)
    }
    for _ in range(500):
        ro = agent.collect()
        extra = agent.advantages(ro)
        for last in (False, True):
            rows = slice(-1, None) if last else slice(None)
            s, w = ro.obs[rows].argmax(-1), ro.options[rows]
            count = np.zeros((S, W))
            np.add.at(count, (s, w), 1.0)
            for key in ("ret_q", "ret_sigma"):
                total = np.zeros((S, W))
                np.add.at(total, (s, w), extra[key][rows])
                mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
                means[key, last].append(mean)
    live = ~model.terminal
    for (key, last), batches in means.items():
        want = (exact.Q_sw if key == "ret_q" else exact.sigma_sw)[live]
        x = np.stack(batches)[:, live]
        mean = np.nanmean(x, axis=0)
        se = np.nanstd(x, axis=0, ddof=1) / np.sqrt((~np.isnan(x)).sum(axis=0))
        err = np.abs(mean - want)
        assert (err < 4 * se).all(), (key, last, err / se)
        if not last:
            assert (err < 0.03 * np.abs(want).mean()).all(), (key, err / np.abs(want).mean())


def train_critics_only(cfg: PPOCConfig) -> tuple[SafePPOC, OptionPolicy, ExactValues]:
    """Train with the policies fixed (random, well apart from uniform) and evaluate them."""
    agent = SafePPOC(cfg)
    net = agent.net
    g = torch.Generator().manual_seed(cfg.seed)
    actor = [net.pi_head, net.option_head, net.beta_head]
    with torch.no_grad():
        for lin in actor:
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g))
            lin.bias.copy_(torch.randn(lin.bias.shape, generator=g))
    for module in (*actor, net.actor):
        module.requires_grad_(False)
    net.log_std.requires_grad_(False)
    while agent.update < cfg.n_updates:
        agent.learn(agent.collect())
    policy = network_policy(agent)
    model = agent.envs.envs[0].unwrapped.model()
    return agent, policy, evaluate(policy, model, cfg.gamma)


@pytest.mark.parametrize("target", ["td", "deviation"])
def test_trained_critics_equal_the_exact_mean_and_variance(target: str) -> None:
    # 100k steps with the policies fixed: learned Q(s, w) and sigma(s, w) against the exact
    # values of that policy, errors averaged with the expected visits of (s, w) as weights.
    # sigma: within 10% of the exact sigma; Q: within 7% of the return's standard deviation
    # sqrt(sigma) (the scale of the noise Q is learned from; |Q| ~ 1 is smaller than that
    # std ~ 3, so a bound relative to |Q| would measure noise). The deviation run fits the same
    # target by every loss at once: its acting head by the squared error, and one side head
    # each by the gamma deviance and beta-NLL, on the same data (the side heads have trunks and
    # clip groups of their own). Measured on seeds 0-3: sigma
    # 1.1-5.1% (td), Q 2.5-4.6%; seed 0, deviation: 8.6% mse, 5.6% gamma, 5.6% beta-nll.
    cfg = chain_config(
        n_steps=64,
        num_envs=8,
        n_minibatches=4,
        n_epochs=4,
        total_steps=102_400,
        variance_target=target,
        side_variance_losses=target == "deviation",
    )
    cfg = PPOCConfig(**{**cfg.__dict__, "learning_rate": 3e-3, "option_ent_coef": 0.0})
    agent, policy, exact = train_critics_only(cfg)
    model = agent.envs.envs[0].unwrapped.model()
    h = NumpyHeads(agent.net)(np.eye(model.n_states))
    with torch.no_grad():
        side = agent.net.side_sigma(torch.eye(model.n_states)).double().numpy()  # (S, K, W)
    live = ~model.terminal
    visits = occupancy(policy, model, 1.0)[live]
    weighted = lambda x: float((visits * x).sum() / visits.sum())  # noqa: E731
    sigma = exact.sigma_sw[live]
    heads = {cfg.variance_head: h["sigma"][live]}
    heads |= {name: side[live][:, k] for k, name in enumerate(cfg.side_targets)}
    assert set(heads) == (
        {"td"} if target == "td" else {"deviation", "deviation:gamma", "deviation:beta-nll"}
    )
    for name, fitted in heads.items():
        assert weighted(np.abs(fitted - sigma)) < 0.10 * weighted(sigma), name
    assert weighted(np.abs(h["q"][live] - exact.Q_sw[live])) < 0.07 * weighted(np.sqrt(sigma))
    # The policies were held: the options differ, so the test is not about one option.
    assert np.abs(policy.beta[live][:, 0] - policy.beta[live][:, 1]).max() > 0.3


def final_moments(psi: float, seed: int) -> tuple[float, float]:
    """Exact mean and variance of the return from the start state after training."""
    cfg = PPOCConfig(
        env="safeoc_test/SafeOrNoisy-v0",
        n_options=2,
        psi=psi,
        n_steps=256,
        num_envs=4,
        n_minibatches=8,
        n_epochs=4,
        learning_rate=1e-3,
        normalize_obs=False,
        scale_rewards=False,
        total_steps=12_288,
        seed=seed,
    )
    agent = SafePPOC(cfg)
    while agent.update < cfg.n_updates:
        agent.learn(agent.collect())
    model = agent.envs.envs[0].unwrapped.model()
    exact = evaluate(network_policy(agent), model, cfg.gamma)
    return float(exact.start_mean[0]), float(exact.start_var[0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_psi_turns_the_agent_from_the_noisy_path_to_the_safe_one(seed: int) -> None:
    # Safe path: return 0.99 with no variance; noisy path: mean 1.5 * 0.99, variance
    # 9 * 0.99^2 = 8.8. PPOC should take the noisy path (mean > 1.4, variance > 7); with
    # psi = 0.2 the noisy path is worth 1.485 - 0.2 * 8.8 < 0.99, so Safe-PPOC should take the
    # safe one (variance < 1.5, mean < 1.1). Measured: PPOC 1.48 / 8.7, Safe-PPOC 1.00 / 0.1-0.3.
    mean, var = final_moments(0.0, seed)
    assert mean > 1.4 and var > 7.0
    mean, var = final_moments(0.2, seed)
    assert mean < 1.1 and var < 1.5
