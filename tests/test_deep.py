"""Safe-PPOC: networks, returns, losses against PPOC and PPO, learning, checkpoints."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import pytest
import torch

from safeoc.checkpoint import CheckpointError
from safeoc.cli import main
from safeoc.deep.acting import act_compiled, act_reference
from safeoc.deep.envs import EnvBatch, SubprocessEnvBatch, make_env, step_and_reset
from safeoc.deep.fused import AdamState, FusedAdamUpdate
from safeoc.deep.networks import NumpyHeads, OptionCriticNet
from safeoc.deep.ppoc import (
    TERM_NAMES,
    Minibatch,
    PPOCConfig,
    Rollout,
    SafePPOC,
    choice_normalised,
    clipped_loss,
    normalised,
    surrogate,
    weighted_surrogate,
)
from safeoc.deep.running import RunningMeanStd, scale_rewards, standardise
from safeoc.deep.training import load_checkpoint, train_deep
from safeoc.returns import gae, td_errors, variance_rewards
from safeoc.runs import CHECKPOINT_FILES

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT_FILE = CHECKPOINT_FILES["deep"]

TINY_DEEP_RUN = [
    "train",
    "deep",
    "--env",
    "CartPole-v1",
    "--steps",
    "256",
    "--n-steps",
    "128",
    "--minibatches",
    "4",
]
SMALL = dict(n_steps=64, num_envs=2, n_minibatches=4, n_epochs=2, compile=False)


def test_network_shapes_and_finite_gradients() -> None:
    net = OptionCriticNet(obs_dim=5, n_options=3, action_dim=2, discrete=False)
    obs = torch.randn(7, 5)
    h = net.heads(obs)
    assert h["q"].shape == h["sigma"].shape == h["beta"].shape == (7, 3)
    assert h["option_logits"].shape == (7, 3) and h["pi_out"].shape == (7, 3, 2)
    assert (h["sigma"] >= 0).all() and ((h["beta"] > 0) & (h["beta"] < 1)).all()
    option = torch.tensor([0, 1, 2, 0, 1, 2, 0])
    dist = reference_policy(net, h["pi_out"], option)
    loss = (
        dist.log_prob(torch.randn(7, 2)).sum()
        + h["q"].sum()
        + h["sigma"].sum()
        + net.beta(obs).sum()
    )
    loss.backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    # The termination heads do not move the critic trunk.
    net.zero_grad()
    net.beta(obs).sum().backward()
    assert all(p.grad is None or (p.grad == 0).all() for p in net.critic.parameters())


def test_gae_by_hand() -> None:
    delta = np.array([[1.0], [2.0], [3.0]])
    disc = np.full((3, 1), 0.9)
    no_cut = np.zeros((3, 1))
    a = gae(delta, disc, 0.5, no_cut)[:, 0]
    np.testing.assert_allclose(a, [1 + 0.45 * (2 + 0.45 * 3), 2 + 0.45 * 3, 3])
    cut = np.array([[0.0], [1.0], [0.0]])
    np.testing.assert_allclose(gae(delta, disc, 0.5, cut)[:, 0], [1 + 0.45 * 2, 2, 3])
    # The variance GAE: delta^2 as reward with discount gamma^2.
    r2 = variance_rewards(np.array([[2.0], [-1.0]]))
    d2 = td_errors(r2, np.full((2, 1), 0.81), np.array([[0.5], [0.2]]), np.array([[0.2], [0.0]]))
    np.testing.assert_allclose(d2[:, 0], [4 + 0.81 * 0.2 - 0.5, 1 - 0.2])


def naive_gae(delta: np.ndarray, disc: np.ndarray, lam: float, cut: np.ndarray) -> np.ndarray:
    out = np.zeros_like(delta)
    T, N = delta.shape
    for n in range(N):
        for t in range(T):
            total, weight = 0.0, 1.0
            for k in range(t, T):
                total += weight * delta[k, n]
                if cut[k, n]:
                    break
                weight *= disc[k, n] * lam
            out[t, n] = total
    return out


def test_gae_matches_a_naive_loop() -> None:
    rng = np.random.default_rng(0)
    delta = rng.normal(size=(50, 3))
    term = rng.random((50, 3)) < 0.05
    cut = term | (rng.random((50, 3)) < 0.05)
    for gamma in (0.99, 0.99**2):
        disc = gamma * (1.0 - term)
        np.testing.assert_allclose(
            gae(delta, disc, 0.95, cut.astype(float)), naive_gae(delta, disc, 0.95, cut), rtol=1e-12
        )


def rollout_and_batch(cfg: PPOCConfig) -> tuple[SafePPOC, Minibatch, Rollout]:
    agent = SafePPOC(cfg)
    ro = agent.collect()
    batch = agent.batch(ro, agent.advantages(ro))
    return agent, batch, ro


def reference_policy(
    net: OptionCriticNet, pi_out: torch.Tensor, options: torch.Tensor
) -> torch.distributions.Distribution:
    """pi(. | s, w) of each row by torch.distributions, the reference for the loss's own
    log-probabilities and entropies: Categorical over the logits, or a Normal per action
    dimension (summed by ``Independent``) with the option's log-std."""
    head = pi_out[torch.arange(pi_out.shape[0]), options]
    if net.discrete:
        return torch.distributions.Categorical(logits=head)
    normal = torch.distributions.Normal(head, net.log_std[options].exp())
    return torch.distributions.Independent(normal, 1)


def ppo_loss(logp: torch.Tensor, old: torch.Tensor, adv: torch.Tensor) -> torch.Tensor:
    """PPO's clipped surrogate, written out (clip 0.2)."""
    ratio = (logp - old).exp()
    return -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv)


