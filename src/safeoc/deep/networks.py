"""Networks of Safe-PPOC: option critic, variance critic, terminations, options and actors.

Layout (the PPOC reference design, with a variance trunk added):
- critic trunk 2x64 tanh -> Q(s, w) for every option (linear heads);
- variance trunk 2x64 tanh -> sigma(s, w) >= 0 (softplus heads);
- termination heads beta_w(s) = sigmoid(linear(critic trunk)), on a stopped gradient of the
  trunk, so terminations never move the critic;
- side variance heads (optional, for diagnosis): one 2x64 tanh trunk and softplus heads each,
  trained on other variance targets and read by nothing but the logs and ``check-critic``;
- actor trunk 2x64 tanh -> per option a Gaussian mean with a state-independent log-std (``Box``
  actions) or logits (``Discrete`` actions); mu(w|s) = softmax(linear) on a stopped gradient of
  the same trunk, so the option policy's loss and entropy never move the intra-option features.

On images (``image_shape``: the flat observation is an H x W x C image) every trunk is an image
trunk instead (``image_trunk``: MinAtar's network on small images, the Nature CNN on images of
at least 36 x 36, e.g. Atari's 84 x 84 x 4): the three trunks stay apart, so the stop-gradient
rules above and the variance critic's own clip group hold as they are. With ``shared`` one
``ImageTrunk`` serves the critic and the actor (both losses train it) and the variance critic
reads it through a stopped gradient (its head alone learns sigma), so psi = 0 stays PPOC.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
from torch import nn


def layer(n_in: int, n_out: int, std: float = math.sqrt(2.0), bias: float = 0.0) -> nn.Linear:
    """A linear layer with orthogonal weights of gain ``std`` and constant bias."""
    lin = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.constant_(lin.bias, bias)
    return lin


def trunk(n_in: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(layer(n_in, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh())


IMAGE_CHANNELS = 16
IMAGE_FEATURES = 128


class ImageTrunk(nn.Module):
    """MinAtar's network (Young and Tian, 2019) as a trunk: the flat observation viewed as an
    H x W x C image, one 3 x 3 convolution of 16 channels (stride 1, no padding), ReLU, a linear
    layer of 128 units, ReLU:

        features(x) = relu(W_fc flatten(relu(conv3x3(x))) + b_fc)

    (weights orthogonal with gain sqrt(2), biases 0, as ``layer``)."""

    def __init__(self, image_shape: tuple[int, int, int]) -> None:
        super().__init__()
        height, width, channels = image_shape
        if height < 3 or width < 3:
            raise ValueError(f"an image trunk needs images of at least 3 x 3, got {image_shape}")
        self.image_shape = image_shape
        self.conv = nn.Conv2d(channels, IMAGE_CHANNELS, kernel_size=3)
        nn.init.orthogonal_(self.conv.weight, math.sqrt(2.0))
        nn.init.constant_(self.conv.bias, 0.0)
        self.fc = layer(IMAGE_CHANNELS * (height - 2) * (width - 2), IMAGE_FEATURES)
        self.features = IMAGE_FEATURES

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        image = obs.reshape(obs.shape[0], *self.image_shape).permute(0, 3, 1, 2)
        return torch.relu(self.fc(torch.relu(self.conv(image)).flatten(1)))


NATURE_LAYERS = ((32, 8, 4), (64, 4, 2), (64, 3, 1))  # (channels, kernel, stride)
NATURE_FEATURES = 512
NATURE_MIN_SIZE = 36  # the smallest square image the three convolutions take


class NatureTrunk(nn.Module):
    """The Nature CNN (Mnih et al., 2015) as a trunk, for Atari's stacked 84 x 84 frames: the
    flat observation viewed as an H x W x C image, convolutions of 32 8 x 8 (stride 4), 64 4 x 4
    (stride 2) and 64 3 x 3 (stride 1) filters, each followed by ReLU, then 512 units, ReLU
    (weights orthogonal with gain sqrt(2), biases 0, as ``layer``)."""

    def __init__(self, image_shape: tuple[int, int, int]) -> None:
        super().__init__()
        height, width, channels = image_shape
        if min(height, width) < NATURE_MIN_SIZE:
            raise ValueError(
                f"the Nature CNN needs images of at least {NATURE_MIN_SIZE} x {NATURE_MIN_SIZE}, "
                f"got {image_shape}"
            )
        self.image_shape = image_shape
        self.features = NATURE_FEATURES
        convs: list[nn.Module] = []
        for out_channels, kernel, stride in NATURE_LAYERS:
            conv = nn.Conv2d(channels, out_channels, kernel_size=kernel, stride=stride)
            nn.init.orthogonal_(conv.weight, math.sqrt(2.0))
            nn.init.constant_(conv.bias, 0.0)
            convs += [conv, nn.ReLU()]
            channels = out_channels
            height, width = (height - kernel) // stride + 1, (width - kernel) // stride + 1
        self.convs = nn.Sequential(*convs)
        self.out_shape = (height, width, channels)
        self.fc = layer(height * width * channels, NATURE_FEATURES)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        image = obs.reshape(obs.shape[0], *self.image_shape).permute(0, 3, 1, 2)
        return torch.relu(self.fc(self.convs(image).flatten(1)))


def image_trunk(image_shape: tuple[int, int, int]) -> nn.Module:
    """The image trunk for images of ``image_shape`` (H x W x C): the Nature CNN where both
    sides are at least 36 pixels, MinAtar's network on smaller images."""
    if min(image_shape[:2]) >= NATURE_MIN_SIZE:
        return NatureTrunk(image_shape)
    return ImageTrunk(image_shape)


