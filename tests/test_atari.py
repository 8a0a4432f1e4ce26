"""The Atari path (``pip install -e ".[atari]"``): ALE games preprocessed as is standard, the
Nature CNN, training on signed rewards while the logged return is the game's."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("ale_py")
pytest.importorskip("cv2")

from safeoc.deep.envs import image_of, make_env


def naive_conv(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride: int) -> np.ndarray:
    """relu(conv) of channel-last maps x (B, H, W, C) by torch-layout filters w (O, C, k, k),
    one output position at a time."""
    k = w.shape[2]
    height, width = (x.shape[1] - k) // stride + 1, (x.shape[2] - k) // stride + 1
    out = np.zeros((x.shape[0], height, width, w.shape[0]))
    for i in range(height):
        for j in range(width):
            patch = x[:, i * stride : i * stride + k, j * stride : j * stride + k, :]
            out[:, i, j, :] = np.einsum("bdec,ocde->bo", patch, w) + b
    return np.maximum(out, 0.0)


def test_the_nature_trunk_is_the_nature_cnn() -> None:
    # 32 8x8/4, 64 4x4/2, 64 3x3/1, then 512 units, each with ReLU: against a loop over the
    # output positions in float64, on the smallest image it takes and on Atari's.
    import torch

    from safeoc.deep.networks import ImageTrunk, NatureTrunk, image_trunk

    for shape, maps in (((36, 36, 4), (1, 1, 64)), ((84, 84, 4), (7, 7, 64))):
        torch.manual_seed(0)
        trunk = image_trunk(shape)
        assert isinstance(trunk, NatureTrunk) and trunk.out_shape == maps
        obs = np.random.default_rng(1).random((3, int(np.prod(shape))))
        x = obs.reshape(3, *shape)
        for conv in trunk.convs[::2]:
            w, b = (p.detach().double().numpy() for p in (conv.weight, conv.bias))
            x = naive_conv(x, w, b, conv.stride[0])
        flat = x.transpose(0, 3, 1, 2).reshape(3, -1)  # torch's (channel, row, column) order
        fc_w, fc_b = (p.detach().double().numpy() for p in (trunk.fc.weight, trunk.fc.bias))
        want = np.maximum(flat @ fc_w.T + fc_b, 0.0)
        with torch.no_grad():
            got = trunk.double()(torch.as_tensor(obs)).numpy()
        assert got.shape == (3, 512)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    assert isinstance(image_trunk((35, 84, 4)), ImageTrunk)  # too small: MinAtar's network
    with pytest.raises(ValueError, match=r"at least 36 x 36, got \(20, 20, 4\)"):
        NatureTrunk((20, 20, 4))


@pytest.mark.parametrize("shared", [False, True])
def test_the_acting_copy_of_nature_trunks_equals_the_network(shared: bool) -> None:
    import torch

    from safeoc.deep.networks import NumpyHeads, OptionCriticNet

    torch.manual_seed(0)
    net = OptionCriticNet(36 * 36 * 4, 2, 4, True, image_shape=(36, 36, 4), shared=shared)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    obs = np.random.default_rng(0).random((5, 36 * 36 * 4))
    heads = NumpyHeads(net)
    ours = heads(obs)
    with torch.no_grad():
        want = net.heads(torch.as_tensor(obs, dtype=torch.float32))
        for p in net.parameters():
            p.add_(1.0)  # the copy is frozen: training the network does not move it
    for key, value in want.items():
        np.testing.assert_allclose(ours[key], value.double().numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(heads(obs)[key], ours[key])


def test_ale_games_are_preprocessed_as_is_standard() -> None:
    # 84 x 84 grey frames, the last 4 stacked channel last, 4 emulator frames per step, up to
    # 30 no-ops at each reset; the observation is the stack Gymnasium's own wrappers give.
    env = make_env("ALE/Breakout-v5", {})
    assert env.observation_space.shape == (84 * 84 * 4,)
    assert image_of(env) == ((84, 84, 4), 255.0)
    reference = gym.wrappers.FrameStackObservation(
        gym.wrappers.AtariPreprocessing(gym.make("ALE/Breakout-v5", frameskip=1)), 4
    )
    starts = set()
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        want, _ = reference.reset(seed=seed)
        ale = env.unwrapped.ale
        starts.add(ale.getEpisodeFrameNumber())
        actions = np.random.default_rng(seed).integers(0, 4, 20)
        for a in actions:
            frame = ale.getEpisodeFrameNumber()
            obs, *_ = env.step(int(a))
            want, *_ = reference.step(int(a))
            assert ale.getEpisodeFrameNumber() - frame == 4
        image = obs.reshape(84, 84, 4)
        np.testing.assert_array_equal(image, np.moveaxis(want, 0, -1))
        assert not np.array_equal(image[..., 0], image[..., 3])  # four different frames
    assert len(starts) > 1 and max(starts) <= 30


def test_ale_errors_are_one_line() -> None:
    with pytest.raises(ValueError, match="frameskip is not accepted"):
        make_env("ALE/Breakout-v5", {"frameskip": 2})


def test_a_missing_ale_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    from safeoc.envs import make_env as plain_make_env

    real_import = builtins.__import__

    def no_ale(name: str, *args: object, **kwargs: object) -> object:
        if name.startswith("ale_py"):
            raise ImportError("No module named 'ale_py'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ale)
    monkeypatch.delitem(gym.registry, "ALE/Pong-v5", raising=False)
    with pytest.raises(ValueError, match=r"ALE/Pong-v5 needs ale-py: pip install -e '\.\[atari\]'"):
        plain_make_env("ALE/Pong-v5")


class Bonus(gym.Env):
    """A reward of 5 at every step, 4 steps per episode."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):  # type: ignore[no-untyped-def]
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action: int):  # type: ignore[no-untyped-def]
        self.t += 1
        return np.zeros(2, dtype=np.float32), 5.0, self.t == 4, False, {}


