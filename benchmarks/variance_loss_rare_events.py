"""How each variance loss fits rare-event targets, with and without the gradient-norm clip.

Run: ``python benchmarks/variance_loss_rare_events.py [--p 0.01] [--steps 2000]``. Targets
y = v(x) / p with probability p and 0 otherwise, so E[y | x] = v(x) = 10^(3x - 3) from 0.001
to 1, as a near-deterministic policy with rare penalties gives (RiskyHopper-v0 in the critic
loss study); a 2x64 tanh network with a softplus head (as Safe-PPOC's variance head) is fitted
by each loss of ``ppoc.variance_loss`` with Adam (lr 1e-3, 64 rows a step), once with the
gradient clipped to norm 0.5 (Safe-PPOC's default ``max_grad_norm``) and once without. Prints
sigma / E[y] at 11 points of x (v = 0.001 ... 1).
"""

from __future__ import annotations

import argparse

import torch

from safeoc.deep.ppoc import variance_loss


def fitted_over_mean(loss: str, clip: bool, p: float, steps: int, seed: int = 0) -> torch.Tensor:
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh()
    )
    net.append(torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(steps):
        x = torch.rand(64, 1, generator=g)
        v = 10 ** (3 * x[:, 0] - 3)
        y = v / p * (torch.rand(64, generator=g) < p).float()
        opt.zero_grad()
        variance_loss(torch.nn.functional.softplus(net(x)[:, 0]), y, loss, 0.5).backward()
        if clip:
            torch.nn.utils.clip_grad_norm_(net.parameters(), 0.5)
        opt.step()
    x = torch.linspace(0, 1, 11)[:, None]
    with torch.no_grad():
        return torch.nn.functional.softplus(net(x)[:, 0]) / 10 ** (3 * x[:, 0] - 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=float, default=0.01, help="probability of an event")
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for loss in ("mse", "gamma", "beta-nll"):
        for clip in (True, False):
            ratio = fitted_over_mean(loss, clip, args.p, args.steps)
            cells = " ".join(f"{r:.2g}" for r in ratio.tolist())
            print(f"{loss:9s} clip={clip!s:5s} sigma/E[y] at v = 0.001 ... 1: {cells}", flush=True)


if __name__ == "__main__":
    main()