class OptionCriticNet(nn.Module):
    """All heads of Safe-PPOC for ``n_options`` options."""

    def __init__(
        self,
        obs_dim: int,
        n_options: int,
        action_dim: int,
        discrete: bool,
        hidden: int = 64,
        side_targets: tuple[str, ...] = (),
        image_shape: tuple[int, int, int] | None = None,
        shared: bool = False,
    ) -> None:
        super().__init__()
        self.n_options, self.action_dim, self.discrete = n_options, action_dim, discrete
        self.image_shape = image_shape
        if image_shape is not None and math.prod(image_shape) != obs_dim:
            raise ValueError(f"an image of shape {image_shape} is not {obs_dim} values")
        if shared and image_shape is None:
            raise ValueError("a shared trunk is for image observations (image_shape)")
        self.shared = shared

        def make_trunk() -> nn.Module:
            return image_trunk(image_shape) if image_shape else trunk(obs_dim, hidden)

        self.critic = make_trunk()
        width = self.critic.features if image_shape else hidden
        self.q_head = layer(width, n_options, std=1.0)
        self.variance = nn.Sequential() if shared else make_trunk()  # shared: no weights
        self.sigma_head = layer(width, n_options, std=1.0)
        self.beta_head = layer(width, n_options, std=0.01)
        self.actor = nn.Sequential() if shared else make_trunk()  # shared: the critic's
        self.pi_head = layer(width, n_options * action_dim, std=0.01)
        self.option_head = layer(width, n_options, std=0.01)
        self.log_std = nn.Parameter(torch.zeros(n_options, action_dim))
        # Created last, so the other layers' initial weights do not depend on them.
        self.side_targets = side_targets
        self.side = nn.ModuleList(
            nn.Sequential(make_trunk(), layer(width, n_options, std=1.0)) for _ in side_targets
        )

    def variance_parameters(self) -> list[nn.Parameter]:
        """The variance critic's weights (clipped on their own: learning sigma must not change
        the step of the other parts, so psi = 0 stays PPOC)."""
        return [*self.variance.parameters(), *self.sigma_head.parameters()]

    def other_parameters(self) -> list[nn.Parameter]:
        ids = {id(p) for p in self.variance_parameters()}
        ids |= {id(p) for p in self.side.parameters()}
        return [p for p in self.parameters() if id(p) not in ids]

    def clip_groups(self) -> tuple[list[nn.Parameter], ...]:
        """Parameter groups whose gradient norms are clipped apart: the rest, the variance
        critic, and each side head."""
        sides = [list(head.parameters()) for head in self.side]
        return (self.other_parameters(), self.variance_parameters(), *sides)

    def side_sigma(self, obs: torch.Tensor) -> torch.Tensor:
        """The side heads' outputs (B, K, W) >= 0 (for "moment": E[G^2 | s, w])."""
        if not self.side_targets:
            return torch.zeros(obs.shape[0], 0, self.n_options)
        return torch.stack([nn.functional.softplus(head(obs)) for head in self.side], dim=1)

    def heads(self, obs: torch.Tensor, with_beta: bool = True) -> dict[str, torch.Tensor]:
        """q (B,W), sigma (B,W), option_logits (B,W), pi_out (B,W,A) and beta (B,W)."""
        c = self.critic(obs)
        a = c if self.shared else self.actor(obs)
        v = c.detach() if self.shared else self.variance(obs)
        out = {
            "q": self.q_head(c),
            "sigma": nn.functional.softplus(self.sigma_head(v)),
            "option_logits": self.option_head(a.detach()),
            "pi_out": self.pi_head(a).reshape(-1, self.n_options, self.action_dim),
        }
        if with_beta:
            out["beta"] = torch.sigmoid(self.beta_head(c.detach()))
        return out

    def beta(self, obs: torch.Tensor) -> torch.Tensor:
        """beta_w(s), shape (B, W); the gradient reaches the termination heads only."""
        with torch.no_grad():
            features = self.critic(obs)
        return torch.sigmoid(self.beta_head(features))