gym.register("test/Bonus-v0", entry_point=Bonus)


def test_signed_rewards_train_on_the_sign_and_log_the_game_return() -> None:
    from safeoc.deep.ppoc import PPOCConfig, SafePPOC

    small = dict(n_steps=16, n_minibatches=2, total_steps=32, compile=False, scale_rewards=False)
    assert PPOCConfig(env="ALE/Pong-v5", **small).signed_rewards
    assert not PPOCConfig(env="test/Bonus-v0", **small).signed_rewards
    for sign, reward in ((True, 1.0), (False, 5.0)):
        agent = SafePPOC(PPOCConfig(env="test/Bonus-v0", sign_rewards=sign, **small))
        ro = agent.collect()
        np.testing.assert_array_equal(ro.rewards, reward)
        assert agent.recent_returns == [20.0] * 4
    with pytest.raises(ValueError, match="sign_rewards must be true, false or null"):
        PPOCConfig(sign_rewards="yes")  # type: ignore[arg-type]


def test_a_short_atari_run_trains_and_evaluates(tmp_path: Path) -> None:
    # The CLI end to end on Breakout: the Nature CNN picked by the image's shape, a note that the
    # game cannot be snapshotted, logged returns in the game's points.
    import json

    import pandas as pd

    from safeoc.cli import main

    out = tmp_path / "run"
    args = ["train", "deep", "--env", "ALE/Breakout-v5", "--options", "2", "--psi", "0.1"]
    args += ["--steps", "256", "--n-steps", "128", "--minibatches", "4", "--epochs", "1"]
    args += ["--env-kwargs", '{"max_episode_steps": 400}']  # emulator frames: 100 steps
    assert main([*args, "--no-progress", "--no-tensorboard", "--out", str(out)]) == 0
    progress = pd.read_csv(out / "progress.csv")
    assert list(progress["global_step"]) == [128, 256]
    assert np.isfinite(progress["total"]).all()
    config = json.loads((out / "config.json").read_text())
    assert config["sign_rewards"] is None and config["network"] == "auto"
    assert main(["evaluate", str(out), "--episodes", "1"]) == 0
    evaluation = json.loads((out / "eval" / "evaluation.json").read_text())
    assert 0 < sum(evaluation["stochastic"]["option_share"]) <= 100


def test_the_compiled_update_equals_the_eager_one_on_the_nature_cnn() -> None:
    # As for the 2x64 and MinAtar trunks: 3 updates from the same seed, fused compiled update
    # against autograd + torch.optim.Adam, on the smallest image the Nature CNN takes.
    import dataclasses

    import torch

    from safeoc.deep.networks import NatureTrunk
    from safeoc.deep.ppoc import PPOCConfig, SafePPOC

    cfg = PPOCConfig(
        env="test/Frames-v0",
        n_options=2,
        psi=0.1,
        n_steps=32,
        n_minibatches=2,
        n_epochs=2,
        total_steps=4 * 32,
        compile=False,
    )
    a, b = SafePPOC(dataclasses.replace(cfg, compile=True, compiler="torch")), SafePPOC(cfg)
    assert isinstance(a.net.critic, NatureTrunk)
    for _ in range(3):
        stats_a, stats_b = a.learn(a.collect()), b.learn(b.collect())
        for key in ("total", "variance", "policy", "value"):
            assert stats_a[key] == pytest.approx(stats_b[key], rel=1e-4, abs=1e-6), key
    for (name, pa), pb in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)


class Frames(gym.Env):
    """Random 36 x 36 x 2 byte images; reward 1 for action 1 when the mean pixel is high."""

    observation_space = gym.spaces.Box(0, 255, (36, 36, 2), np.uint8)
    action_space = gym.spaces.Discrete(3)

    def reset(self, *, seed: int | None = None, options: dict | None = None):  # type: ignore[no-untyped-def]
        super().reset(seed=seed)
        self.t = 0
        self.obs = self.np_random.integers(0, 256, (36, 36, 2), dtype=np.uint8)
        return self.obs, {}

    def step(self, action: int):  # type: ignore[no-untyped-def]
        self.t += 1
        reward = float(action == 1 and self.obs.mean() > 127.5)
        self.obs = self.np_random.integers(0, 256, (36, 36, 2), dtype=np.uint8)
        return self.obs, reward, False, self.t == 20, {}


gym.register("test/Frames-v0", entry_point=Frames)