def test_psi_zero_is_ppoc() -> None:
    cfg = PPOCConfig(env="Pendulum-v1", psi=0.0, n_options=2, deliberation_cost=0.02, **SMALL)
    agent, data, ro = rollout_and_batch(cfg)
    # The advantages do not depend on sigma when psi = 0 ...
    extra = agent.advantages(ro)
    rng = np.random.default_rng(0)
    for name in ("sigma", "sigma_v", "sigma_u_next"):
        getattr(ro, name)[:] = rng.uniform(0, 50, getattr(ro, name).shape)
    again = agent.advantages(ro)
    for key in ("adv", "adv_option", "ret_q"):
        np.testing.assert_allclose(again[key], extra[key], rtol=0, atol=0)
    # ... the termination advantage is PPOC's [Q - V](s', w) + xi, recomputed here in torch ...
    T, n = ro.options.shape
    net = agent.net
    with torch.no_grad():
        hn = net.heads(torch.as_tensor(ro.next_obs.reshape(T * n, -1), dtype=torch.float32))
    w = torch.as_tensor(ro.options.reshape(-1))
    q_w = hn["q"][torch.arange(T * n), w]
    v = (torch.softmax(hn["option_logits"], -1) * hn["q"]).sum(-1)
    np.testing.assert_allclose(
        ro.term_adv.reshape(-1), (q_w - v + 0.02).numpy(), rtol=1e-4, atol=1e-5
    )
    # ... and over one epoch's minibatches the loss is a PPOC loss without any variance part.
    M = cfg.n_minibatches
    parts = torch.randperm(cfg.batch_size, generator=torch.Generator().manual_seed(1)).chunk(M)
    ours = sum(agent.losses(data.rows(i))["total"] for i in parts)
    h = net.heads(data.obs)
    dist = reference_policy(net, h["pi_out"], data.options)
    logp = dist.log_prob(data.actions)
    rows = torch.arange(cfg.batch_size)
    ppoc = torch.zeros(())
    for i in parts:
        adv = data.adv[i]
        pg = ppo_loss(logp[i], data.logp_a[i], (adv - adv.mean()) / (adv.std() + 1e-8)).mean()
        value = 0.5 * ((h["q"][rows[i], data.options[i]] - data.ret_q[i]) ** 2).mean()
        mu = torch.distributions.Categorical(logits=h["option_logits"][i])
        ppoc = ppoc + pg + 0.5 * value - 0.01 * mu.entropy().mean()
    chosen = torch.as_tensor(ro.chosen.reshape(-1) > 0)
    adv_w = torch.as_tensor(extra["adv_option"].reshape(-1), dtype=torch.float32)[chosen]
    adv_w = (adv_w - adv_w.mean()) / (adv_w.std() + 1e-8)
    logp_w = torch.log_softmax(h["option_logits"], -1)[chosen].gather(
        1, data.options[chosen][:, None]
    )[:, 0]
    ppoc = ppoc + M * ppo_loss(logp_w, data.logp_w[chosen], adv_w).mean()
    live = torch.as_tensor(ro.terminated.reshape(-1) == 0)
    beta = net.beta(data.next_obs)[rows, data.options]
    ppoc = ppoc + M * (beta * data.term_adv)[live].mean()
    torch.testing.assert_close(ours, ppoc, rtol=1e-5, atol=1e-5)
    # The same gradients (the option loss is zero in value at the old policy: only its
    # gradient tells a sign or a weight apart).
    grads = []
    for loss in (ours, ppoc):
        net.zero_grad()
        loss.backward(retain_graph=True)
        grads.append([p.grad.clone() for p in net.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 10
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_psi_zero_updates_do_not_depend_on_the_variance_critic() -> None:
    # Two agents that differ only in their variance critic: with psi = 0 every other parameter
    # must move identically, gradient clipping included (a small norm makes it clip always).
    cfg = PPOCConfig(env="Pendulum-v1", psi=0.0, max_grad_norm=0.05, **SMALL)
    a, b = SafePPOC(cfg), SafePPOC(cfg)
    variance = {id(p) for p in b.net.variance_parameters()}
    with torch.no_grad():
        for p in b.net.variance_parameters():
            p.mul_(3.0).add_(0.1)
    a.learn(a.collect())
    b.learn(b.collect())
    moved = 0
    for (name, pa), pb in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        if id(pb) not in variance:
            torch.testing.assert_close(pa, pb, rtol=0, atol=0, msg=name)
            moved += 1
    assert moved > 10


@pytest.mark.parametrize("env", ["Pendulum-v1", "CartPole-v1"])
def test_one_option_is_ppo(env: str) -> None:
    cfg = PPOCConfig(env=env, psi=0.0, n_options=1, ent_coef=0.01, deliberation_cost=0.3, **SMALL)
    agent, mb, ro = rollout_and_batch(cfg)
    assert mb.option_weight.sum() == cfg.n_minibatches  # the option is chosen at starts only
    assert ro.chosen.sum() == cfg.num_envs + ro.cut[:-1].sum()
    # Nothing terminates, so no deliberation cost: the arrival values are the option's own.
    inside = ro.cut[:-1] == 0
    np.testing.assert_allclose(ro.u_next[:-1][inside], ro.q[1:][inside], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(
        ro.sigma_u_next[:-1][inside], ro.sigma[1:][inside], rtol=1e-9, atol=1e-9
    )
    net = agent.net
    net.zero_grad()
    terms = agent.losses(mb)
    assert float(terms["option_policy"]) == 0.0 and float(terms["termination"]) == 0.0
    terms["total"].backward()
    ours = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in net.parameters()]
    net.zero_grad()
    h = net.heads(mb.obs)
    dist = reference_policy(net, h["pi_out"], mb.options)
    adv = (mb.adv - mb.adv.mean()) / (mb.adv.std() + 1e-8)
    entropy = dist.entropy().mean()
    ppo = (
        ppo_loss(dist.log_prob(mb.actions), mb.logp_a, adv).mean()
        + 0.5 * 0.5 * ((h["q"][:, 0] - mb.ret_q) ** 2).mean()
        - 0.01 * entropy
    )
    ppo.backward()
    for a, p in zip(ours, net.parameters(), strict=True):
        b = p.grad if p.grad is not None else torch.zeros_like(p)
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(terms["entropy"], entropy)


@pytest.mark.parametrize("env", ["Hopper-v5", "CartPole-v1"])  # 3-D Box and Discrete actions
def test_loss_terms_by_hand(env: str) -> None:
    # Every logged term against its formula, with the old log-probabilities moved by known
    # amounts so that the ratios, the KL estimate and the clipping are not trivial.
    cfg = PPOCConfig(env=env, psi=0.1, n_options=2, **SMALL)
    agent = SafePPOC(cfg)
    with torch.no_grad():
        agent.net.log_std.fill_(0.3)
    ro = agent.collect()
    data = agent.batch(ro, agent.advantages(ro))
    net = agent.net
    h = net.heads(data.obs)
    dist = reference_policy(net, h["pi_out"], data.options)
    logp = dist.log_prob(data.actions).detach()
    # Before any update the loss's log-probabilities are the acting ones.
    unchanged = agent.losses(data)
    assert float(unchanged["approx_kl"]) == pytest.approx(0.0, abs=1e-6)
    assert float(unchanged["clip_fraction"]) == 0.0
    shift = torch.linspace(-0.3, 0.6, cfg.batch_size)
    mb = data._replace(logp_a=logp - shift)
    terms = agent.losses(mb)
    ratio = shift.exp()
    assert float(terms["approx_kl"]) == pytest.approx(float(((ratio - 1) - shift).mean()), 1e-5)
    clipped = float(((ratio - 1).abs() > 0.2).float().mean())
    assert float(terms["clip_fraction"]) == pytest.approx(clipped) and 0 < clipped < 1
    rows = torch.arange(cfg.batch_size)
    q = h["q"][rows, data.options]
    sigma = h["sigma"][rows, data.options]
    value = 0.5 * ((q - data.ret_q) ** 2).mean()
    variance = 0.5 * ((sigma - data.ret_sigma) ** 2).mean()
    torch.testing.assert_close(terms["value"], value)
    torch.testing.assert_close(terms["variance_raw"], variance)
    torch.testing.assert_close(terms["variance"], cfg.sigma_coef * variance)
    torch.testing.assert_close(terms["entropy"], dist.entropy().mean())
    mu = torch.distributions.Categorical(logits=h["option_logits"])
    torch.testing.assert_close(terms["option_entropy"], mu.entropy().mean())
    adv = (data.adv - data.adv.mean()) / (data.adv.std() + 1e-8)
    surrogate = -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
    torch.testing.assert_close(terms["policy"], surrogate)
    # The variance loss moves the variance critic only, scaled by sigma_coef.
    net.zero_grad()
    terms["variance"].backward()
    variance_ids = {id(p) for p in net.variance_parameters()}
    for p in net.parameters():
        if id(p) not in variance_ids:
            assert p.grad is None or (p.grad == 0).all()
    grad = net.sigma_head.weight.grad.clone()
    net.zero_grad()
    (cfg.sigma_coef * variance).backward()
    torch.testing.assert_close(grad, net.sigma_head.weight.grad)


def test_clipped_loss_and_normalisation_by_hand() -> None:
    log_ratio = torch.log(torch.tensor([0.5, 0.5, 0.9, 1.0, 1.1, 1.5, 1.5]))
    adv = torch.tensor([1.0, -1.0, 1.0, -2.0, -1.0, 1.0, -1.0])
    # -min(rho A, clip(rho) A): rho 0.5, A 1 -> -0.5; rho 0.5, A -1 -> 0.8 (clipped below);
    # rho 1.5, A 1 -> -1.2 (clipped above); rho 1.5, A -1 -> 1.5
    want = torch.tensor([-0.5, 0.8, -0.9, 2.0, 1.1, -1.2, 1.5])
    torch.testing.assert_close(clipped_loss(log_ratio, adv, 0.2), want)
    torch.testing.assert_close(surrogate(log_ratio, adv, 0.2), want.mean())
    weight = torch.tensor([0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 0.0])
    torch.testing.assert_close(
        weighted_surrogate(log_ratio, adv, 0.2, weight), torch.tensor(-0.9 * 2 - 1.2)
    )
    x = torch.tensor([1.0, 3.0])  # mean 2, sample std sqrt(2)
    torch.testing.assert_close(normalised(x, True), torch.tensor([-1.0, 1.0]) / (2**0.5 + 1e-8))
    torch.testing.assert_close(normalised(x, False), x)
    torch.testing.assert_close(normalised(torch.tensor([4.0]), True), torch.tensor([4.0]))
    # The option advantage over the rollout's choice rows, all rows when fewer than two.
    a = np.array([1.0, 2.0, 4.0, 8.0])
    two = np.array([0.0, 1.0, 1.0, 0.0])  # rows 2 and 4: mean 3, sample std sqrt(2)
    np.testing.assert_allclose(
        choice_normalised(a, two, True), [0.0, -1 / (2**0.5 + 1e-8), 1 / (2**0.5 + 1e-8), 0.0]
    )
    one = np.array([0.0, 0.0, 1.0, 0.0])  # all rows: mean 3.75, sample std
    std = np.std(a, ddof=1)
    np.testing.assert_allclose(choice_normalised(a, one, True), [0, 0, 0.25 / (std + 1e-8), 0])
    np.testing.assert_allclose(choice_normalised(a, two, False), [0.0, 2.0, 4.0, 0.0])


def test_rollout_weights_with_one_choice_row() -> None:
    # A rollout with a single choice row and a single live row: each weight is n_minibatches.
    cfg = PPOCConfig(env="Pendulum-v1", n_steps=4, num_envs=1, n_minibatches=2, n_options=2)
    agent = SafePPOC(cfg)
    ro = agent.collect()
    ro.chosen[:] = [[1.0], [0.0], [0.0], [0.0]]
    ro.terminated[:] = [[1.0], [1.0], [0.0], [1.0]]
    data = agent.batch(ro, agent.advantages(ro))
    np.testing.assert_allclose(data.option_weight.numpy(), [2.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(data.term_weight.numpy(), [0.0, 0.0, 2.0, 0.0])


def test_gae_refuses_arrays_of_different_shapes() -> None:
    ok = np.zeros((3, 2))
    for bad in ((np.zeros((3, 1)), ok), (ok, np.zeros((3, 1)))):
        with pytest.raises(ValueError, match=r"shapes differ: \(3, 2\)"):
            gae(ok, bad[0], 0.9, bad[1])


def test_option_policy_does_not_move_the_actor_trunk() -> None:
    net = OptionCriticNet(obs_dim=4, n_options=2, action_dim=1, discrete=False)
    h = net.heads(torch.randn(6, 4))
    torch.distributions.Categorical(logits=h["option_logits"]).entropy().sum().backward()
    assert all(p.grad is None for p in net.actor.parameters())
    assert net.option_head.weight.grad is not None


def test_cartpole_learns() -> None:
    # A uniform random policy lasts about 22 steps on CartPole; 40,960 steps of PPOC must bring
    # the mean of the last 20 episodes above 195 (the classic "solved" level). Measured: 500.
    cfg = PPOCConfig(
        env="CartPole-v1",
        n_options=2,
        total_steps=40960,
        n_steps=512,
        num_envs=4,
        n_minibatches=8,
        n_epochs=4,
        learning_rate=1e-3,
        ent_coef=0.01,
        seed=1,
        compile=False,
    )
    agent = SafePPOC(cfg)
    while agent.update < cfg.n_updates:
        agent.learn(agent.collect())
    assert np.mean(agent.recent_returns[-20:]) > 195


@pytest.mark.parametrize(
    "env", ["CartPole-v1", "Hopper-v5", "FrozenLake-v1", "safeoc/PointFourRooms-v0"]
)
def test_resume_equals_uninterrupted(tmp_path: Path, env: str) -> None:
    cfg = PPOCConfig(
        env=env,
        psi=0.1,
        total_steps=4 * 128,
        seed=3,
        checkpoint_every=1,
        **{**SMALL, "n_steps": 64},
    )
    whole = train_deep(tmp_path / "whole", cfg, progress=False, tensorboard=False)
    train_deep(tmp_path / "split", cfg, progress=False, tensorboard=False, max_updates=2)
    assert load_checkpoint(tmp_path / "split" / CHECKPOINT_FILE)["update"] == 2
    resumed = train_deep(tmp_path / "split", resume=True, progress=False, tensorboard=False)
    assert resumed.update == whole.update == 4
    for a, b in zip(
        whole.net.state_dict().values(), resumed.net.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    rows = lambda p: (p / "progress.csv").read_text().count("\n")  # noqa: E731
    assert rows(tmp_path / "whole") == rows(tmp_path / "split") == 5


def test_foreign_and_damaged_checkpoints_are_refused(tmp_path: Path) -> None:
    cfg = PPOCConfig(env="CartPole-v1", total_steps=128, **{**SMALL, "n_steps": 64})
    train_deep(tmp_path / "run", cfg, progress=False, tensorboard=False)
    path = tmp_path / "run" / CHECKPOINT_FILE
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match="not a readable safeoc checkpoint"):
        load_checkpoint(path)
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(CheckpointError, match="is not a safeoc-ppoc-v2 checkpoint"):
        load_checkpoint(path)
    path.write_text("not a checkpoint at all")
    with pytest.raises(CheckpointError):
        load_checkpoint(path)


def test_cli_train_deep(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "run")
    args = [*TINY_DEEP_RUN, "--out", out, "--no-progress", "--no-tensorboard"]
    assert main(args) == 0
    assert "256 steps" in capsys.readouterr().out
    assert main(args) == 2
    assert "exists; pass --resume" in capsys.readouterr().err
    for extra, message in [
        (["--psi", "-2e6"], "psi must be a finite number in [-1e+06, 1e+06], got -2000000.0"),
        (["--env", "NoSuchEnv-v0"], "unknown environment 'NoSuchEnv-v0'"),
        (["--options", "0"], "n_options must be an int >= 1, got 0"),
    ]:
        assert main([*args[:-4], "--out", str(tmp_path / "bad"), *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1


def test_evaluate_deep_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main([*TINY_DEEP_RUN, "--out", str(out), "--no-progress", "--no-tensorboard"]) == 0
    assert main(["evaluate", str(out), "--episodes", "20"]) == 0
    printed = capsys.readouterr().out
    assert "deterministic" in printed and "stochastic" in printed
    result = json.loads((out / "eval" / "evaluation.json").read_text())
    for mode in ("deterministic", "stochastic"):
        returns = np.array(result[mode]["returns"])
        assert len(returns) == 20 and result[mode]["mean_return"] == pytest.approx(returns.mean())
        assert result[mode]["std_return"] == pytest.approx(returns.std(ddof=1))
        assert result[mode]["cvar_10"] == pytest.approx(np.sort(returns)[:2].mean())  # worst 2
        steps = sum(n for _, n in result[mode]["first_episode_option_segments"])
        assert steps == result[mode]["returns"][0]  # CartPole pays 1 per step
        # 1 per step for n steps: a discounted return of (1 - gamma^n) / (1 - gamma).
        by_hand = (1 - 0.99**returns) / (1 - 0.99)
        assert np.allclose(result[mode]["discounted_returns"], by_hand)
        assert result[mode]["discounted_mean"] == pytest.approx(by_hand.mean())
        assert result[mode]["discounted_var"] == pytest.approx(by_hand.var(ddof=1))
        assert result[mode]["frozen_steps"] == [0] * 20  # CartPole has no frozen patch
    assert main(["evaluate", str(out), "--exact"]) == 2  # CartPole has no exact model
    assert "exposes no exact model" in capsys.readouterr().err
    assert main(["evaluate", str(out), "--monte-carlo", "10"]) == 2
    assert "for tabular runs" in capsys.readouterr().err


@pytest.mark.parametrize("target, side", [("td", False), ("deviation", True)])
def test_compiled_update_equals_the_eager_one(target: str, side: bool) -> None:
    # The fused compiled update (the default for long runs: torch.func gradient, clipping and
    # Adam in one graph) against the eager one (autograd, the same equations uncompiled; the
    # next test holds it to clip_grad_norm_ and torch.optim.Adam),
    # from the same seed over three updates, rollouts included: the same logged loss terms, the
    # same weights and the same Adam state (which checkpoints store); floating-point order
    # differs. Measured: weights 1.8e-7 at most (1.0 between two seeds), Adam moments 2e-5 of
    # their largest entry. Also with another target and the side variance heads (their own
    # clip groups and loss term). The run is 4 rollouts long, so the annealed learning rate
    # falls to 3/4, 1/2 and 1/4 of lr0 in these updates: a compiled path that kept lr0 would
    # move the weights by a third more, far outside the tolerances.
    cfg = PPOCConfig(
        **{**SMALL, "env": "Pendulum-v1", "psi": 0.1, "max_grad_norm": 0.05},
        total_steps=4 * SMALL["n_steps"] * SMALL["num_envs"],
        variance_target=target,
        side_variance_heads=side,
    )
    a = SafePPOC(dataclasses.replace(cfg, compile=True, compiler="torch"))
    b = SafePPOC(cfg)
    assert a.fused.compiled and not b.fused.compiled
    for _ in range(3):  # the learning rate is annealed after update 0
        stats_a, stats_b = a.learn(a.collect()), b.learn(b.collect())
        for key in ("total", "variance", "policy", "value", "termination", "approx_kl"):
            assert stats_a[key] == pytest.approx(stats_b[key], rel=1e-4, abs=1e-6), key
    assert a.optimizer.param_groups[0]["lr"] == pytest.approx(cfg.learning_rate / 2)
    for (name, pa), pb in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)
        sa, sb = a.optimizer.state[pa], b.optimizer.state[pb]
        assert float(sa["step"]) == float(sb["step"]) == 3 * cfg.n_epochs * cfg.n_minibatches
        for key in ("exp_avg", "exp_avg_sq"):  # relative to the largest entry (measured 2e-5)
            assert float((sa[key] - sb[key]).abs().max()) <= 1e-4 * float(sb[key].abs().max())
    # A checkpoint of the compiled path loads into the eager one and both go on alike.
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    a.learn(a.collect())
    b.learn(b.collect())
    for (name, pa), pb in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)
    assert PPOCConfig(total_steps=40_960).compiled and not PPOCConfig(total_steps=40_959).compiled


def test_the_eager_update_is_clip_grad_norm_and_torch_adam() -> None:
    # The eager path (autograd on the flat parameters, clipping and Adam by hand, no torch.optim)
    # against the reference written with torch's own parts: autograd on the network's
    # parameters, clip_grad_norm_ per clip group and torch.optim.Adam(fused=True), minibatch by
    # minibatch over two updates (annealed learning rate, clipping active, side heads on, mu's
    # head frozen from the start and beta's after the first update, its Adam moments kept:
    # torch.optim leaves a parameter without a gradient alone).
    cfg = PPOCConfig(
        **{**SMALL, "env": "Pendulum-v1", "psi": 0.1, "max_grad_norm": 0.05},
        total_steps=4 * SMALL["n_steps"] * SMALL["num_envs"],
        side_variance_heads=True,
    )
    agent, reference = SafePPOC(cfg), SafePPOC(cfg)
    for a in (agent, reference):
        a.net.option_head.requires_grad_(False)
    frozen = {id(p) for p in agent.net.option_head.parameters()}
    initial = copy.deepcopy(agent.net.option_head.state_dict())
    adam = torch.optim.Adam(reference.net.parameters(), lr=cfg.learning_rate, eps=1e-5, fused=True)
    groups = reference.net.clip_groups()
    assert len(groups) == 2 + len(cfg.side_targets) > 2

    def reference_step(mb: Minibatch) -> torch.Tensor:
        terms = reference.losses(mb)
        adam.zero_grad()
        (terms["total"] + terms["variance"]).backward()
        for group in groups:
            torch.nn.utils.clip_grad_norm_(group, cfg.max_grad_norm)
        adam.step()
        return torch.stack([terms[k].detach() for k in TERM_NAMES])

    for update in range(2):
        if update == 1:
            for a in (agent, reference):
                a.net.beta_head.requires_grad_(False)
            beta_after_one = copy.deepcopy(agent.net.beta_head.state_dict())
        ro, ro_ref = agent.collect(), reference.collect()
        stats = agent.learn(ro)
        for group in adam.param_groups:
            group["lr"] = cfg.learning_rate * (1.0 - update / cfg.n_updates)
        data = reference.batch(ro_ref, reference.advantages(ro_ref))
        size = cfg.batch_size // cfg.n_minibatches
        sums = torch.zeros(len(TERM_NAMES))
        for _ in range(cfg.n_epochs):
            order = torch.randperm(cfg.batch_size, generator=reference.generator)
            for start in range(0, cfg.batch_size, size):
                sums += reference_step(data.rows(order[start : start + size]))
        reference.update += 1
        means = sums / (cfg.n_epochs * cfg.n_minibatches)
        for k, key in enumerate(TERM_NAMES):
            assert stats[key] == pytest.approx(float(means[k]), rel=1e-4, abs=1e-6), key
    for (name, p), q in zip(agent.net.named_parameters(), reference.net.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)
        mine, theirs = agent.optimizer.state.get(p, {}), adam.state.get(q, {})
        if id(p) in frozen:
            assert not mine and not theirs and torch.equal(p, initial[name.split(".")[-1]])
            continue
        updates = 2
        if name.startswith("beta_head"):
            assert torch.equal(p, beta_after_one[name.split(".")[-1]])
            updates = 1
        steps = updates * cfg.n_epochs * cfg.n_minibatches
        assert float(mine["step"]) == float(theirs["step"]) == steps
        for key in ("exp_avg", "exp_avg_sq"):
            gap = float((mine[key] - theirs[key]).abs().max())
            assert gap <= 1e-4 * float(theirs[key].abs().max()) + 1e-12, (name, key)
    # The state dicts have torch's form: each side loads the other's.
    AdamState(reference.net.parameters(), lr=1.0).load_state_dict(adam.state_dict())
    adam.load_state_dict(agent.optimizer.state_dict())
    assert agent.optimizer.state_dict()["param_groups"] == adam.state_dict()["param_groups"]
    with pytest.raises(ValueError, match="the optimizer state has 2 parameters"):
        AdamState(reference.net.parameters(), lr=1.0).load_state_dict(
            torch.optim.Adam([torch.nn.Parameter(torch.ones(1)) for _ in range(2)]).state_dict()
        )


class ClipBatch(NamedTuple):
    x: torch.Tensor


class TwoGroups(torch.nn.Module):
    """Two parameter groups whose quadratic losses have gradients of known norms."""

    def __init__(self) -> None:
        super().__init__()
        self.big = torch.nn.Parameter(torch.full((5,), 3.0))
        self.small = torch.nn.Parameter(torch.full((4,), 0.01))


def test_compiled_clip_scales_only_gradients_above_the_norm() -> None:
    # Gradient norms: ||big|| = mean(x) sqrt(5) 3 ~ 6.7 and ||small|| = sqrt(4) 0.01 = 0.02
    # at the start, with the clip norm c = 0.5 between them: the first group is clipped and the
    # second must be left as it is (the clamp at 1: unclamped, c / ||g|| = 25 would scale it
    # up). Against clip_grad_norm_ per group and torch.optim.Adam over four steps.
    max_grad_norm = 0.5

    def losses(mb: ClipBatch) -> dict[str, torch.Tensor]:
        return {
            "total": 0.5 * mb.x.mean() * (net.big**2).sum(),
            "variance": 0.5 * (net.small**2).sum(),
        }

    torch.manual_seed(0)
    net, eager = TwoGroups(), TwoGroups()
    batch = ClipBatch(1.0 + 0.1 * torch.rand(16, 1))
    adam = torch.optim.Adam(net.parameters(), lr=0.1, eps=1e-5)
    fused = FusedAdamUpdate(
        net, losses, ("total", "variance"), ([net.big], [net.small]), adam, max_grad_norm
    )
    reference = torch.optim.Adam(eager.parameters(), lr=0.1, eps=1e-5)
    fused.read()
    packed = fused.pack(batch)
    for _ in range(4):
        fused(packed, lr=torch.tensor(0.1))
        reference.zero_grad()
        loss = 0.5 * batch.x.mean() * (eager.big**2).sum() + 0.5 * (eager.small**2).sum()
        loss.backward()
        for p in (eager.big, eager.small):
            torch.nn.utils.clip_grad_norm_([p], max_grad_norm)
        reference.step()
    fused.write()
    # Adam's step hardly sees a gradient's scale; its first moment holds the clipped gradient.
    for p, q in ((net.big, eager.big), (net.small, eager.small)):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
        m, m_ref = adam.state[p]["exp_avg"], reference.state[q]["exp_avg"]
        torch.testing.assert_close(m, m_ref, rtol=1e-5, atol=1e-9)


def test_each_group_is_clipped_at_its_own_norm_and_inf_leaves_it_alone() -> None:
    # The first group unclipped (inf) although its gradient norm (~6.7) is far above the second
    # group's clip norm 0.005, which clips the second (norm 0.02): against clip_grad_norm_ with
    # each group's own norm and torch.optim.Adam over four steps.
    norms = (float("inf"), 0.005)

    def losses(mb: ClipBatch) -> dict[str, torch.Tensor]:
        return {
            "total": 0.5 * mb.x.mean() * (net.big**2).sum(),
            "variance": 0.5 * (net.small**2).sum(),
        }

    torch.manual_seed(0)
    net, eager = TwoGroups(), TwoGroups()
    batch = ClipBatch(1.0 + 0.1 * torch.rand(16, 1))
    adam = torch.optim.Adam(net.parameters(), lr=0.1, eps=1e-5)
    groups = ([net.big], [net.small])
    fused = FusedAdamUpdate(net, losses, ("total", "variance"), groups, adam, norms)
    reference = torch.optim.Adam(eager.parameters(), lr=0.1, eps=1e-5)
    fused.read()
    packed = fused.pack(batch)
    for _ in range(4):
        fused(packed, lr=torch.tensor(0.1))
        reference.zero_grad()
        loss = 0.5 * batch.x.mean() * (eager.big**2).sum() + 0.5 * (eager.small**2).sum()
        loss.backward()
        for p, c in zip((eager.big, eager.small), norms, strict=True):
            torch.nn.utils.clip_grad_norm_([p], c)
        reference.step()
    fused.write()
    m_big = adam.state[net.big]["exp_avg"]
    assert float(m_big.norm()) > 1.0  # the unclipped gradient's moment: ~0.1 x 6.7 and more
    for p, q in ((net.big, eager.big), (net.small, eager.small)):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
        m, m_ref = adam.state[p]["exp_avg"], reference.state[q]["exp_avg"]
        torch.testing.assert_close(m, m_ref, rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match="one clip norm per group: 3 for 2 groups"):
        FusedAdamUpdate(net, losses, ("total", "variance"), groups, adam, (1.0, 1.0, 1.0))


@pytest.mark.parametrize(("setting", "variance"), [(None, 0.5), (0.0, math.inf), (2.0, 2.0)])
def test_the_variance_groups_clip_norm_is_its_setting(
    setting: float | None, variance: float
) -> None:
    # The rest keeps max_grad_norm (0.5); the variance critic and each side head get the
    # variance groups' norm (none: max_grad_norm; 0: no clip).
    cfg = PPOCConfig(
        env="Pendulum-v1", variance_max_grad_norm=setting, side_variance_losses=True, **SMALL
    )
    agent = SafePPOC(cfg)
    assert len(agent.clip_groups) == 2 + 2  # the rest, the variance critic, two loss side heads
    assert agent.fused.clip_norms == (0.5, variance, variance, variance)
    with pytest.raises(ValueError, match="variance_max_grad_norm"):
        PPOCConfig(env="Pendulum-v1", variance_max_grad_norm=-1.0)


def test_truncation_bootstraps_and_termination_does_not() -> None:
    # Pendulum-v1 never terminates and truncates every 200 steps.
    cfg = PPOCConfig(env="Pendulum-v1", psi=0.1, n_steps=256, num_envs=1, n_minibatches=4)
    agent = SafePPOC(cfg)
    ro = agent.collect()
    t = int(np.flatnonzero(ro.cut[:, 0])[0])
    assert t == 199 and ro.terminated.sum() == 0
    u, sigma_u, _ = agent.at_arrival(agent.acting_heads(), ro.next_obs[t], ro.options[t])
    assert ro.u_next[t, 0] == pytest.approx(u[0]) and ro.u_next[t, 0] != 0.0
    assert ro.sigma_u_next[t, 0] == pytest.approx(sigma_u[0])
    delta = agent.advantages(ro)["delta"]
    assert delta[t, 0] == pytest.approx(ro.rewards[t, 0] + 0.99 * u[0] - ro.q[t, 0])
    assert not np.allclose(ro.next_obs[t], ro.obs[t + 1])  # the final observation, not a reset
    # CartPole terminates: there the bootstrap is zero (the discount is cut).
    cart = SafePPOC(PPOCConfig(env="CartPole-v1", n_steps=256, n_minibatches=4))
    ro = cart.collect()
    ends = np.flatnonzero(ro.terminated[:, 0])
    assert len(ends) > 0
    live = 1.0 - ro.terminated
    delta = cart.advantages(ro)["delta"]
    np.testing.assert_allclose(delta[ends], ro.rewards[ends] - ro.q[ends], rtol=1e-6)
    assert (live[ends] == 0).all()


def test_an_option_is_redrawn_after_a_time_limit_truncation() -> None:
    # Terminations never fire (beta ~ 1e-13) and mu picks option 1 (logit +30 against -30);
    # the running option is set to 0 by hand, so it stays 0 until the episode ends. Pendulum-v1
    # only truncates (at step 200): there the next episode's option is drawn from mu, so it is
    # 1 from step 200 on. Skipping that redraw would keep option 0.
    cfg = PPOCConfig(env="Pendulum-v1", n_steps=256, num_envs=1, n_minibatches=4, compile=False)
    agent = SafePPOC(cfg)
    with torch.no_grad():
        for head, bias in (
            (agent.net.beta_head, [-30.0, -30.0]),
            (agent.net.option_head, [-30.0, 30.0]),
        ):
            head.weight.zero_()
            head.bias.copy_(torch.tensor(bias))
    agent.option[:] = 0
    agent.episode_start[:] = False
    ro = agent.collect()
    assert ro.terminated.sum() == 0 and np.flatnonzero(ro.cut[:, 0]).tolist() == [199]
    assert (ro.options[:200, 0] == 0).all() and (ro.options[200:, 0] == 1).all()
    assert ro.chosen[200, 0] == 1 and ro.chosen[1:200, 0].sum() == 0


def test_logged_losses_are_minibatch_means_and_diagnostics_are_logged(tmp_path: Path) -> None:
    cfg = PPOCConfig(env="Pendulum-v1", psi=0.1, total_steps=256, **SMALL)
    agent = SafePPOC(cfg)
    seen: list[dict[str, float]] = []

    def recording(mb: Minibatch) -> dict[str, torch.Tensor]:
        terms = agent.losses(mb)
        seen.append({k: float(v.detach()) for k, v in terms.items()})
        return terms

    agent.loss_fn = recording  # type: ignore[method-assign]
    ro = agent.collect()
    extra = agent.advantages(ro)
    stats = agent.learn(ro)
    assert len(seen) == cfg.n_epochs * cfg.n_minibatches
    for key in ("policy", "value", "variance_raw", "termination", "approx_kl", "clip_fraction"):
        assert stats[key] == pytest.approx(np.mean([s[key] for s in seen]), rel=1e-6, abs=1e-9)
    assert 0.0 <= stats["clip_fraction"] <= 1.0 and stats["approx_kl"] >= 0.0
    a_q, a_sigma = extra["a_q"].ravel(), extra["a_sigma"].ravel()
    assert stats["psi_adv_ratio"] == pytest.approx(0.1 * a_sigma.std() / a_q.std())
    combined = a_q - 0.1 * a_sigma
    r = ((combined - combined.mean()) * (a_q - a_q.mean())).mean() / (combined.std() * a_q.std())
    assert stats["adv_corr"] == pytest.approx(r)
    for target, pred, key in (
        (extra["ret_q"], ro.q, "explained_variance_q"),
        (extra["ret_sigma"], ro.sigma, "explained_variance_sigma"),
    ):
        residual = target - pred
        assert stats[key] == pytest.approx(1 - residual.var() / target.var())
    # The CSV log holds every one of them.
    run = train_deep(tmp_path / "run", cfg, progress=False, tensorboard=False)
    header = (tmp_path / "run" / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("psi_adv_ratio", "adv_corr", "explained_variance_q", "explained_variance_sigma"):
        assert key in header
    assert {"approx_kl", "clip_fraction", "policy", "option_policy"} <= set(header)
    assert run.update == cfg.n_updates


@pytest.mark.parametrize(("options", "actions", "discrete"), [(2, 3, False), (1, 2, True)])
def test_numpy_acting_copy_equals_the_network(options: int, actions: int, discrete: bool) -> None:
    torch.manual_seed(0)
    net = OptionCriticNet(obs_dim=5, n_options=options, action_dim=actions, discrete=discrete)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))  # away from the near-zero initial heads
    obs = np.random.default_rng(0).normal(size=(7, 5))
    ours = NumpyHeads(net)(obs)
    with torch.no_grad():
        want = copy.deepcopy(net).double().heads(torch.as_tensor(obs))
    assert set(ours) == set(want)
    for key, value in want.items():
        np.testing.assert_allclose(ours[key], value.numpy(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    ("discrete", "n_actions", "n_options", "n_envs"),
    [(False, 3, 2, 1), (False, 6, 3, 4), (True, 2, 2, 1), (True, 4, 3, 5), (False, 3, 1, 2)],
)
def test_compiled_acting_equals_the_reference(
    discrete: bool, n_actions: int, n_options: int, n_envs: int
) -> None:
    # The rollout's compiled step against the NumPy reference from the same generator state,
    # over 200 steps with weights large enough that options switch and actions spread: the
    # same decisions, values to 1e-12 (the forward sums in another order), the same number of
    # draws (the generators stay in step).
    torch.manual_seed(0)
    net = OptionCriticNet(11, n_options, n_actions, discrete)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.5 * torch.randn_like(p))
    heads = NumpyHeads(net)
    std = None if discrete else heads.std
    rng_a, rng_b, moves = (
        np.random.default_rng(5),
        np.random.default_rng(5),
        np.random.default_rng(1),
    )
    obs = moves.normal(size=(n_envs, 11))
    option = np.zeros(n_envs, dtype=np.int64)
    start = np.ones(n_envs, dtype=bool)
    switches = 0
    for _ in range(200):
        ref = act_reference(heads(obs), std, option, start, rng_a, n_options > 1)
        out = act_compiled(heads, option, start, obs, rng_b, n_options > 1, discrete)
        assert ref.keys() == out.keys()
        for key, value in ref.items():
            assert out[key].shape == value.shape and out[key].dtype == value.dtype, key
            np.testing.assert_allclose(out[key], value, rtol=1e-12, atol=1e-12, err_msg=key)
        switches += int(ref["switch"].sum())
        option, start = ref["option"], moves.random(n_envs) < 0.05
        obs = obs + 0.3 * moves.normal(size=obs.shape)
    assert rng_a.random() == rng_b.random()
    assert (switches > 10) == (n_options > 1)


def test_subprocess_environments_equal_in_process_ones(tmp_path: Path) -> None:
    # The same run with its two environments stepped in child processes: the same weights bit
    # for bit, and so across a checkpoint and resume that snapshot and restore the children's
    # environments. Hopper-v5 (MuJoCo state) terminates, Pendulum-v1 truncates.
    for env in ("Hopper-v5", "Pendulum-v1"):
        cfg = PPOCConfig(env=env, psi=0.1, total_steps=3 * 128, seed=2, checkpoint_every=1, **SMALL)
        inside = train_deep(tmp_path / f"{env}_in", cfg, progress=False, tensorboard=False)
        sub = dataclasses.replace(cfg, subprocess_envs=True)
        folder = tmp_path / f"{env}_sub"
        train_deep(folder, sub, progress=False, tensorboard=False, max_updates=2)
        resumed = train_deep(folder, resume=True, progress=False, tensorboard=False)
        assert resumed.update == inside.update == 3
        for (name, a), b in zip(
            inside.net.state_dict().items(), resumed.net.state_dict().values(), strict=True
        ):
            torch.testing.assert_close(a, b, rtol=0, atol=0, msg=name)
        assert resumed.recent_returns == inside.recent_returns
        assert (folder / "progress.csv").read_text().count("\n") == 4


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [("Hopper-v5", {}), ("safeoc/FrozenFourRooms-v0", {"max_episode_steps": 15})],
)
def test_the_lean_environment_path_steps_as_gymnasium_make_does(
    env_id: str, kwargs: dict[str, object]
) -> None:
    # After the first step Gymnasium's checking wrappers are gone and the time limit stays:
    # the same observations, rewards, terminations and truncations as the environment with
    # every wrapper of gym.make stepped by hand (Hopper terminates, the short four rooms
    # truncates), over many episodes.
    batch = EnvBatch(env_id, 2, kwargs)
    made = [make_env(env_id, kwargs) for _ in range(2)]
    rng = np.random.default_rng(0)
    space = batch.single_action_space
    ends = {"term": 0, "trunc": 0}
    try:
        obs = batch.reset([3, 4])
        for i, (env, seed) in enumerate(zip(made, [3, 4], strict=True)):
            np.testing.assert_array_equal(obs[i], env.reset(seed=seed)[0])
        for _ in range(400):
            if isinstance(space, gym.spaces.Box):
                actions = rng.uniform(space.low, space.high, size=(2, *space.shape))
            else:
                actions = rng.integers(space.n, size=2)
            o, r, te, tr, final = batch.step(actions)
            for i, env in enumerate(made):
                o2, r2, te2, tr2, last = step_and_reset(env, actions[i])
                np.testing.assert_array_equal(o[i], o2)
                np.testing.assert_array_equal(final[i], o2 if last is None else last)
                assert (r[i], te[i], tr[i]) == (r2, te2, tr2)
                if te2 or tr2:
                    ends["term" if te2 else "trunc"] += 1
        assert ends["term" if env_id.startswith("Hopper") else "trunc"] > 3, ends
        for env in batch.envs:
            chain = [type(w) for w in wrapper_chain(env)]
            assert gym.wrappers.TimeLimit in chain
            assert not set(chain) & {gym.wrappers.PassiveEnvChecker, gym.wrappers.OrderEnforcing}
        assert gym.wrappers.PassiveEnvChecker in [type(w) for w in wrapper_chain(made[0])]
    finally:
        batch.close()
        for env in made:
            env.close()


def wrapper_chain(env: gym.Env) -> list[gym.Env]:
    chain = [env]
    while isinstance(chain[-1], gym.Wrapper):
        chain.append(chain[-1].env)
    return chain


def test_subprocess_environments_close_and_report_a_dead_child() -> None:
    envs = SubprocessEnvBatch("Pendulum-v1", 3)  # one environment here, two in children
    try:
        obs = envs.reset([0, 1, 2])
        assert obs.shape == (3, 3) and len(envs.processes) == 2
        np.testing.assert_array_equal(obs[1], gym.make("Pendulum-v1").reset(seed=1)[0])
        envs.processes[1].kill()
        envs.processes[1].wait()
        with pytest.raises(RuntimeError, match="an environment process ended unexpectedly"):
            for _ in range(3):  # the first send into a dead socket may still succeed
                envs.step(np.zeros((3, 1)))
    finally:
        envs.close()
    assert all(p.poll() is not None for p in envs.processes)


def test_running_statistics_equal_the_weighted_moments_of_all_rows() -> None:
    # Batches of 1 and 3 rows against the closed form: mean and variance of every row seen
    # plus a pseudo-row of weight 1e-4 at mean 0, variance 1.
    rng = np.random.default_rng(0)
    rms = RunningMeanStd((4,))
    rows = []
    for n in [1, 3, 1, 1, 3, 2]:
        x = rng.normal(2.0, 3.0, size=(n, 4))
        rms.update(x)
        rows.append(x)
    data = np.concatenate(rows)
    w = 1e-4
    mean = data.sum(axis=0) / (len(data) + w)
    second = (w * 1.0 + (data**2).sum(axis=0)) / (len(data) + w)
    np.testing.assert_allclose(rms.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(rms.var, second - mean**2, rtol=1e-10)
    assert rms.count == pytest.approx(len(data) + w)
    z = standardise(data[:2], rms, 0.5)
    expected = np.clip((data[:2] - rms.mean) / np.sqrt(rms.var + 1e-8), -0.5, 0.5)
    np.testing.assert_allclose(z, expected, rtol=1e-15)
    assert (np.abs(z) == 0.5).any() and (np.abs(z) < 0.5).any()
    # Reward scaling: the running discounted return, its statistics, the reset at an end.
    ret, running = RunningMeanStd(()), np.zeros(2)
    seen, g = [], np.zeros(2)
    for t in range(6):
        reward, done = np.array([1.0 + t, -2.0 * t]), np.array([t == 2, False])
        out = scale_rewards(reward, done, running, ret, 0.9, 10.0)
        g = 0.9 * g + reward
        seen.extend(g)
        std = np.sqrt(
            (w + (np.square(seen)).sum()) / (len(seen) + w)
            - (np.sum(seen) / (len(seen) + w)) ** 2
            + 1e-8
        )
        np.testing.assert_allclose(out, np.clip(reward / std, -10, 10), rtol=1e-9)
        g[done] = 0.0
        np.testing.assert_array_equal(running, g)


@pytest.mark.parametrize("compiled", [False, True])
def test_at_psi_0_the_variance_target_changes_only_the_variance_critic(compiled: bool) -> None:
    # PPOC (psi 0) is the baseline of Safe-PPOC with any variance target (the risky-task
    # experiment trains it once): the variance critic has its own trunk, loss and clip group,
    # so training with td or deviation leaves every other parameter the same bit for bit.
    cfg = PPOCConfig(
        **{**SMALL, "env": "Pendulum-v1", "psi": 0.0, "compile": compiled, "compiler": "torch"}
    )
    a = SafePPOC(dataclasses.replace(cfg, variance_target="td"))
    b = SafePPOC(dataclasses.replace(cfg, variance_target="deviation"))
    for _ in range(2):
        a.learn(a.collect())
        b.learn(b.collect())
    differ = {
        name
        for name, p in a.net.state_dict().items()
        if not torch.equal(p, b.net.state_dict()[name])
    }
    assert differ and all(n.startswith(("variance.", "sigma_head.")) for n in differ), differ


@pytest.mark.parametrize(
    "main_loss, sides, names",
    [
        ("mse", {"side_variance_heads": True}, ("td", "dve", "moment")),
        ("gamma", {"side_variance_losses": True}, ("deviation", "deviation:beta-nll")),
    ],
)
def test_side_variance_heads_change_nothing_else(
    main_loss: str, sides: dict[str, bool], names: tuple[str, ...]
) -> None:
    # psi acts through the main variance critic only: with the side heads trained beside it
    # (their own trunks, clip groups and loss: other targets, or the same target fitted by other
    # losses), every other parameter and logged value is the same bit for bit, and the side
    # heads do learn, each logging the fit on its own targets.
    cfg = PPOCConfig(
        **{**SMALL, "env": "Pendulum-v1", "psi": 0.5, "max_grad_norm": 0.05},
        variance_target="deviation",
        variance_loss=main_loss,
    )
    a = SafePPOC(cfg)
    b = SafePPOC(dataclasses.replace(cfg, **sides))
    assert b.cfg.side_targets == names
    start = copy.deepcopy(b.net.side.state_dict())
    for _ in range(3):
        stats_a, stats_b = a.learn(a.collect()), b.learn(b.collect())
        for key, value in stats_a.items():
            if key not in ("variance", "side_variance_raw"):
                assert value == stats_b[key] or (np.isnan(value) and np.isnan(stats_b[key])), key
        assert stats_b["side_variance_raw"] != 0 and stats_a["side_variance_raw"] == 0
        for name in names:
            assert np.isfinite(stats_b[f"explained_variance_side_{name}"]), name
            assert np.isfinite(stats_b[f"log_target_over_sigma_side_{name}"]), name
    side_names = {f"side.{k}" for k in start}
    for name, p in b.net.state_dict().items():
        if name in side_names:
            assert not torch.equal(p, start[name.removeprefix("side.")]), name
        else:
            assert torch.equal(p, a.net.state_dict()[name]), name
    estimates = b.variance_estimates(b.obs)
    assert set(estimates) == {cfg.variance_head, *names}
    shape = (cfg.num_envs, cfg.n_options)
    assert all(x.shape == shape and (x >= 0).all() for x in estimates.values())


def test_a_saved_config_without_a_compiler_reads_as_torch_compile() -> None:
    # Runs saved before the compiler was a setting (the committed Fig. 5 runs) were compiled by
    # torch.compile; resumed or extended, they keep that path, whatever today's default is.
    assert PPOCConfig().compiler == "aot"
    saved = dataclasses.asdict(PPOCConfig())
    del saved["compiler"]
    assert PPOCConfig.from_dict(saved).compiler == "torch"
    assert PPOCConfig.from_dict({**saved, "compiler": "aot"}).compiler == "aot"
    committed = json.loads(
        next((ROOT / "results" / "mujoco" / "runs").glob("*/config.json")).read_text()
    )
    assert "compiler" not in committed and PPOCConfig.from_dict(committed).compiler == "torch"


def test_configs_from_before_the_variance_target_read_as_the_papers() -> None:
    # config.json of version 2 (the committed Fig. 5 runs) lacks the three fields: those runs
    # learned the paper's target without side heads, whatever today's defaults are.
    assert PPOCConfig().variance_target == "deviation"  # today's default: the oracle's choice
    saved = {k: v for k, v in dataclasses.asdict(PPOCConfig()).items()}
    for name in ("variance_target", "variance_lambda", "side_variance_heads"):
        del saved[name]
    old = PPOCConfig.from_dict({**saved, "config_version": 2})
    assert (old.variance_target, old.variance_lambda, old.side_variance_heads) == ("td", 1.0, False)
    new = {**saved, "variance_target": "deviation", "config_version": 3}
    with pytest.raises(ValueError, match="variance_lambda"):
        PPOCConfig.from_dict(new)
    with pytest.raises(ValueError, match="variance_target must be one of td, deviation, dve"):
        PPOCConfig(variance_target="moment")  # type: ignore[arg-type]


def test_configs_from_before_the_variance_loss_read_as_the_squared_error() -> None:
    # config.json of version 5 (every committed run) lacks the loss fields: those runs fitted
    # their variance critics by the squared error, without loss side heads.
    saved = dataclasses.asdict(PPOCConfig(variance_loss="gamma", side_variance_losses=True))
    for name in ("variance_loss", "variance_loss_beta", "side_variance_losses"):
        del saved[name]
    old = PPOCConfig.from_dict({**saved, "config_version": 5})
    assert (old.variance_loss, old.variance_loss_beta, old.side_variance_losses) == (
        "mse",
        0.5,
        False,
    )
    with pytest.raises(ValueError, match="variance_loss"):
        PPOCConfig.from_dict({**saved, "config_version": 6})


def test_configs_from_before_the_variance_clip_read_as_max_grad_norm() -> None:
    # config.json of version 6 lacks variance_max_grad_norm: those runs clipped every group at
    # max_grad_norm, which None means; a version-7 config must hold it.
    saved = dataclasses.asdict(PPOCConfig(variance_max_grad_norm=0.0))
    del saved["variance_max_grad_norm"]
    old = PPOCConfig.from_dict({**saved, "config_version": 6})
    assert old.variance_max_grad_norm is None and old.clip_norms == (0.5, 0.5)
    with pytest.raises(ValueError, match="variance_max_grad_norm"):
        PPOCConfig.from_dict({**saved, "config_version": 7})


def test_a_log_begun_with_fewer_columns_takes_the_new_ones(tmp_path: Path) -> None:
    # A run begun by an older safeoc logged fewer diagnostics: resumed, its progress.csv keeps
    # every old row and gains the new columns (empty in the old rows), instead of rows wider
    # than its header; a row without an old column leaves that cell empty.
    from safeoc.deep.training import append_progress

    log = tmp_path / "progress.csv"
    append_progress(log, {"update": 1, "loss": 0.5})
    append_progress(log, {"update": 2, "loss": 0.25, "new": 7.0})
    append_progress(log, {"update": 3, "new": 8.0})
    assert log.read_text().splitlines() == [
        "update,loss,new",
        "1,0.5,",
        "2,0.25,7.0",
        "3,,8.0",
    ]
