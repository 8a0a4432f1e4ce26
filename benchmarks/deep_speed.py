"""Environment steps per second of Safe-PPOC training against Stable-Baselines3 PPO.

Run: ``python benchmarks/deep_speed.py [--env Hopper-v5] [--steps 20480]``. Both train with
the same rollout and update settings (1 environment, 2048 steps per rollout, 10 epochs,
minibatches of 64, 2x64 tanh networks, observation normalisation) on one thread, in this
process, one after the other; the first rollout-and-update of each is a warm-up and is not
timed. Prints both rates, the ratio and a last line of JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def safeoc_rate(env: str, steps: int, psi: float, options: int, compile: bool) -> float:
    from safeoc.deep.ppoc import PPOCConfig, SafePPOC

    cfg = PPOCConfig(env=env, psi=psi, n_options=options, total_steps=steps + 2048, compile=compile)
    agent = SafePPOC(cfg)
    agent.learn(agent.collect())  # warm-up
    start, done = time.perf_counter(), 0
    while done < steps:
        agent.learn(agent.collect())
        done += cfg.batch_size
    return done / (time.perf_counter() - start)


def sb3_rate(env: str, steps: int) -> float:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(
        DummyVecEnv([lambda: gym.make(env)]), norm_obs=True, norm_reward=True, clip_obs=5.0
    )
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=2048,
        batch_size=64,
        n_epochs=10,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        ent_coef=0.0,
        policy_kwargs={
            "net_arch": {"pi": [64, 64], "vf": [64, 64]},
            "activation_fn": torch.nn.Tanh,
        },
        device="cpu",
        seed=0,
        verbose=0,
    )
    model.learn(2048)  # warm-up
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=20480)
    parser.add_argument("--psi", type=float, default=0.1)
    parser.add_argument("--options", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    label = f"safeoc Safe-PPOC ({args.options} options, psi {args.psi})"
    eager = safeoc_rate(args.env, args.steps, args.psi, args.options, compile=False)
    print(f"{label}: {eager:,.0f} steps/s")
    compiled = safeoc_rate(args.env, args.steps, args.psi, args.options, compile=True)
    print(f"{label}, compile=True: {compiled:,.0f} steps/s")
    theirs = sb3_rate(args.env, args.steps)
    print(f"Stable-Baselines3 PPO: {theirs:,.0f} steps/s")
    print(f"ratio: {eager / theirs:.2f}x (eager), {compiled / theirs:.2f}x (compile=True)")
    result = {
        "safeoc_steps_per_s": round(eager, 1),
        "safeoc_compiled_steps_per_s": round(compiled, 1),
        "sb3_steps_per_s": round(theirs, 1),
        "ratio": round(eager / theirs, 3),
        "ratio_compiled": round(compiled / theirs, 3),
        "env": args.env,
        "threads": 1,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
