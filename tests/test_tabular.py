"""Tabular Safe Option-Critic: hand-computed updates, psi = 0 = option-critic, engine agreement."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import safeoc  # noqa: F401
from safeoc.envs import tabular_model
from safeoc.tabular.engine import CompiledModel, run_trials
from safeoc.tabular.soc import (
    GymSampler,
    ModelSampler,
    SOCConfig,
    SOCTables,
    algorithm1_step,
    psi_table,
    train,
    trial_generators,
)


def two_state_tables(cfg: SOCConfig) -> SOCTables:
    """S=2, W=2, A=2 with the next state's critics set to round numbers."""
    tables = SOCTables.initial(2, 2, cfg)
    tables.Q[1, 0] = [2.0, 4.0]  # Q(1, 0) = 3 under uniform pi
    tables.Q[1, 1] = [6.0, 6.0]  # Q(1, 1) = 6
    tables.sigma[1, 0] = [1.0, 3.0]  # sigma(1, 0) = 2
    tables.sigma[1, 1] = [0.5, 0.5]  # sigma(1, 1) = 0.5
    tables.Q[0, 0] = [1.0, 1.0]
    return tables


HAND_CFG = dict(
    gamma=0.9,
    temperature=1.0,
    alpha_q=0.1,
    alpha_sigma=0.1,
    alpha_theta=0.1,
    alpha_nu=0.1,
    alpha_kappa=0.1,
    n_options=2,
)


def test_greedy_step_by_hand() -> None:
    cfg = SOCConfig(**HAND_CFG, bootstrap="greedy")
    t = two_state_tables(cfg)
    psi = psi_table(0.2, 2, 2)
    delta = algorithm1_step(
        t, psi, cfg, s=0, w=0, a=1, r=1.0, s_next=1, terminal=False, option_just_chosen=True
    )
    # beta = 1/2: U_Q = 0.5*3 + 0.5*max(3, 6) = 4.5; U_sigma = 0.5*2 + 0.5*min(2, 0.5) = 1.25.
    assert delta == pytest.approx(1 + 0.9 * 4.5 - 1)  # 4.05
    assert t.Q[0, 0, 1] == pytest.approx(1 + 0.1 * 4.05)  # 1.405
    delta_bar = 4.05**2 + 0.81 * 1.25 - 0.0  # 17.415
    assert t.sigma[0, 0, 1] == pytest.approx(0.1 * delta_bar)  # 1.7415
    # theta: grad log pi = (onehot(1) - [1/2, 1/2]) / T; weight = Q - psi sigma.
    weight = 1.405 - 0.2 * 1.7415
    assert t.theta[0, 0] == pytest.approx([-0.05 * weight, 0.05 * weight])
    # nu at (s'=1, w=0): A_Q = 3 - 4.5, A_sigma = 2 - 1.25, beta(1-beta) = 1/4.
    assert t.nu[1, 0] == pytest.approx(-0.1 * 0.25 * (-1.5 - 0.2 * 0.75))
    assert t.nu[0, 0] == 0.0 and t.nu[1, 1] == 0.0
    # kappa at s=0 with the updated theta: pi(.|0,0) = softmax(theta[0,0]).
    p1 = 1.0 / (1.0 + math.exp(-2 * 0.05 * weight))
    q_sw = (1 - p1) * 1.0 + p1 * 1.405
    sigma_sw = p1 * 1.7415
    kappa_step = 0.1 * 0.5 * (q_sw - 0.2 * sigma_sw)
    assert t.kappa[0] == pytest.approx([kappa_step, -kappa_step])
    assert np.all(t.kappa[1] == 0.0)


def test_expected_bootstrap_by_hand() -> None:
    cfg = SOCConfig(**HAND_CFG, bootstrap="expected")
    t = two_state_tables(cfg)
    delta = algorithm1_step(t, psi_table(0.0, 2, 2), cfg, 0, 0, 1, 1.0, 1, False, False)
    # Under uniform mu the switch value is (3 + 6)/2 = 4.5; U_Q = 0.5*3 + 0.5*4.5 = 3.75.
    assert delta == pytest.approx(1 + 0.9 * 3.75 - 1)
    # U_sigma = 0.5*2 + 0.5*(2 + 0.5)/2 = 1.625.
    assert t.sigma[0, 0, 1] == pytest.approx(0.1 * (delta**2 + 0.81 * 1.625))
    assert np.all(t.kappa == 0.0)  # no option was just chosen


