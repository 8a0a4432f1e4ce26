"""Raw steps per second of the continuous four rooms against the discrete one, and the card's
picture (docs/images/point_fourrooms.png).

    python benchmarks/point_fourrooms.py [--steps N] [--picture docs/images/point_fourrooms.png]

Both environments step with fixed random actions (drawn before timing), reset when an episode
ends, in the same process; the ratio is continuous / discrete.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import safeoc  # noqa: F401  (registers the environments)
from safeoc.plotting.grid import save_point_paths


def steps_per_second(env_id: str, actions: np.ndarray) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def random_paths(n: int, steps: int, seed: int) -> list[np.ndarray]:
    """Positions of ``n`` episodes under a force that turns slowly at random."""
    env, rng, paths = gym.make("safeoc/PointFourRooms-v0"), np.random.default_rng(seed), []
    for k in range(n):
        env.reset(seed=seed + k)
        force, path = rng.uniform(-1, 1, 2), [env.unwrapped.state[:2].copy()]
        for _ in range(steps):
            force = np.clip(force + 0.3 * rng.standard_normal(2), -1, 1)
            _, _, term, trunc, _ = env.step(force)
            path.append(env.unwrapped.state[:2].copy())
            if term or trunc:
                break
        paths.append(np.array(path))
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--picture", default="docs/images/point_fourrooms.png")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    point = steps_per_second("safeoc/PointFourRooms-v0", rng.uniform(-1, 1, (args.steps, 2)))
    grid = steps_per_second("safeoc/FrozenFourRooms-v0", rng.integers(0, 4, args.steps))
    print(f"PointFourRooms-v0: {point:,.0f} steps/s; FrozenFourRooms-v0: {grid:,.0f} steps/s")
    print(f"ratio continuous / discrete: {point / grid:.2f}")
    base = gym.make("safeoc/PointFourRooms-v0").unwrapped
    title = "four random-force episodes"
    panels = {title: [(p, None) for p in random_paths(4, 400, 3)]}
    save_point_paths(args.picture, base.grid, base.goal_state, panels)
    print(f"wrote {args.picture}")


if __name__ == "__main__":
    main()
