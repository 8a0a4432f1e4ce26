"""How often an exact variance critic passes the oracle's factor-2 test, given M roll-outs.

Run: ``python benchmarks/oracle_noise.py [--states 100000] [--seed 0]``. ``safeoc check-critic``
compares a variance head with the Monte Carlo variance of M returns per state and calls the
head calibrated when at least 70% of the states are within a factor 2. Even a head equal to the
true variance misses that band wherever the MC variance itself is off by more than 2x, which
depends on M and on the tails of the return. For returns of known variance (normal, Student t
with 5 degrees of freedom, exponential, a Bernoulli(0.1) reward, lognormal with sigma 1) and
M in {20, 50, 200} this prints, through the oracle's own functions (``returns.sample_moments``,
``critic_check.estimator_summary``):

- ``true rel SE``: std of the MC variance over its true value, over the simulated states;
- ``estimated rel SE``: the median of the oracle's estimate of it (``se_var / mc_var``, what a
  check reports as ``mc_variance_relative_se_median``);
- ``exact head within x2``: the share of states where the true variance is within a factor 2
  of the MC variance (the best any head can score at this M), and ``its median ratio``: the
  median of true variance / MC variance, what the check's median ratio reads for an exact head
  (above 1 where the MC variance is skewed low);
- ``bootstrap estimate``: the same share estimated from each state's M returns alone (200
  states, 500 resamples each), to show whether the roll-outs can tell it.

The last line is JSON with every row.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

import numpy as np

from safeoc.experiments.critic_check import FACTOR, estimator_summary
from safeoc.returns import sample_moments

Draw = Callable[[np.random.Generator, tuple[int, int]], np.ndarray]

FAMILIES: dict[str, tuple[Draw, float]] = {
    "normal": (lambda g, shape: g.normal(size=shape), 1.0),
    "student t5": (lambda g, shape: g.standard_t(5, size=shape), 5.0 / 3.0),
    "exponential": (lambda g, shape: g.exponential(size=shape), 1.0),
    "bernoulli 0.1": (lambda g, shape: (g.random(shape) < 0.1).astype(np.float64), 0.09),
    "lognormal 1": (lambda g, shape: g.lognormal(0.0, 1.0, size=shape), (np.e - 1.0) * np.e),
}


def bootstrap_share(returns: np.ndarray, g: np.random.Generator, resamples: int) -> float:
    """Mean over states of the share of bootstrap resamples whose variance is within a factor 2
    of the state's MC variance (states and resamples of variance 0 left out)."""
    _, var, _, _ = sample_moments(returns)
    shares = []
    for row, v in zip(returns, var, strict=True):
        if v == 0:
            continue
        picks = row[g.integers(0, row.size, size=(resamples, row.size))]
        _, boot, _, _ = sample_moments(picks)
        ratio = v / boot[boot > 0]
        shares.append(np.mean((ratio >= 1 / FACTOR) & (ratio <= FACTOR)))
    return float(np.mean(shares))


def family_row(name: str, m: int, states: int, g: np.random.Generator) -> dict[str, float]:
    draw, true_var = FAMILIES[name]
    _, var, _, se_var = sample_moments(draw(g, (states, m)))
    positive = var > 0
    exact = estimator_summary(np.full(var.shape, true_var), var)
    return {
        "family": name,
        "M": m,
        "true_rel_se": float(np.std(var) / true_var),
        "estimated_rel_se": float(np.median(se_var[positive] / var[positive])),
        "exact_within_x2": exact["within_factor_2"],
        "exact_median_ratio": exact["median_ratio"],
        "bootstrap_within_x2": bootstrap_share(draw(g, (200, m)), g, 500),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    g = np.random.default_rng(args.seed)
    rows = [family_row(name, m, args.states, g) for name in FAMILIES for m in (20, 50, 200)]
    print(
        f"{'returns':<14} {'M':>4} {'true rel SE':>11} {'estimated rel SE':>16} "
        f"{'exact head within x2':>20} {'its median ratio':>16} {'bootstrap estimate':>18}"
    )
    for r in rows:
        print(
            f"{r['family']:<14} {r['M']:>4} {r['true_rel_se']:>11.2f} "
            f"{r['estimated_rel_se']:>16.2f} {100 * r['exact_within_x2']:>19.1f}% "
            f"{r['exact_median_ratio']:>16.2f} {100 * r['bootstrap_within_x2']:>17.1f}%"
        )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