def test_terminal_step_by_hand() -> None:
    cfg = SOCConfig(**HAND_CFG)
    t = two_state_tables(cfg)
    t.sigma[0, 1, 0] = 3.0
    delta = algorithm1_step(t, psi_table(0.5, 2, 2), cfg, 0, 1, 0, 10.0, 1, True, False)
    assert delta == pytest.approx(10.0)  # no bootstrap after a terminal state
    assert t.sigma[0, 1, 0] == pytest.approx(3.0 + 0.1 * (100.0 - 3.0))
    assert np.all(t.nu == 0.0)  # no termination update at a terminal state


def naive_option_critic_episode(
    tables: SOCTables,
    cfg: SOCConfig,
    sampler: ModelSampler,
    rng: np.random.Generator,
    max_steps: int,
) -> None:
    """Option-critic (no variance) written independently: intra-option Q-learning with the
    greedy option bootstrap, the intra-option policy gradient and the termination gradient."""
    T, g = cfg.temperature, cfg.gamma
    th, nu, ka, Q = tables.theta, tables.nu, tables.kappa, tables.Q

    def soft(x: np.ndarray) -> np.ndarray:
        e = np.exp((x - x.max()) / T)
        return e / e.sum()

    def cat(p: np.ndarray) -> int:
        return int(min(np.searchsorted(np.cumsum(p), rng.random() * p.sum(), "right"), len(p) - 1))

    def qsw(s: int) -> np.ndarray:
        return np.array([soft(th[s, w]) @ Q[s, w] for w in range(cfg.n_options)])

    s = sampler.reset(rng)
    w = cat(soft(ka[s]))
    chosen = False
    for t in range(max_steps):
        a = cat(soft(th[s, w]))
        s2, r, done, _ = sampler.step(s, a, rng)
        b = 1 / (1 + math.exp(-nu[s2, w]))
        target = r if done else r + g * ((1 - b) * qsw(s2)[w] + b * qsw(s2).max())
        Q[s, w, a] += cfg.alpha_q * (target - Q[s, w, a])
        th[s, w] += cfg.alpha_theta * (np.eye(len(th[s, w]))[a] - soft(th[s, w])) / T * Q[s, w, a]
        if not done:
            adv = qsw(s2)[w] - soft(ka[s2]) @ qsw(s2)
            b = 1 / (1 + math.exp(-nu[s2, w]))
            nu[s2, w] -= cfg.alpha_nu * b * (1 - b) * adv
        if chosen:
            ka[s] += (
                cfg.alpha_kappa
                * (np.eye(cfg.n_options)[w] - soft(ka[s]))
                / T
                * (soft(th[s, w]) @ Q[s, w])
            )
        if done or t == max_steps - 1:
            return
        chosen = rng.random() < 1 / (1 + math.exp(-nu[s2, w]))
        if chosen:
            w = cat(soft(ka[s2]))
        s = s2


def test_psi_zero_is_option_critic() -> None:
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    model = env.model()
    cfg = SOCConfig(psi=0.0, temperature=0.5)
    ours = SOCTables.initial(104, 4, cfg)
    ref = SOCTables.initial(104, 4, cfg)
    rng_a, rng_b = trial_generators(11, 2)
    rng_b = np.random.Generator(np.random.PCG64())
    rng_b.bit_generator.state = rng_a.bit_generator.state
    sampler = ModelSampler(model)
    train(ours, psi_table(0.0, 104, 4), cfg, sampler, rng_a, episodes=5, max_steps=200)
    for _ in range(5):
        naive_option_critic_episode(ref, cfg, sampler, rng_b, max_steps=200)
    for name in ("theta", "nu", "kappa", "Q"):
        np.testing.assert_allclose(getattr(ours, name), getattr(ref, name), atol=1e-12)
    assert np.abs(ours.theta).max() > 0 and np.abs(ours.nu).max() > 0


def test_psi_zero_ignores_sigma() -> None:
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    compiled = CompiledModel.from_model(env.model(), env.frozen_states)
    results = []
    for sigma_init in (0.0, 25.0):
        cfg = SOCConfig(psi=0.0, sigma_init=sigma_init)
        tables = SOCTables.initial(104, 4, cfg, trials=2)
        run_trials(tables, psi_table(0.0, 104, 4), cfg, compiled, trial_generators(3, 2), 20, 500)
        results.append(tables)
    for name in ("theta", "nu", "kappa", "Q"):
        np.testing.assert_array_equal(getattr(results[0], name), getattr(results[1], name))
    assert not np.array_equal(results[0].sigma, results[1].sigma)


