"""MinAtar's games (``pip install -e ".[minatar]"``): made by id, snapshotted exactly."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from safeoc.checkpoint import load_arrays, save_arrays
from safeoc.deep.envstate import can_snapshot, restore, snapshot
from safeoc.envs import make_env

pytest.importorskip("minatar")
GAMES = ("Breakout", "Asterix", "Freeway", "Seaquest", "SpaceInvaders")


def play(env: gym.Env, actions: np.ndarray) -> list[tuple[bytes, float, bool]]:
    """Observation bytes, reward and episode end of each step; a new episode after each end."""
    out = []
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(int(a))
        out.append((obs.tobytes(), float(reward), bool(terminated or truncated)))
        if terminated or truncated:
            env.reset()
    return out


@pytest.mark.parametrize("game", GAMES)
def test_a_restored_game_plays_on_exactly(game: str, tmp_path: Path) -> None:
    # Snapshot mid-episode, through a checkpoint file (arrays, no pickle), into an environment
    # seeded otherwise: the next 300 steps (episode ends and new episodes included) are the
    # original's bit for bit; without the snapshot they are not.
    env = make_env(f"MinAtar/{game}-v1")
    env.reset(seed=1)
    actions = np.random.default_rng(0).integers(0, env.action_space.n, 500)
    play(env, actions[:200])
    assert can_snapshot(env)
    path = tmp_path / "snap.npz"
    save_arrays(path, snapshot(env), "snapshot")
    want = play(env, actions[200:])
    other = make_env(f"MinAtar/{game}-v1")
    other.reset(seed=99)
    assert play(other, actions[200:]) != want
    other.reset(seed=99)
    restore(other, load_arrays(path, "snapshot", ("minatar_state",)))
    assert play(other, actions[200:]) == want
    assert any(r != 0 for _, r, _ in want) or game == "Freeway"


def test_a_missing_minatar_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_minatar(name: str, *args: object, **kwargs: object) -> object:
        if name.startswith("minatar"):
            raise ImportError("No module named 'minatar'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_minatar)
    monkeypatch.delitem(gym.registry, "MinAtar/Breakout-v1", raising=False)
    with pytest.raises(ValueError, match=r"pip install -e '\.\[minatar\]'"):
        make_env("MinAtar/Breakout-v1")


def test_minatar_is_made_without_its_plotting_stack_which_loads_to_render() -> None:
    # minatar imports seaborn (pandas, scipy) and pyplot to draw; they load when a game is drawn.
    code = (
        "import sys\n"
        "from safeoc.envs import make_env\n"
        "env = make_env('MinAtar/Breakout-v1', render_mode='rgb_array')\n"
        "env.reset(seed=0)\n"
        "import inspect  # getmodule of a frame reads every module's __file__:\n"
        "inspect.getmodule(sys._getframe(), 'elsewhere.py')\n"
        "before = [m for m in ('seaborn', 'pandas', 'scipy.stats') if m in sys.modules\n"
        "          and type(sys.modules[m]).__name__ != 'DeferredModule']\n"
        "frame = env.render()\n"
        "import seaborn\n"
        "print(before, frame.shape, 'pandas' in sys.modules, seaborn.color_palette('husl', 2)[0])"
    )
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-W", "ignore", "-c", code], capture_output=True, text=True, check=True
    ).stdout
    before, rest = out.split("] ")
    assert before == "["
    assert rest.startswith("(10, 10, 3) True (0.9677")


def test_a_minatar_run_does_not_depend_on_numpys_blas_threads(tmp_path: Path) -> None:
    # The acting copy's float32 products round otherwise on two BLAS threads than on one; the
    # trainer keeps NumPy's BLAS on one thread, so the log is the same whatever the machine's.
    import os
    import subprocess
    import sys

    from safeoc.experiments.arm_check import first_difference

    args = ["train", "deep", "--env", "MinAtar/Breakout-v1", "--psi", "0.1", "--options", "2"]
    args += ["--num-envs", "8", "--n-steps", "64", "--steps", "512", "--no-progress"]
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads}
        out = str(tmp_path / threads)
        command = [sys.executable, "-m", "safeoc.cli", *args, "--no-tensorboard", "--out", out]
        subprocess.run(command, check=True, env=env, capture_output=True)
    assert first_difference(tmp_path / "1", tmp_path / "2") is None


def test_a_deep_run_on_minatar_resumes_exactly(tmp_path: Path) -> None:
    # Safe-PPOC on Breakout's image flattened (a Box of 10 x 10 x 4 booleans): stopped after one
    # update and resumed, the run logs what the uninterrupted one logs, bit for bit.
    import pandas as pd

    from safeoc.cli import main

    args = ["train", "deep", "--env", "MinAtar/Breakout-v1", "--options", "2", "--psi", "0.1"]
    args += ["--steps", "512", "--n-steps", "128", "--minibatches", "4", "--no-progress"]
    args += ["--no-tensorboard"]
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    assert main([*args, "--out", str(tmp_path / "parts"), "--max-updates", "1"]) == 0
    assert main(["train", "deep", "--out", str(tmp_path / "parts"), "--resume"]) == 0
    whole, parts = (pd.read_csv(tmp_path / n / "progress.csv") for n in ("whole", "parts"))
    columns = [c for c in whole.columns if "seconds" not in c and c != "steps_per_second"]
    assert len(whole) == 4
    pd.testing.assert_frame_equal(whole[columns], parts[columns], check_exact=True)


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("rows", [5, 70])
def test_the_acting_copy_of_the_image_trunks_equals_the_network(shared: bool, rows: int) -> None:
    # NumpyHeads on MinAtar-shaped images against the network's own forward pass (float32, as
    # the copy's trunks), heads included: NumPy products for a few images, the frozen torch copy
    # from TORCH_FROM_ROWS; and image_features (float64) against a naive loop over the windows.
    import torch

    from safeoc.deep.networks import (
        TORCH_FROM_ROWS,
        ImageTrunk,
        NumpyHeads,
        OptionCriticNet,
        image_arrays,
        image_features,
    )

    assert (rows < TORCH_FROM_ROWS) == (rows == 5)
    shape = (10, 10, 4)
    torch.manual_seed(0)
    net = OptionCriticNet(400, 2, 3, True, image_shape=shape, shared=shared)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    obs = (np.random.default_rng(0).random((rows, 400)) < 0.3).astype(np.float64)
    heads = NumpyHeads(net)
    ours = heads(obs)
    with torch.no_grad():
        want = net.heads(torch.as_tensor(obs, dtype=torch.float32))
        for p in net.parameters():
            p.add_(1.0)  # the copy is frozen: training the network does not move it
    for key, value in want.items():
        np.testing.assert_allclose(ours[key], value.double().numpy(), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(heads(obs)[key], ours[key])
    trunk: ImageTrunk = net.critic  # type: ignore[assignment]
    w = trunk.conv.weight.detach().double().numpy()
    b = trunk.conv.bias.detach().double().numpy()
    image = obs.reshape(rows, *shape)
    naive = np.zeros((rows, 16, 8, 8))
    for i in range(8):
        for j in range(8):
            patch = image[:, i : i + 3, j : j + 3, :]  # (B, 3, 3, C)
            naive[:, :, i, j] = np.einsum("bdec,ocde->bo", patch, w) + b
    fc_w = trunk.fc.weight.detach().double().numpy().T
    fc_b = trunk.fc.bias.detach().double().numpy()
    np.testing.assert_allclose(
        image_features(obs, *image_arrays(trunk)),
        np.maximum(np.maximum(naive, 0).reshape(rows, -1) @ fc_w + fc_b, 0),
        rtol=1e-12,
        atol=1e-12,
    )


def test_the_network_follows_the_observations_shape() -> None:
    from safeoc.deep.networks import ImageTrunk
    from safeoc.deep.ppoc import PPOCConfig, SafePPOC

    small = dict(n_steps=64, n_minibatches=4, total_steps=128, compile=False)
    image = SafePPOC(PPOCConfig(env="MinAtar/Breakout-v1", **small))
    assert isinstance(image.net.critic, ImageTrunk) and image.image is not None
    assert image.image.shape == (10, 10, 4) and image.image.high == 1.0
    assert set(np.unique(image.obs)) <= {0.0, 1.0}  # scaled, not standardised
    flat = SafePPOC(PPOCConfig(env="MinAtar/Breakout-v1", network="mlp", **small))
    assert not isinstance(flat.net.critic, ImageTrunk) and flat.image is None
    with pytest.raises(ValueError, match=r"--network cnn needs image observations"):
        SafePPOC(PPOCConfig(env="CartPole-v1", network="cnn", **small))
    with pytest.raises(ValueError, match="network must be auto, mlp, cnn or cnn-shared, got"):
        PPOCConfig(network="resnet")  # type: ignore[arg-type]


def test_the_image_trunks_keep_the_stop_gradient_rules() -> None:
    # As with the 2x64 trunks: mu's loss never reaches the actor's features, beta's never the
    # critic's, and the variance critic has its own trunk.
    import torch

    from safeoc.deep.networks import OptionCriticNet

    net = OptionCriticNet(400, 2, 3, True, image_shape=(10, 10, 4))
    h = net.heads(torch.rand(6, 400))
    (h["option_logits"].sum() + h["beta"].sum()).backward()
    assert all(p.grad is None for p in [*net.actor.parameters(), *net.critic.parameters()])
    assert net.option_head.weight.grad is not None and net.beta_head.weight.grad is not None
    assert not {id(p) for p in net.variance.parameters()} & {
        id(p) for p in [*net.critic.parameters(), *net.actor.parameters()]
    }


def test_a_shared_image_trunk_is_trained_by_the_critic_and_actor_only() -> None:
    # cnn-shared: one trunk; sigma's loss reaches its head only (a stopped gradient), mu's and
    # beta's reach theirs only; Q's and pi's reach the trunk. The variance critic's clip group
    # is its head alone.
    import torch

    from safeoc.deep.networks import OptionCriticNet

    net = OptionCriticNet(400, 2, 3, True, image_shape=(10, 10, 4), shared=True)
    assert not list(net.actor.parameters()) and not list(net.variance.parameters())
    assert {id(p) for p in net.variance_parameters()} == {
        id(p) for p in net.sigma_head.parameters()
    }
    trunk = list(net.critic.parameters())

    def grads(key: str) -> bool:
        net.zero_grad(set_to_none=True)
        net.heads(torch.rand(6, 400))[key].sum().backward()
        return any(p.grad is not None for p in trunk)

    assert not grads("sigma") and not grads("option_logits") and not grads("beta")
    assert grads("q") and grads("pi_out")


@pytest.mark.parametrize("network", ["cnn", "cnn-shared"])
def test_the_compiled_update_equals_the_eager_one_on_images(network: str) -> None:
    # The fused compiled update through the convolutions against autograd + torch.optim.Adam,
    # 3 updates from the same seed (tolerances of the 2x64 test).
    import dataclasses

    import torch

    from safeoc.deep.ppoc import PPOCConfig, SafePPOC

    cfg = PPOCConfig(
        env="MinAtar/Breakout-v1",
        n_options=2,
        psi=0.1,
        n_steps=64,
        num_envs=2,
        n_minibatches=4,
        n_epochs=2,
        total_steps=4 * 128,
        compile=False,
        network=network,  # type: ignore[arg-type]
    )
    a, b = SafePPOC(dataclasses.replace(cfg, compile=True, compiler="torch")), SafePPOC(cfg)
    for _ in range(3):
        stats_a, stats_b = a.learn(a.collect()), b.learn(b.collect())
        for key in ("total", "variance", "policy", "value"):
            assert stats_a[key] == pytest.approx(stats_b[key], rel=1e-4, abs=1e-6), key
    for (name, pa), pb in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)


def test_at_psi_0_a_shared_trunk_does_not_see_the_variance_target() -> None:
    # PPOC on the shared trunk: training with td or deviation changes the variance head only.
    import dataclasses

    import torch

    from safeoc.deep.ppoc import PPOCConfig, SafePPOC

    cfg = PPOCConfig(
        env="MinAtar/Breakout-v1",
        psi=0.0,
        n_steps=64,
        num_envs=2,
        n_minibatches=4,
        n_epochs=2,
        total_steps=256,
        compile=False,
        network="cnn-shared",
    )
    a = SafePPOC(dataclasses.replace(cfg, variance_target="td"))
    b = SafePPOC(dataclasses.replace(cfg, variance_target="deviation"))
    for _ in range(2):
        a.learn(a.collect())
        b.learn(b.collect())
    differ = {
        name
        for name, p in a.net.state_dict().items()
        if not torch.equal(p, b.net.state_dict()[name])
    }
    assert differ == {"sigma_head.weight", "sigma_head.bias"}


def test_an_evaluation_episode_is_capped_only_where_the_game_has_no_time_limit() -> None:
    from safeoc.deep.envs import make_env as make_deep_env
    from safeoc.deep.evaluate import EPISODE_STEP_CAP, step_cap

    assert step_cap(make_deep_env("MinAtar/Breakout-v1", {})) == EPISODE_STEP_CAP == 108_000
    assert step_cap(make_deep_env("CartPole-v1", {})) is None
    limited = make_deep_env("MinAtar/Breakout-v1", {"max_episode_steps": 1000})
    assert step_cap(limited) is None


def test_an_evaluation_that_never_ends_stops_with_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A policy whose episode runs past the cap stops `safeoc evaluate` with one line naming
    # the remedy, and writes no evaluation (here the cap is lowered to 3 steps of CartPole).
    import safeoc.deep.evaluate as evaluate
    from safeoc.cli import main

    run = tmp_path / "run"
    args = ["train", "deep", "--env", "CartPole-v1", "--steps", "256", "--n-steps", "128"]
    assert main([*args, "--minibatches", "4", "--out", str(run), "--no-progress"]) == 0
    capsys.readouterr()
    monkeypatch.setattr(evaluate, "step_cap", lambda env: 3)
    assert main(["evaluate", str(run), "--episodes", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: an evaluation episode of CartPole-v1 ran 3 steps without ending, and the "
        "environment has no time limit: give it one with --env-kwargs "
        "'{\"max_episode_steps\": N}'"
    ]
    assert not (run / "eval" / "evaluation.json").exists()
    monkeypatch.setattr(evaluate, "step_cap", lambda env: 10_000)
    assert main(["evaluate", str(run), "--episodes", "2"]) == 0
    assert (run / "eval" / "evaluation.json").exists()
