"""The paper's update directions (Theorems 2-4) computed exactly, against the true gradient.

Objective: J(Theta) = E_{z~d}[Q(z) - psi(z) sigma(z)] with d(s, w) = start(s) mu(w|s) and
sigma(z) the exact variance of return from z. With the discounted state-option occupancy
rho(z) = sum_t gamma^t Pr(Z_t = z), the arrival occupancy rho_arr(s', w) = gamma sum_{s,a}
rho(s,w) pi(a|s,w) P(s'|s,a) and the option-choice occupancy rho_choice(s) = start(s) +
sum_w rho_arr(s,w) beta(s,w), the expected directions of the theorems are

    Thm 2: g_theta[s,w,a] = rho(s,w) pi(a|s,w) (X(s,w,a) - sum_b pi(b|s,w) X(s,w,b)) / T
    Thm 3: g_nu[s,w]      = -rho_arr(s,w) beta(s,w) (1 - beta(s,w)) (A_Q(s,w) - psi A_sigma(s,w))
    Thm 4: g_kappa[s,w]   = rho_choice(s) mu(w|s) (Y(s,w) - sum_v mu(v|s) Y(s,v)) / T

with X = Q(s,w,a) - psi sigma(s,w,a) and Y = Q(s,w) - psi sigma(s,w). For psi = 0 these are
the option-critic gradient theorems, the exact gradient of E_d[Q]. The true gradient of J is
taken by automatic differentiation of the exact J (PyTorch), checked against central finite
differences in the tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safeoc.envs.model import TabularModel
from safeoc.tabular.exact import OptionPolicy, evaluate, nonterminal_P, occupancy


@dataclass(frozen=True)
class Params:
    """Tabular parameters theta (S,W,A), nu (S,W), kappa (S,W) (optionally batched)."""

    theta: np.ndarray
    nu: np.ndarray
    kappa: np.ndarray

    GROUPS = ("theta", "nu", "kappa")


def objective(
    params: Params, temperature: float, model: TabularModel, gamma: float, psi: np.ndarray
) -> np.ndarray:
    """J = sum_s start(s) sum_w mu(w|s) [Q(s,w) - psi(s,w) sigma(s,w)] (batched)."""
    policy = OptionPolicy.from_tables(params.theta, params.nu, params.kappa, temperature)
    values = evaluate(policy, model, gamma)
    inner = values.Q_sw - psi * values.sigma_sw
    return np.einsum("s,...sw,...sw->...", model.start, policy.mu, inner)


def occupancies(
    policy: OptionPolicy, model: TabularModel, gamma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rho(s,w), rho_arr(s,w) and rho_choice(s) of a single (unbatched) policy."""
    P_nt = nonterminal_P(model)
    rho = occupancy(policy, model, gamma)
    rho_arr = gamma * np.einsum("sw,swa,sat->tw", rho, policy.pi, P_nt)
    rho_choice = model.start + (rho_arr * policy.beta).sum(axis=1)
    return rho, rho_arr, rho_choice