def readable_and_engine(
    model,
    frozen,
    cfg: SOCConfig,
    psi: np.ndarray,
    trials: int,
    episodes: int,
    max_steps: int,
    seed: int,
) -> tuple[SOCTables, np.ndarray, SOCTables, np.ndarray]:
    tables_r = SOCTables.initial(model.n_states, model.n_actions, cfg, trials=trials)
    rngs = trial_generators(seed, trials)
    sampler = ModelSampler(model)
    metrics_r = np.stack(
        [
            train(tables_r.trial(i), psi, cfg, sampler, rngs[i], episodes, max_steps, frozen)
            for i in range(trials)
        ]
    )
    tables_e = SOCTables.initial(model.n_states, model.n_actions, cfg, trials=trials)
    metrics_e, _ = run_trials(
        tables_e,
        psi,
        cfg,
        CompiledModel.from_model(model, frozen),
        trial_generators(seed, trials),
        episodes,
        max_steps,
        workers=2,
    )
    return tables_r, metrics_r, tables_e, metrics_e


@pytest.mark.parametrize(
    "cfg",
    [
        SOCConfig(psi=0.1),
        SOCConfig(psi=0.1, bootstrap="expected", temperature=0.2, kappa_at_start=True),
        SOCConfig(psi=0.0, n_options=3, temperature=0.05, q_init=5.0, sigma_init=1.0),
        SOCConfig(psi=0.1, bootstrap="expected", sigma_target="total"),
        SOCConfig(
            psi=0.05,
            bootstrap="expected",
            sigma_target="total",
            gradient="true",
            kappa_at_start=True,
            alpha_theta=0.05,
            alpha_kappa=0.05,
        ),
    ],
    ids=["paper", "expected", "three-options", "total-sigma", "true-gradient"],
)
def test_engine_matches_readable_learner_fourrooms(cfg: SOCConfig) -> None:
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    psi = psi_table(cfg.psi, 104, cfg.n_options)
    tr, mr, te, me = readable_and_engine(env.model(), env.frozen_states, cfg, psi, 3, 12, 500, 5)
    for name in SOCTables.NAMES:
        np.testing.assert_allclose(getattr(te, name), getattr(tr, name), rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(me, mr, rtol=1e-9, atol=1e-9)
    assert me[:, :, 5].sum() > 0  # frozen cells were visited, so the reward noise was drawn


@pytest.mark.parametrize("env_id", ["FrozenLake-v1", "CliffWalking-v1", "CliffWalkingSlippery-v1"])
def test_engine_matches_readable_learner_toy_text(env_id: str) -> None:
    env = gym.make(env_id)
    model = tabular_model(env)
    cfg = SOCConfig(psi=0.05, n_options=3, temperature=0.5)
    rng = np.random.default_rng(0)
    psi = rng.uniform(0.0, 0.2, size=(model.n_states, 3))  # psi as a table over (s, w)
    tr, mr, te, me = readable_and_engine(model, None, cfg, psi, 2, 15, 100, 1)
    for name in SOCTables.NAMES:
        np.testing.assert_allclose(getattr(te, name), getattr(tr, name), rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(me, mr, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(("env_id", "episodes"), [("FrozenLake-v1", 300), ("CliffWalking-v1", 5)])
def test_readable_learner_runs_on_gym_env(env_id: str, episodes: int) -> None:
    env = gym.make(env_id)
    n_s, n_a = env.observation_space.n, env.action_space.n
    cfg = SOCConfig(psi=0.1, n_options=2)
    tables = SOCTables.initial(n_s, n_a, cfg)
    metrics = train(
        tables,
        psi_table(0.1, n_s, 2),
        cfg,
        GymSampler(env, seed=0),
        np.random.default_rng(0),
        episodes=episodes,
        max_steps=10_000,
    )
    assert metrics.shape == (episodes, 6) and np.isfinite(metrics).all()
    assert np.abs(metrics[:, 0]).sum() > 0  # some reward was seen ...
    assert np.abs(tables.Q).max() > 0 and tables.sigma.max() > 0  # ... and learned from


def test_determinism_for_a_seed() -> None:
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    compiled = CompiledModel.from_model(env.model(), env.frozen_states)
    cfg = SOCConfig(psi=0.1)

    def run(seed: int, workers: int) -> tuple[SOCTables, np.ndarray]:
        tables = SOCTables.initial(104, 4, cfg, trials=4)
        metrics, _ = run_trials(
            tables,
            psi_table(0.1, 104, 4),
            cfg,
            compiled,
            trial_generators(seed, 4),
            30,
            500,
            workers,
        )
        return tables, metrics

    (a, ma), (b, mb), (_c, mc) = run(0, 2), run(0, 1), run(1, 2)
    for name in SOCTables.NAMES:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(ma, mb)
    assert not np.array_equal(ma, mc)
    assert not np.array_equal(ma[0], ma[1])  # trials have independent streams


def test_engine_chunks_equal_one_call() -> None:
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    compiled = CompiledModel.from_model(env.model(), env.frozen_states)
    cfg = SOCConfig(psi=0.1)
    psi = psi_table(0.1, 104, 4)
    whole = SOCTables.initial(104, 4, cfg, trials=2)
    m_whole, _ = run_trials(whole, psi, cfg, compiled, trial_generators(2, 2), 40, 500)
    parts = SOCTables.initial(104, 4, cfg, trials=2)
    rngs = trial_generators(2, 2)
    m1, _ = run_trials(parts, psi, cfg, compiled, rngs, 15, 500)
    m2, _ = run_trials(parts, psi, cfg, compiled, rngs, 25, 500)
    for name in SOCTables.NAMES:
        np.testing.assert_array_equal(getattr(whole, name), getattr(parts, name))
    np.testing.assert_array_equal(m_whole, np.concatenate([m1, m2], axis=1))


def test_config_validation() -> None:
    for kwargs, message in [
        ({"n_options": 0}, "n_options must be an int >= 1, got 0"),
        ({"gamma": 1.5}, "gamma must be a finite number in [0, 1], got 1.5"),
        ({"temperature": 0.0}, "temperature must be a finite number in [1e-06, 1e+06], got 0.0"),
        ({"alpha_q": -1.0}, "alpha_q must be a finite number in [0, 1], got -1.0"),
        ({"psi": float("nan")}, "psi must be a finite number in [-1e+06, 1e+06], got nan"),
        ({"psi": 1e300}, "psi must be a finite number in [-1e+06, 1e+06], got 1e+300"),
        ({"temperature": float("inf")}, "temperature must be a finite number"),
        ({"temperature": 1e-300}, "temperature must be a finite number in [1e-06"),
        ({"q_init": float("nan")}, "q_init must be a finite number"),
        ({"alpha_q": 1e308}, "alpha_q must be a finite number in [0, 1], got 1e+308"),
        ({"gamma": "0.9"}, "gamma must be a finite number in [0, 1], got '0.9'"),
        ({"kappa_at_start": "no"}, "kappa_at_start must be true or false, got 'no'"),
        ({"bootstrap": "max"}, "bootstrap must be one of ['greedy', 'expected'], got 'max'"),
        ({"sigma_init": -1.0}, "sigma_init must be a finite number in [0, 1e+12], got -1.0"),
        ({"sigma_target": "exact"}, "sigma_target must be one of ['paper', 'total']"),
        ({"gradient": "exact"}, "gradient must be one of ['paper', 'true']"),
        ({"sigma_target": "total"}, "sigma_target='total' needs bootstrap='expected'"),
        ({"gradient": "true", "bootstrap": "expected"}, "gradient='true' needs sigma_target"),
    ]:
        with pytest.raises(ValueError) as info:
            SOCConfig(**kwargs)
        assert message in str(info.value)
    with pytest.raises(ValueError):
        psi_table(np.zeros((3, 3)), 104, 4)


def test_the_benchmarks_minimal_loop_is_the_readable_learner() -> None:
    """The benchmark's baseline, a plain loop written apart, learns the same tables as the
    readable learner from the same seed (paper settings, frozen four rooms)."""
    from safeoc.experiments.bench import minimal_loop

    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    model, cfg = env.model(), SOCConfig(psi=0.1)
    tables, steps = minimal_loop(model, cfg, trial_generators(3, 1)[0], episodes=6)
    readable = SOCTables.initial(model.n_states, model.n_actions, cfg)
    metrics = train(
        readable,
        psi_table(cfg.psi, 104, 4),
        cfg,
        ModelSampler(model),
        trial_generators(3, 1)[0],
        6,
        500,
    )
    assert steps == metrics[:, 2].sum() > 500
    for name in SOCTables.NAMES:
        np.testing.assert_allclose(tables[name], getattr(readable, name), rtol=1e-9, atol=1e-11)
