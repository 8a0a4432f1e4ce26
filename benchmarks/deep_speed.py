"""Safe-PPOC's training speed against Stable-Baselines3 PPO and raw environment stepping.

Run: ``python benchmarks/deep_speed.py [--env Hopper-v5] [--updates 20] [--short]``. Three whole
processes, one after the other, each on one thread, each timed from its start (imports
included) to its end:

- safeoc: the default command ``safeoc train deep --env ENV --psi 0.1 --options 2`` (a 1M-step
  run, so the default compiled update), stopped after ``--updates`` updates of 2048 steps;
- Stable-Baselines3 PPO with the same rollout and update settings (1 environment, 2048 steps
  per rollout, 10 epochs, minibatches of 64, 2x64 tanh networks, observation and reward
  normalisation), for the same number of steps;
- the raw environment, stepped with random actions for the same number of steps.

``--variance-target td`` (or another target) passes that target to safeoc, to compare the
speed of two targets run by run.

``--short``: safeoc runs a default run of exactly ``--updates`` x 2048 steps instead (40,960 at
the default 20: the compile threshold, so the compiled update), the run a user tries first.

``--compiler aot`` passes ``--compiler aot`` to safeoc (the update compiled ahead of time into a
cached package, instead of ``torch.compile`` in every process). ``--cold`` gives safeoc's process
a fresh, empty compile cache (``TORCHINDUCTOR_CACHE_DIR`` in a temporary folder): the first run
on a new machine.

Prints the wall time and steps/s of each, safeoc's steady rate (updates after the first, from
its log) and its first update (which holds any compilation), the share of safeoc's time in
rollouts and in updates, the ratios, and each process's fixed cost: its wall time minus the
time inside its training loop (safeoc: the logged rollout and update seconds; SB3: ``learn``),
which is start-up (imports, environment, model) and teardown. The last line is JSON.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BATCH = 2048


def sb3_worker(env: str, steps: int, timing: str) -> None:
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    venv = VecNormalize(
        DummyVecEnv([lambda: gym.make(env)]), norm_obs=True, norm_reward=True, clip_obs=5.0
    )
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=BATCH,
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
    start = time.perf_counter()
    model.learn(steps)
    Path(timing).write_text(json.dumps({"learn_s": time.perf_counter() - start}))


def raw_worker(env: str, steps: int) -> None:
    import gymnasium as gym

    e = gym.make(env)
    e.reset(seed=0)
    e.action_space.seed(0)
    for _ in range(steps):
        _, _, terminated, truncated, _ = e.step(e.action_space.sample())
        if terminated or truncated:
            e.reset()


def timed(command: list[str], extra: dict[str, str] | None = None) -> float:
    """Wall seconds of a whole process, one thread (``extra``: more environment variables)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **(extra or {})}
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument(
        "--short", action="store_true", help="a default run of --updates x 2048 steps"
    )
    parser.add_argument(
        "--variance-target",
        choices=["td", "deviation", "dve"],
        help="pass this variance target to safeoc (default: the trainer's default)",
    )
    parser.add_argument("--compiler", choices=["torch", "aot"], help="pass this to safeoc")
    parser.add_argument("--cold", action="store_true", help="safeoc with an empty compile cache")
    parser.add_argument("--worker", choices=["sb3", "raw"], help=argparse.SUPPRESS)
    parser.add_argument("--steps", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--timing", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker == "sb3":
        sb3_worker(args.env, args.steps, args.timing)
        return
    if args.worker == "raw":
        raw_worker(args.env, args.steps)
        return
    steps = args.updates * BATCH
    me = [sys.executable, __file__, "--env", args.env, "--steps", str(steps)]
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        command = [sys.executable, "-m", "safeoc.cli", "train", "deep", "--env", args.env]
        options = ["--psi", "0.1", "--options", "2"]
        options += ["--steps", str(steps)] if args.short else ["--max-updates", str(args.updates)]
        if args.variance_target:
            options += ["--variance-target", args.variance_target]
        if args.compiler:
            options += ["--compiler", args.compiler]
        cache = {"TORCHINDUCTOR_CACHE_DIR": str(Path(tmp) / "cache")} if args.cold else {}
        ours = timed(
            [*command, *options, "--out", str(run), "--no-progress", "--no-tensorboard"], cache
        )
        if cache:  # a build the run left unfinished would run beside the next timings
            subprocess.run(
                ["pkill", "-f", f"safeoc.deep.aot_build {cache['TORCHINDUCTOR_CACHE_DIR']}"]
            )
        with (run / "progress.csv").open(newline="") as f:
            rows = list(csv.DictReader(f))
        timing = Path(tmp) / "sb3.json"
        theirs = timed([*me, "--worker", "sb3", "--timing", str(timing)])
        sb3_learn = json.loads(timing.read_text())["learn_s"]
    first = float(rows[0]["rollout_seconds"]) + float(rows[0]["update_seconds"])
    rollout = sum(float(r["rollout_seconds"]) for r in rows[1:])
    update = sum(float(r["update_seconds"]) for r in rows[1:])
    steady = BATCH * (len(rows) - 1) / (rollout + update)
    ours_fixed = ours - first - rollout - update
    raw = timed([*me, "--worker", "raw"])
    result = {
        "env": args.env,
        "steps": steps,
        "mode": "short" if args.short else "1M-step run stopped",
        "variance_target": args.variance_target or "default",
        "compiler": args.compiler or "default",
        "compile_cache": "cold" if args.cold else "warm",
        "safeoc_fixed_s": round(ours_fixed, 2),
        "sb3_fixed_s": round(theirs - sb3_learn, 2),
        "safeoc_process_s": round(ours, 2),
        "safeoc_steps_per_s": round(steps / ours, 1),
        "safeoc_steady_steps_per_s": round(steady, 1),
        "safeoc_first_update_s": round(first, 2),
        "safeoc_rollout_share": round(rollout / (rollout + update), 3),
        "safeoc_update_share": round(update / (rollout + update), 3),
        "sb3_process_s": round(theirs, 2),
        "sb3_steps_per_s": round(steps / theirs, 1),
        "raw_env_process_s": round(raw, 2),
        "raw_env_steps_per_s": round(steps / raw, 1),
        "ratio_safeoc_over_sb3": round(theirs / ours, 3),
        "share_of_raw_env_rate": round(raw / ours, 3),
        "threads": 1,
    }
    print(f"safeoc train deep (default, {steps} steps): {ours:.1f} s, {steps / ours:,.0f} steps/s")
    shares = result["safeoc_rollout_share"], result["safeoc_update_share"]
    print(
        f"  steady {steady:,.0f} steps/s after a first update of {first:.1f} s; time in "
        f"rollouts {shares[0]:.0%}, in updates {shares[1]:.0%}"
    )
    print(f"Stable-Baselines3 PPO: {theirs:.1f} s, {steps / theirs:,.0f} steps/s")
    print(
        f"fixed cost (wall time outside the training loop): safeoc {ours_fixed:.1f} s, "
        f"Stable-Baselines3 {theirs - sb3_learn:.1f} s"
    )
    print(f"raw {args.env} stepping, random actions: {raw:.1f} s, {steps / raw:,.0f} steps/s")
    print(
        f"ratio: {result['ratio_safeoc_over_sb3']:.2f}x Stable-Baselines3, "
        f"{result['share_of_raw_env_rate']:.0%} of the raw stepping rate"
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