TORCH_FROM_ROWS = 64  # from this many images, torch's convolutions beat the gathered products


class NumpyHeads:
    """A float64 NumPy copy of the forward pass, for fast acting one step at a time (taken once
    per rollout; the policy does not change inside a rollout). Image trunks compute their
    features in float32, as the network does: MinAtar's network with float32 NumPy products for
    a few images (``image_features``, 1.7x faster than float64), a frozen float32 torch copy of
    the trunks for many (from ``TORCH_FROM_ROWS`` images, e.g. a rollout's arrival states) and
    for the Nature CNN (3x faster than NumPy); the heads stay float64.

    The three trunks run as one: their first layers side by side (one matrix product), their
    second layers as one batched product, and every head as one product with a block matrix
    (zeros where a head does not read a trunk): three products per step instead of eleven.
    """

    def __init__(self, net: OptionCriticNet) -> None:
        def arrays(lin: nn.Linear) -> tuple[np.ndarray, np.ndarray]:
            return lin.weight.detach().double().numpy().T, lin.bias.detach().double().numpy()

        trunks = (net.critic, net.variance, net.actor)  # features [critic | variance | actor]
        self.image_shape = net.image_shape
        self.frozen: list[nn.Module] = []  # image trunks (one where shared), float32 torch
        self.small: tuple[np.ndarray, ...] = ()  # MinAtar's trunks for ``image_features``
        if self.image_shape is not None:
            kept = (net.critic,) if net.shared else trunks
            self.frozen = [copy.deepcopy(t).float().requires_grad_(False) for t in kept]
            H = self.frozen[0].features
            if isinstance(net.critic, ImageTrunk):
                self.small = stacked_image_arrays(kept, np.float32)
        else:
            first = [arrays(t[0]) for t in trunks]
            second = [arrays(t[2]) for t in trunks]
            self.w1 = np.concatenate([w for w, _ in first], axis=1)
            self.b1 = np.concatenate([b for _, b in first])
            self.w2 = np.stack([w for w, _ in second])
            self.b2 = np.stack([b for _, b in second])[:, None, :]
            H = self.w1.shape[1] // 3
        W, A = net.n_options, net.action_dim
        # Output columns: q | sigma (pre-softplus) | beta (pre-sigmoid) | option logits | pi.
        heads = [(net.q_head, 0), (net.sigma_head, 1), (net.beta_head, 0), (net.option_head, 2)]
        heads.append((net.pi_head, 2))
        self.w3 = np.zeros((3 * H, 4 * W + W * A))
        self.b3 = np.zeros(4 * W + W * A)
        col = 0
        for lin, trunk_index in heads:
            w, b = arrays(lin)
            self.w3[trunk_index * H : (trunk_index + 1) * H, col : col + w.shape[1]] = w
            self.b3[col : col + w.shape[1]] = b
            col += w.shape[1]
        self.std = np.exp(net.log_std.detach().double().numpy())
        self.W, self.A, self.H = W, A, H

    def raw(self, obs: np.ndarray) -> np.ndarray:
        """(B, 4W + WA) head outputs before their activations, columns q | sigma (before the
        softplus) | beta (before the sigmoid) | option logits | pi."""
        H = self.H
        if self.image_shape is not None:
            features = self.image_features(obs).astype(np.float64)
            if len(self.frozen) == 1:  # shared: the critic's, the variance critic's, the actor's
                features = np.tile(features, 3)
            return features @ self.w3 + self.b3
        x = np.tanh(obs @ self.w1 + self.b1)  # (B, 3H)
        x = np.tanh(x.reshape(-1, 3, 1, H).swapaxes(0, 1) @ self.w2[:, None] + self.b2[:, None])
        return x[:, :, 0, :].swapaxes(0, 1).reshape(-1, 3 * H) @ self.w3 + self.b3

    def image_features(self, obs: np.ndarray) -> np.ndarray:
        """The image trunks' features side by side, (B, K * H) float32 for K trunks."""
        if self.small and len(obs) < TORCH_FROM_ROWS:
            return image_features(obs.astype(np.float32), *self.small)
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32)
            return torch.cat([t(x) for t in self.frozen], dim=1).numpy()

    def __call__(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        W, out = self.W, self.raw(obs)
        return {
            "q": out[:, :W],
            "sigma": np.logaddexp(0.0, out[:, W : 2 * W]),
            "beta": 1.0 / (1.0 + np.exp(-out[:, 2 * W : 3 * W])),
            "option_logits": out[:, 3 * W : 4 * W],
            "pi_out": out[:, 4 * W :].reshape(-1, W, self.A),
        }


def image_arrays(t: ImageTrunk, dtype: type = np.float64) -> tuple[np.ndarray, ...]:
    """An image trunk's weights for ``image_features``: the convolution as a (9 C, O) matrix
    whose rows follow ``window_index``'s columns, its bias, fc (1, in, out) with its rows in the
    (window, channel) order of the products, fc's bias (1, 1, out), and the window index."""

    def cast(x: torch.Tensor) -> np.ndarray:
        return x.detach().double().numpy().astype(dtype)

    conv = cast(t.conv.weight)  # (O, C, 3, 3)
    out_channels = conv.shape[0]
    height, width, _ = t.image_shape
    windows = (height - 2) * (width - 2)
    # torch flattens (O, i, j); the products below come out (i, j) by O.
    fc = cast(t.fc.weight).T.reshape(out_channels, windows, -1).transpose(1, 0, 2)
    return (
        conv.transpose(2, 3, 1, 0).reshape(-1, out_channels),  # rows (di, dj, c)
        cast(t.conv.bias),
        fc.reshape(1, windows * out_channels, -1),
        cast(t.fc.bias)[None, None, :],
        window_index(t.image_shape),
    )


def stacked_image_arrays(trunks: tuple[nn.Module, ...], dtype: type) -> tuple[np.ndarray, ...]:
    """``image_arrays`` of K image trunks stacked for one ``image_features`` call: the
    convolutions side by side (9 C, K O), the fc layers (K, in, out)."""
    parts = [image_arrays(t, dtype) for t in trunks]  # type: ignore[arg-type]
    return (
        np.concatenate([a[0] for a in parts], axis=1),
        np.concatenate([a[1] for a in parts]),
        np.concatenate([a[2] for a in parts]),
        np.concatenate([a[3] for a in parts]),
        parts[0][4],
    )


def window_index(image_shape: tuple[int, int, int]) -> np.ndarray:
    """(windows, 9 C) indices into the flat H x W x C observation: row (i, j) lists the values
    of the 3 x 3 window at (i, j) in (di, dj, c) order."""
    height, width, channels = image_shape
    flat = np.arange(height * width * channels).reshape(height, width, channels)
    rows = [
        flat[i : i + 3, j : j + 3, :].reshape(-1)
        for i in range(height - 2)
        for j in range(width - 2)
    ]
    return np.stack(rows)


def image_features(
    obs: np.ndarray,
    conv_w: np.ndarray,
    conv_b: np.ndarray,
    fc_w: np.ndarray,
    fc_b: np.ndarray,
    index: np.ndarray,
) -> np.ndarray:
    """K ``ImageTrunk`` forward passes in NumPy (``stacked_image_arrays``), (B, H*W*C) ->
    (B, K * 128), in the arrays' precision: every 3 x 3 window gathered (``index``) once and
    multiplied by the K convolutions' matrix,

        conv[b, (i, j), o] = conv_b[o] + sum_{di, dj, c} w[o, c, di, dj] x[b, i + di, j + dj, c],

    then per trunk k relu(relu(conv_k) flattened @ fc_w[k] + fc_b[k]) (``image_arrays`` orders
    fc's rows alike)."""
    n, windows = obs.shape[0], index.shape[0]
    k = fc_w.shape[0]
    conv = np.maximum(obs[:, index].reshape(n * windows, -1) @ conv_w + conv_b, 0.0)
    per_trunk = conv.reshape(n, windows, k, -1).transpose(2, 0, 1, 3).reshape(k, n, -1)
    features = np.maximum(per_trunk @ fc_w + fc_b, 0.0)  # (K, B, 128)
    return features.transpose(1, 0, 2).reshape(n, -1)
