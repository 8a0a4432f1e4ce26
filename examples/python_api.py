"""The Python interface, end to end in seconds: Safe-PPOC on Pendulum-v1 and tabular Safe
Option-Critic on the frozen four rooms (tiny budgets; raise them for real runs).

Run: ``python examples/python_api.py [OUT]`` (OUT: where the two runs are saved, default a
temporary folder).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from safeoc.agents import SafeOptionCritic, SafePPOC


def deep_example(out: Path) -> float:
    agent = SafePPOC("Pendulum-v1", psi=0.1, n_options=2, seed=0, n_steps=256, n_minibatches=4)
    agent.learn(512)
    agent.save(out / "pendulum")
    agent = SafePPOC.load(out / "pendulum")  # the same policy, from its run folder
    env = agent.make_env()
    obs, _ = env.reset(seed=0)
    option, total = None, 0.0
    for _ in range(200):
        action, option = agent.predict(obs, option)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        if terminated or truncated:
            break
    print(f"Safe-PPOC on Pendulum-v1 after {agent.steps_done} steps: return {total:.1f}")
    return total


def tabular_example(out: Path) -> np.ndarray:
    oc = SafeOptionCritic("safeoc/FrozenFourRooms-v0", psi=0.1, trials=2, seed=0)
    oc.learn(200)
    oc.save(out / "fourrooms")
    exact = SafeOptionCritic.load(out / "fourrooms").evaluate_exact()
    state = int(np.flatnonzero(oc.make_env().unwrapped.model().start)[0])
    action, option = oc.predict(state)
    print(
        f"Safe OC on the frozen four rooms: in state {state} option {option} takes action "
        f"{action}; exact mean return from it {exact.start_mean[0, state]:.2f}, variance "
        f"{exact.start_var[0, state]:.2f}"
    )
    return exact.start_mean


if __name__ == "__main__":
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="api-"))
    deep_example(folder)
    tabular_example(folder)
