"""Safe-PPOC's training speed on MinAtar against Stable-Baselines3 PPO with the same CNN.

Run: ``python benchmarks/minatar_speed.py [--env MinAtar/Breakout-v1] [--updates 10]
[--network cnn|cnn-shared]``. Three
whole processes, one after the other, each on one thread, each timed from its start (imports
included) to its end:

- safeoc: ``safeoc train deep --env ENV --psi 0.1 --options 2`` (a 1M-step run: the compiled
  update; the cnn trunks, chosen by the image observation), stopped after ``--updates``
  updates of 2048 steps;
- Stable-Baselines3 PPO with the same rollout and update settings (1 environment, 2048 steps,
  10 epochs, minibatches of 64) and MinAtar's network as its features extractor (a 3 x 3
  convolution of 16 channels, then 128 units), one for the policy and one for the value, as
  safeoc's cnn trunks are apart (one for both with ``--network cnn-shared``), for the same
  number of steps;
- the raw environment, stepped with random actions for the same number of steps.

``--plan``: both with the MinAtar plan's settings instead (docs/deep.md: 8 environments x 128
steps per rollout, 3 epochs, 4 minibatches of 256, action entropy 0.01), ``--updates`` rollouts
of 1,024 steps.

``--marginal``: safeoc and Stable-Baselines3 each run twice more, for ``--updates`` and three
times as many updates, alternating; the marginal rate (the extra steps over the extra seconds)
leaves out what a run pays once (imports, environments, the first update's compilation), so
it is the rate of a long run such as the plan's 2M steps, and the ratio of marginal rates is
the ratio a long run approaches.

Prints the wall time and steps/s of each and the ratios; the last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BATCH = 2048


PLAN = {"num_envs": 8, "n_steps": 128, "n_epochs": 3, "n_minibatches": 4, "ent_coef": 0.01}


def sb3_worker(env_id: str, steps: int, shared: bool, plan: bool) -> None:
    import gymnasium as gym
    import minatar.gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    torch.set_num_threads(1)
    minatar.gym.register_envs()

    class MinAtarNet(BaseFeaturesExtractor):
        def __init__(self, space: gym.spaces.Box) -> None:
            super().__init__(space, features_dim=128)
            h, w, c = space.shape
            self.conv = torch.nn.Conv2d(c, 16, 3)
            self.fc = torch.nn.Linear(16 * (h - 2) * (w - 2), 128)

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            x = torch.relu(self.conv(obs.float().permute(0, 3, 1, 2)))
            return torch.relu(self.fc(x.flatten(1)))

    from stable_baselines3.common.vec_env import DummyVecEnv

    n = PLAN["num_envs"] if plan else 1
    rollout = PLAN["n_steps"] if plan else BATCH
    model = PPO(
        "MlpPolicy",
        DummyVecEnv([lambda: gym.make(env_id)] * n),
        n_steps=rollout,
        batch_size=n * rollout // PLAN["n_minibatches"] if plan else 64,
        n_epochs=PLAN["n_epochs"] if plan else 10,
        ent_coef=PLAN["ent_coef"] if plan else 0.0,
        learning_rate=3e-4,
        policy_kwargs={
            "features_extractor_class": MinAtarNet,
            "share_features_extractor": shared,
            "net_arch": [],
        },
        device="cpu",
        seed=0,
        verbose=0,
    )
    model.learn(steps)


def raw_worker(env_id: str, steps: int) -> None:
    import gymnasium as gym
    import minatar.gym

    minatar.gym.register_envs()
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()


def timed(command: list[str]) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def safeoc_command(env_id: str, updates: int, network: str, plan: bool) -> list[str]:
    command = [sys.executable, "-m", "safeoc.cli", "train", "deep", "--env", env_id]
    command += ["--psi", "0.1", "--options", "2", "--max-updates", str(updates)]
    command += ["--network", network, "--no-progress"]
    if plan:
        command += ["--num-envs", "8", "--n-steps", "128", "--epochs", "3"]
        command += ["--minibatches", "4", "--ent-coef", "0.01", "--steps", "2000000"]
    return command


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="MinAtar/Breakout-v1")
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--network", choices=["cnn", "cnn-shared"], default="cnn")
    parser.add_argument("--plan", action="store_true", help="the MinAtar plan's settings")
    parser.add_argument("--marginal", action="store_true", help="also the marginal rates")
    parser.add_argument("--worker", choices=["sb3", "raw"], help=argparse.SUPPRESS)
    parser.add_argument("--steps", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker == "sb3":
        sb3_worker(args.env, args.steps, args.network == "cnn-shared", args.plan)
        return
    if args.worker == "raw":
        raw_worker(args.env, args.steps)
        return
    per_update = PLAN["num_envs"] * PLAN["n_steps"] if args.plan else BATCH

    def run_both(updates: int) -> tuple[float, float]:
        steps = updates * per_update
        me = [sys.executable, __file__, "--env", args.env, "--steps", str(steps)]
        me += ["--network", args.network] + (["--plan"] if args.plan else [])
        with tempfile.TemporaryDirectory() as tmp:
            command = safeoc_command(args.env, updates, args.network, args.plan)
            ours = timed([*command, "--out", str(Path(tmp) / "run")])
        return ours, timed([*me, "--worker", "sb3"])

    steps = args.updates * per_update
    ours, theirs = run_both(args.updates)
    me = [sys.executable, __file__, "--env", args.env, "--steps", str(steps), "--worker", "raw"]
    raw = timed(me)
    result = {
        "env": args.env,
        "steps": steps,
        "network": args.network,
        "plan_settings": args.plan,
        "safeoc_process_s": round(ours, 2),
        "sb3_process_s": round(theirs, 2),
        "raw_env_process_s": round(raw, 2),
        "ratio_safeoc_over_sb3": round(theirs / ours, 3),
        "threads": 1,
    }
    print(
        f"safeoc train deep ({args.network}, compiled): {ours:.1f} s, {steps / ours:,.0f} steps/s"
    )
    print(f"Stable-Baselines3 PPO, same CNN: {theirs:.1f} s, {steps / theirs:,.0f} steps/s")
    print(f"raw {args.env} stepping, random actions: {raw:.1f} s, {steps / raw:,.0f} steps/s")
    print(f"ratio: {theirs / ours:.2f}x Stable-Baselines3")
    if args.marginal:
        ours_long, theirs_long = run_both(3 * args.updates)
        extra = 2 * steps
        rates = {"safeoc": extra / (ours_long - ours), "sb3": extra / (theirs_long - theirs)}
        print(
            f"{3 * steps:,} steps: safeoc {ours_long:.1f} s, Stable-Baselines3 {theirs_long:.1f} s"
        )
        print(
            f"marginal: safeoc {rates['safeoc']:,.0f} steps/s, Stable-Baselines3 "
            f"{rates['sb3']:,.0f} steps/s, ratio {rates['safeoc'] / rates['sb3']:.2f}x"
        )
        result |= {
            "safeoc_long_process_s": round(ours_long, 2),
            "sb3_long_process_s": round(theirs_long, 2),
            "safeoc_marginal_steps_per_s": round(rates["safeoc"]),
            "sb3_marginal_steps_per_s": round(rates["sb3"]),
            "marginal_ratio": round(rates["safeoc"] / rates["sb3"], 3),
        }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