def paper_direction(
    params: Params, temperature: float, model: TabularModel, gamma: float, psi: np.ndarray
) -> Params:
    """The expected update direction of Theorems 2, 3 and 4 (see the module docstring)."""
    T = temperature
    policy = OptionPolicy.from_tables(params.theta, params.nu, params.kappa, T)
    values = evaluate(policy, model, gamma)
    rho, rho_arr, rho_choice = occupancies(policy, model, gamma)
    X = values.Q_swa - psi[..., None] * values.sigma_swa
    g_theta = rho[..., None] * policy.pi * (X - (policy.pi * X).sum(-1, keepdims=True)) / T
    mean_q = (policy.mu * values.Q_sw).sum(-1, keepdims=True)
    mean_sigma = (policy.mu * values.sigma_sw).sum(-1, keepdims=True)
    advantage = (values.Q_sw - mean_q) - psi * (values.sigma_sw - mean_sigma)
    g_nu = -rho_arr * policy.beta * (1.0 - policy.beta) * advantage
    Y = values.Q_sw - psi * values.sigma_sw
    g_kappa = rho_choice[:, None] * policy.mu * (Y - (policy.mu * Y).sum(-1, keepdims=True)) / T
    return Params(g_theta, g_nu, g_kappa)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine similarity of two arrays (0 if either is zero)."""
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    return float(np.vdot(a, b) / (na * nb)) if na > 0 and nb > 0 else 0.0


def compare_directions(
    params: Params, temperature: float, model: TabularModel, gamma: float, psi: np.ndarray
) -> dict[str, dict[str, float]]:
    """Per parameter group: cosine of the paper's direction with the true gradient, and norms.

    Where both vectors are at round-off level (e.g. nu and kappa when all options are equal,
    so every option advantage is 0), the cosine is NaN: there is no direction to compare.
    """
    paper = paper_direction(params, temperature, model, gamma, psi)
    _, true = autodiff_gradient(params, temperature, model, gamma, psi)
    scale = max(float(np.linalg.norm(getattr(true, name))) for name in Params.GROUPS)

    def cos(name: str) -> float:
        a, b = getattr(paper, name), getattr(true, name)
        if max(np.linalg.norm(a), np.linalg.norm(b)) < 1e-9 * scale:
            return float("nan")
        return cosine(a, b)

    return {
        name: {
            "cosine": cos(name),
            "paper_norm": float(np.linalg.norm(getattr(paper, name))),
            "true_norm": float(np.linalg.norm(getattr(true, name))),
        }
        for name in Params.GROUPS
    }


def autodiff_gradient(
    params: Params, temperature: float, model: TabularModel, gamma: float, psi: np.ndarray
) -> tuple[float, Params]:
    """J and dJ/dTheta by PyTorch automatic differentiation of the exact J (float64).

    An independent implementation of the evaluator's equations (module ``exact``), written
    with torch so that the gradient is exact; the tests check it against finite differences.
    """
    import torch

    def t(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.float64))

    theta, nu, kappa = (t(getattr(params, n)).requires_grad_(True) for n in Params.GROUPS)
    P_nt, live = t(nonterminal_P(model)), t((~model.terminal).astype(float))
    r_sa = t(model.expected_reward()) * live[:, None]
    r2_sa = torch.einsum("sat,sat->sa", t(model.P), t(model.reward_mean**2 + model.reward_var))
    r2_sa = r2_sa * live[:, None]
    m_sat = t(model.reward_mean) * P_nt
    n_s, n_w = nu.shape
    n = n_s * n_w
    pi = torch.softmax(theta / temperature, dim=-1)
    beta = torch.sigmoid(nu)
    mu = torch.softmax(kappa / temperature, dim=-1)
    O = (1.0 - beta)[..., None] * torch.eye(n_w, dtype=torch.float64) + beta[..., None] * mu[
        :, None, :
    ]
    M = torch.einsum("swa,sat,twv->swtv", pi, P_nt, O).reshape(n, n)
    eye = torch.eye(n, dtype=torch.float64)
    Q_sw = torch.linalg.solve(eye - gamma * M, torch.einsum("swa,sa->sw", pi, r_sa).reshape(n))
    Q_sw = Q_sw.reshape(n_s, n_w)
    U = torch.einsum("twv,tv->tw", O, Q_sw)
    b_swa = r2_sa[:, None, :] + 2.0 * gamma * torch.einsum("sat,tw->swa", m_sat, U)
    S2_sw = torch.linalg.solve(
        eye - gamma**2 * M, torch.einsum("swa,swa->sw", pi, b_swa).reshape(n)
    )
    sigma_sw = S2_sw.reshape(n_s, n_w) - Q_sw**2
    J = torch.einsum("s,sw,sw->", t(model.start), mu, Q_sw - t(psi) * sigma_sw)
    J.backward()
    return float(J.detach()), Params(theta.grad.numpy(), nu.grad.numpy(), kappa.grad.numpy())
