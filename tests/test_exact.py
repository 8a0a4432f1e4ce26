"""The exact evaluator: hand-solved cases, Monte Carlo, Theorem 1, TD convergence, gradients."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import safeoc  # noqa: F401
from safeoc.envs.model import TabularModel, random_model
from safeoc.tabular.engine import CompiledModel, run_trials
from safeoc.tabular.exact import (
    DELTA_FORMS,
    OptionPolicy,
    episode_visits,
    evaluate,
    occupancy,
    variance_fixed_point,
)
from safeoc.tabular.gradients import (
    Params,
    autodiff_gradient,
    cosine,
    objective,
    paper_direction,
)
from safeoc.tabular.montecarlo import monte_carlo
from safeoc.tabular.soc import SOCConfig, SOCTables, psi_table, trial_generators


def one_option_policy(n_s: int, n_a: int) -> OptionPolicy:
    return OptionPolicy(
        pi=np.full((n_s, 1, n_a), 1.0 / n_a), beta=np.zeros((n_s, 1)), mu=np.ones((n_s, 1))
    )


def noisy_chain(p: float, m: float, v: float) -> TabularModel:
    """State 0 -> terminal state 1 w.p. p with reward ~ N(m, v); else stays in 0 with reward 0."""
    P = np.zeros((2, 1, 2))
    P[0, 0] = [1 - p, p]
    P[1, 0, 1] = 1.0
    mean = np.zeros_like(P)
    var = np.zeros_like(P)
    mean[0, 0, 1], var[0, 0, 1] = m, v
    return TabularModel(
        P=P,
        reward_mean=mean,
        reward_var=var,
        terminal=np.array([False, True]),
        start=np.array([1.0, 0.0]),
    )


def finite_difference_gradient(
    params: Params,
    temperature: float,
    model: TabularModel,
    gamma: float,
    psi: np.ndarray,
    eps: float = 1e-5,
    batch: int = 64,
) -> Params:
    """dJ/dTheta by central differences of the exact J, ``batch`` perturbations at a time."""
    flat = np.concatenate([params.theta.ravel(), params.nu.ravel(), params.kappa.ravel()])
    sizes = [params.theta.size, params.nu.size, params.kappa.size]
    shapes = [params.theta.shape, params.nu.shape, params.kappa.shape]
    grad = np.empty_like(flat)
    for lo in range(0, flat.size, batch):
        idx = np.arange(lo, min(lo + batch, flat.size))
        both = np.repeat(flat[None, :], 2 * len(idx), axis=0)
        both[np.arange(len(idx)), idx] += eps
        both[len(idx) + np.arange(len(idx)), idx] -= eps
        parts = np.split(both, np.cumsum(sizes)[:-1], axis=1)
        batched = Params(*(p.reshape(-1, *shape) for p, shape in zip(parts, shapes, strict=True)))
        J = objective(batched, temperature, model, gamma, psi)
        grad[idx] = (J[: len(idx)] - J[len(idx) :]) / (2.0 * eps)
    pieces = np.split(grad, np.cumsum(sizes)[:-1])
    return Params(*(p.reshape(shape) for p, shape in zip(pieces, shapes, strict=True)))


def test_noisy_two_state_chain_by_hand() -> None:
    p, m, v, g = 0.3, 5.0, 4.0, 0.9
    values = evaluate(one_option_policy(2, 1), noisy_chain(p, m, v), g)
    # Q = p m + (1-p) g Q;  E[G^2] = p (m^2 + v) + (1-p) g^2 E[G^2].
    q = p * m / (1 - g * (1 - p))
    second = p * (m * m + v) / (1 - g * g * (1 - p))
    assert values.Q_sw[0, 0] == pytest.approx(q)
    assert values.start_var[0] == pytest.approx(second - q * q)
    assert values.sigma_swa[0, 0, 0] == pytest.approx(second - q * q)
    assert values.start_mean[1] == 0.0 and values.start_var[1] == 0.0
    # Lemma 1's form keeps only the reward variance: [p(m^2+v) - p^2 m^2] / (1 - g^2 (1-p)).
    lemma1 = variance_fixed_point(one_option_policy(2, 1), noisy_chain(p, m, v), g, "lemma1")
    assert lemma1[0, 0, 0] == pytest.approx(
        (p * (m * m + v) - (p * m) ** 2) / (1 - g * g * (1 - p))
    )
    assert lemma1[0, 0, 0] != pytest.approx(second - q * q)


def test_the_visits_of_episodes_cut_by_a_time_limit_by_hand() -> None:
    # The chain stays in state 0 with probability q = 1 - p each step: it is still running at
    # step t with probability q^t, so T steps hold sum_{t<T} q^t = (1 - q^T) / p of them and
    # sum_{t=1}^{T} q^t = q (1 - q^T) / p arrivals in state 0 (the start is not an arrival);
    # uncut, 1 / p and q / p.
    p, T = 0.3, 7
    q = 1 - p
    policy, model = one_option_policy(2, 1), noisy_chain(p, 5.0, 4.0)
    arrivals, steps = episode_visits(policy, model, T)
    assert steps == pytest.approx((1 - q**T) / p)
    assert arrivals[0] == pytest.approx(q * (1 - q**T) / p) and arrivals[1] == 0.0
    arrivals, steps = episode_visits(policy, model, None)
    assert steps == pytest.approx(1 / p) and arrivals[0] == pytest.approx(q / p)
    assert episode_visits(policy, model, 5000)[1] == pytest.approx(1 / p)


def test_two_options_law_of_total_variance_by_hand() -> None:
    # One state, two options that each end the episode at once: option 0 pays N(1, 1), option 1
    # pays N(3, 4); mu = (1/2, 1/2). Variance from the start: E[var] + Var[mean] = 2.5 + 1.
    P = np.zeros((2, 2, 2))
    P[0, :, 1] = 1.0
    P[1, :, 1] = 1.0
    mean = np.zeros_like(P)
    var = np.zeros_like(P)
    mean[0, 0, 1], var[0, 0, 1] = 1.0, 1.0
    mean[0, 1, 1], var[0, 1, 1] = 3.0, 4.0
    model = TabularModel(
        P=P,
        reward_mean=mean,
        reward_var=var,
        terminal=np.array([False, True]),
        start=np.array([1.0, 0.0]),
    )
    pi = np.zeros((2, 2, 2))
    pi[:, 0, 0] = 1.0  # option 0 always takes action 0
    pi[:, 1, 1] = 1.0
    policy = OptionPolicy(pi=pi, beta=np.full((2, 2), 0.5), mu=np.full((2, 2), 0.5))
    values = evaluate(policy, model, 0.9)
    assert values.Q_sw[0] == pytest.approx([1.0, 3.0])
    assert values.sigma_sw[0] == pytest.approx([1.0, 4.0])
    assert values.start_mean[0] == pytest.approx(2.0)
    assert values.start_var[0] == pytest.approx(2.5 + 1.0)


def random_policy(
    rng: np.random.Generator, n_s: int, n_w: int, n_a: int, batch: int = 2, scale: float = 1.0
) -> OptionPolicy:
    return OptionPolicy.from_tables(
        rng.normal(size=(batch, n_s, n_w, n_a)) * scale,
        rng.normal(size=(batch, n_s, n_w)),
        rng.normal(size=(batch, n_s, n_w)),
        0.5,
    )


def assert_monte_carlo_agrees(
    policy: OptionPolicy, model: TabularModel, gamma: float, n: int, starts: np.ndarray
) -> None:
    exact = evaluate(policy, model, gamma)
    mc = monte_carlo(policy, model, gamma, n_rollouts=n, seed=3, starts=starts)
    z_mean = (mc.mean[:, starts] - exact.start_mean[:, starts]) / mc.se_mean[:, starts]
    z_var = (mc.var[:, starts] - exact.start_var[:, starts]) / mc.se_var[:, starts]
    # Two-sided 99.9% normal bounds, Bonferroni over every (trial, start) pair.
    bound = 3.29 + 0.5 * np.log(z_mean.size)
    assert np.abs(z_mean).max() < bound, z_mean
    assert np.abs(z_var).max() < bound, z_var
    assert np.abs(z_mean).mean() < 1.2 and np.abs(z_var).mean() < 1.2  # E|Z| = 0.8


def test_exact_matches_monte_carlo_on_random_mdps() -> None:
    rng = np.random.default_rng(0)
    model = random_model(7, 3, rng, n_terminal=2, reward_std=2.0)
    policy = random_policy(rng, 7, 2, 3, batch=3)
    assert_monte_carlo_agrees(policy, model, 0.9, 4000, np.arange(5))


def test_exact_matches_monte_carlo_on_frozen_four_rooms() -> None:
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    rng = np.random.default_rng(1)
    policy = random_policy(rng, 104, 4, 4, batch=2, scale=3.0)
    starts = np.array([0, 10, 20, 33, 45, 70, 90, 103])
    assert_monte_carlo_agrees(policy, env.model(), 0.99, 1500, starts)


def test_sampled_delta_makes_theorem1_exact() -> None:
    env = gym.make("safeoc/FrozenFourRooms-v0").unwrapped
    model = env.model()
    policy = random_policy(np.random.default_rng(2), 104, 4, 4, batch=1)
    exact = evaluate(policy, model, 0.99).sigma_swa
    forms = {form: variance_fixed_point(policy, model, 0.99, form) for form in DELTA_FORMS}
    scale = exact.max()
    assert np.abs(forms["sampled"] - exact).max() < 1e-9 * scale
    assert np.abs(forms["lemma1"] - exact).max() > 0.1 * scale
    assert np.abs(forms["algorithm1"] - exact).max() > 0.05 * scale


def test_forms_agree_without_randomness_in_the_next_state() -> None:
    # A deterministic one-option chain with a noisy reward: every form of delta is exact.
    model = noisy_chain(1.0, 2.0, 9.0)
    policy = one_option_policy(2, 1)
    exact = evaluate(policy, model, 0.9).sigma_swa
    for form in DELTA_FORMS:
        np.testing.assert_allclose(variance_fixed_point(policy, model, 0.9, form), exact)
    assert exact[0, 0, 0] == pytest.approx(9.0)


def weighted_relative_error(estimate: np.ndarray, truth: np.ndarray, weight: np.ndarray) -> float:
    """sum w |estimate - truth| / sum w |truth|."""
    return float((weight * np.abs(estimate - truth)).sum() / (weight * np.abs(truth)).sum())


def td_learned_tables(sigma_target: str) -> tuple[SOCTables, OptionPolicy, TabularModel]:
    """Q and sigma learned by TD for a fixed random policy on a random MDP (see the tests)."""
    rng = np.random.default_rng(4)
    model = random_model(6, 2, rng, n_terminal=1, reward_std=0.5)
    cfg = SOCConfig(
        n_options=2,
        gamma=0.9,
        temperature=1.0,
        alpha_q=0.02,
        alpha_sigma=0.01,
        alpha_theta=0.0,
        alpha_nu=0.0,
        alpha_kappa=0.0,
        bootstrap="expected",
        sigma_target=sigma_target,
    )
    tables = SOCTables.initial(6, 2, cfg, trials=8)
    tables.theta[:] = rng.normal(size=(6, 2, 2)) * 2
    tables.nu[:] = rng.normal(size=(6, 2))
    tables.kappa[:] = rng.normal(size=(6, 2)) * 2
    policy = OptionPolicy.from_tables(tables.theta[0], tables.nu[0], tables.kappa[0], 1.0)
    _, steps = run_trials(
        tables,
        psi_table(0.0, 6, 2),
        cfg,
        CompiledModel.from_model(model),
        trial_generators(0, 8),
        20000,
        1000,
    )
    assert steps > 1_000_000
    return tables, policy, model


def test_td_sigma_with_total_target_converges_to_true_variance() -> None:
    # As below, with the law-of-total-variance target: sigma learns the exact variance.
    tables, policy, model = td_learned_tables("total")
    exact = evaluate(policy, model, 0.9)
    visits = occupancy(policy, model, 1.0)[..., None] * policy.pi
    err = weighted_relative_error(tables.sigma.mean(axis=0), exact.sigma_swa, visits)
    assert err < 0.03, err


def test_td_sigma_converges_to_algorithm1_fixed_point() -> None:
    # A fixed policy (policy step sizes 0), the on-policy bootstrap and constant critic steps
    # 0.02 / 0.01: after 20,000 episodes x 8 trials (1.5M steps), the trial-averaged Q is within
    # 5% and sigma within 3% of the exact fixed points (measured: 2.4% and 0.55%), in relative
    # error weighted by expected visits (rarely visited entries keep the noise of a constant
    # step size).
    tables, policy, model = td_learned_tables("paper")
    exact = evaluate(policy, model, 0.9)
    target = variance_fixed_point(policy, model, 0.9, "algorithm1")
    visits = occupancy(policy, model, 1.0)[..., None] * policy.pi
    q_err = weighted_relative_error(tables.Q.mean(axis=0), exact.Q_swa, visits)
    sigma_err = weighted_relative_error(tables.sigma.mean(axis=0), target, visits)
    gap = weighted_relative_error(exact.sigma_swa, target, visits)
    assert q_err < 0.05 and sigma_err < 0.03
    # ... and that fixed point is not the true variance (gap 8.4%, far above the error).
    assert gap > 5 * sigma_err


def test_autodiff_gradient_matches_finite_differences() -> None:
    rng = np.random.default_rng(5)
    model = random_model(6, 3, rng)
    params = Params(rng.normal(size=(6, 2, 3)), rng.normal(size=(6, 2)), rng.normal(size=(6, 2)))
    psi = psi_table(0.3, 6, 2)
    J, grad = autodiff_gradient(params, 0.7, model, 0.9, psi)
    assert pytest.approx(float(objective(params, 0.7, model, 0.9, psi)), rel=1e-12) == J
    fd = finite_difference_gradient(params, 0.7, model, 0.9, psi)
    for name in Params.GROUPS:
        np.testing.assert_allclose(getattr(grad, name), getattr(fd, name), atol=1e-8)


@pytest.mark.parametrize("psi", [0.0, 0.3])
def test_paper_direction_is_the_gradient_only_without_penalty(psi: float) -> None:
    rng = np.random.default_rng(6)
    model = random_model(6, 3, rng, reward_std=3.0)
    params = Params(rng.normal(size=(6, 2, 3)), rng.normal(size=(6, 2)), rng.normal(size=(6, 2)))
    table = psi_table(psi, 6, 2)
    paper = paper_direction(params, 0.7, model, 0.9, table)
    _, true = autodiff_gradient(params, 0.7, model, 0.9, table)
    for name in Params.GROUPS:
        c = cosine(getattr(paper, name), getattr(true, name))
        if psi == 0.0:
            np.testing.assert_allclose(getattr(paper, name), getattr(true, name), atol=1e-10)
        else:
            assert c < 0.999, f"{name}: the penalised direction should differ from the gradient"


def test_true_gradient_updates_follow_the_gradient_in_expectation() -> None:
    # Critics fixed at their exact values (critic steps 0) and tiny actor steps, so the policy
    # barely moves: the mean update per episode, divided by the step size, estimates the
    # expected update direction. With gradient="true" it must be dJ/dTheta (autodiff of the
    # exact J); the paper's online update is another vector (norm 1.4-1.7x here).
    rng = np.random.default_rng(7)
    n_s, n_w, n_a, gamma, psi, eps = 5, 2, 2, 0.9, 0.3, 1e-9
    model = random_model(n_s, n_a, rng, n_terminal=1, reward_std=2.0)
    start = Params(
        rng.normal(size=(n_s, n_w, n_a)), rng.normal(size=(n_s, n_w)), rng.normal(size=(n_s, n_w))
    )
    exact = evaluate(
        OptionPolicy.from_tables(start.theta, start.nu, start.kappa, 1.0), model, gamma
    )
    _, true = autodiff_gradient(start, 1.0, model, gamma, psi_table(psi, n_s, n_w))
    trials, episodes = 8, 25000
    ratios = {}
    for gradient in ("true", "paper"):
        cfg = SOCConfig(
            n_options=n_w,
            gamma=gamma,
            temperature=1.0,
            alpha_q=0.0,
            alpha_sigma=0.0,
            alpha_theta=eps,
            alpha_nu=eps,
            alpha_kappa=eps,
            psi=psi,
            bootstrap="expected",
            sigma_target="total",
            gradient=gradient,
            kappa_at_start=True,
        )
        tables = SOCTables.initial(n_s, n_a, cfg, trials=trials)
        tables.theta[:], tables.nu[:], tables.kappa[:] = start.theta, start.nu, start.kappa
        tables.Q[:], tables.sigma[:] = exact.Q_swa, exact.sigma_swa
        run_trials(
            tables,
            psi_table(psi, n_s, n_w),
            cfg,
            CompiledModel.from_model(model),
            trial_generators(0, trials),
            episodes,
            10_000,
        )
        for name in Params.GROUPS:
            update = (getattr(tables, name).mean(axis=0) - getattr(start, name)) / (eps * episodes)
            ratios[gradient, name] = (
                cosine(update, getattr(true, name)),
                np.linalg.norm(update) / np.linalg.norm(getattr(true, name)),
            )
    for name in Params.GROUPS:
        c, norm_ratio = ratios["true", name]
        assert c > 0.9995 and abs(norm_ratio - 1.0) < 0.02, (name, c, norm_ratio)
        assert abs(ratios["paper", name][1] - 1.0) > 0.2
