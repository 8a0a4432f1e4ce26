"""Safe-PPOC: proximal policy option-critic with a variance critic, in one readable file.

psi = 0 is PPOC; ``n_options = 1`` is plain PPO. The equations and their map to this code are
in docs/deep.md. Q(s, w) and sigma(s, w) are the mean and variance of the return with option w
in control at s; per rollout of T steps in N environments, with the sampled next option inside a
segment and the arrival moments U, sigma_U where it ends (``returns.option_critic_advantages``):

    delta_t     = r_t + gamma (1 - term_t) Q_next - Q(s_t, w_t)
    delta_bar_t = delta_t^2 + gamma^2 (1 - term_t) sigma_next - sigma(s_t, w_t)
    A_Q = GAE(delta; gamma, lambda),  A_sigma = GAE(delta_bar; gamma^2, lambda)
    A_t   = A_Q - psi A_sigma                                                (intra-option)
    A^mu_t = [A_Q + Q - V](s_t) - psi [A_sigma + sigma + (Q - V)^2 - sigma_V](s_t)  (choice)
    L_beta = beta(s_{t+1}, w_t) ([Q - V + xi] - psi [sigma - sigma_V + (2 beta - 1)(Q - V + xi)^2])

with V(s) = sum_w mu Q(s, w) and sigma_V(s) = sum_w mu [sigma + (Q - V)^2] (the law of total
variance, ``returns.mixture_moments``; U and sigma_U: ``returns.arrival_moments``).
Truncation bootstraps; termination does not.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from threadpoolctl import threadpool_limits

import safeoc
from safeoc.checkpoint import CheckpointError, generator_from_state, generator_state
from safeoc.deep.acting import act_compiled, act_reference, softmax
from safeoc.deep.aot import AheadOfTime
from safeoc.deep.config import PPOCConfig
from safeoc.deep.envs import Image, make_envs
from safeoc.deep.fused import AdamState, FusedAdamUpdate
from safeoc.deep.networks import NumpyHeads, OptionCriticNet
from safeoc.deep.running import RunningMeanStd, scale_rewards, standardise
from safeoc.returns import (
    arrival_moments,
    head_loss,
    head_target,
    mixture_moments,
    option_critic_advantages,
)

CHECKPOINT_KIND = "safeoc-ppoc-v2"


@dataclass
class Rollout:
    """One rollout, arrays of shape (T, N, ...). Row t: the agent at s_t acts with option w_t;
    ``*_next`` are taken on arrival at s_{t+1} (the final observation where an episode ended)
    with the option w_t still running."""

    obs: np.ndarray
    next_obs: np.ndarray
    actions: np.ndarray
    logp_a: np.ndarray
    options: np.ndarray
    chosen: np.ndarray
    switch: np.ndarray
    logp_w: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    cut: np.ndarray
    q: np.ndarray
    sigma: np.ndarray
    v: np.ndarray
    sigma_v: np.ndarray
    u_next: np.ndarray
    sigma_u_next: np.ndarray
    term_adv: np.ndarray
    side: np.ndarray | None = None  # side heads at (s_t, w_t), (T, N, K)
    side_u_next: np.ndarray | None = None  # their arrival values at s_{t+1} with w_t


class Minibatch(NamedTuple):
    """What the loss reads, one row per (step, environment) of a rollout: the whole rollout
    (``SafePPOC.batch``) or one minibatch of it (``rows``)."""

    obs: torch.Tensor  # s_t, normalised (B, obs_dim)
    next_obs: torch.Tensor  # s_{t+1} (the final observation where an episode ended)
    actions: torch.Tensor  # a_t: (B, action_dim) floats, or (B,) ints for Discrete actions
    options: torch.Tensor  # w_t (B,) ints
    logp_a: torch.Tensor  # log pi(a_t | s_t, w_t) when acting
    logp_w: torch.Tensor  # log mu(w_t | s_t) when acting
    term_adv: torch.Tensor  # A_Q^beta - psi A_sigma^beta at (s_{t+1}, w_t)
    adv: torch.Tensor  # intra-option advantage A_Q - psi A_sigma
    ret_q: torch.Tensor  # critic targets A_Q + Q
    ret_sigma: torch.Tensor  # variance-critic targets A_sigma + sigma
    ret_side: torch.Tensor  # side heads' targets (B, K)
    adv_option_n: torch.Tensor  # option advantage, normalised over the rollout's choice rows
    option_weight: torch.Tensor  # per-row weights: an epoch's option loss is a mean over choices
    term_weight: torch.Tensor  # per-row weights: an epoch's termination loss is a mean over s'

    def rows(self, index: torch.Tensor | slice) -> Minibatch:
        return Minibatch(*(x[index] for x in self))


def chosen_image(cfg: PPOCConfig, image: Image | None, space: gym.spaces.Space) -> Image | None:
    """The image the cnn trunks read (``cfg.network``: auto picks them for images), or None
    for the mlp trunks; ``--network cnn`` on observations that are no image is refused."""
    if cfg.network.startswith("cnn") and image is None:
        raise ValueError(
            f"--network {cfg.network} needs image observations (H x W x C); {cfg.env!r} has {space}"
        )
    return image if cfg.network != "mlp" else None


def clip_norms(cfg: PPOCConfig, groups: int) -> tuple[float, ...]:
    """The clip norm of each of ``net.clip_groups()``: the rest's, then the variance critic's
    and each side head's (``PPOCConfig.clip_norms``)."""
    rest, variance = cfg.clip_norms
    return (rest, *(variance,) * (groups - 1))


class SafePPOC:
    """The agent: network, optimiser, normalisers, environments and the training state."""

    def __init__(self, cfg: PPOCConfig) -> None:
        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        # NumPy's products (acting, arrival states) on one thread: small products run fastest
        # so, and their rounding then does not depend on the machine's cores.
        threadpool_limits(1, user_api="blas")
        self.envs = make_envs(cfg.env, cfg.num_envs, cfg.subprocess_envs, cfg.env_kwargs)
        obs_dim = self.envs.single_observation_space.shape[0]
        act_space = self.envs.single_action_space
        self.discrete = isinstance(act_space, gym.spaces.Discrete)
        action_dim = int(act_space.n) if self.discrete else int(act_space.shape[0])
        self.image = chosen_image(cfg, self.envs.image, self.envs.single_observation_space)
        torch.manual_seed(cfg.seed)
        self.net = OptionCriticNet(
            obs_dim,
            cfg.n_options,
            action_dim,
            self.discrete,
            side_targets=cfg.side_targets,
            image_shape=self.image.shape if self.image else None,
            shared=cfg.network == "cnn-shared",
        )
        self.optimizer = AdamState(self.net.parameters(), lr=cfg.learning_rate, eps=1e-5)
        self.clip_groups = self.net.clip_groups()
        self.loss_fn = self.losses
        # Every minibatch: gradient, clipping per group and Adam on the flat parameters; long
        # runs compile it into one graph (3-5x faster on CPU after a one-off compilation of
        # some seconds, cached on disk), short ones run it eagerly.
        if cfg.compiled:
            silence_profiler_note()
        self.fused = FusedAdamUpdate(
            self.net,
            lambda mb: self.loss_fn(mb),
            TERM_NAMES,
            self.clip_groups,
            self.optimizer,
            clip_norms(cfg, len(self.clip_groups)),
            compiled=cfg.compiled,
            ahead=AheadOfTime(asdict(cfg)) if cfg.compiled and cfg.compiler == "aot" else None,
        )
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.obs_rms = RunningMeanStd((obs_dim,))
        self.ret_rms = RunningMeanStd(())
        self.running_return = np.zeros(cfg.num_envs)
        raw = self.envs.reset(seed=[cfg.seed + i for i in range(cfg.num_envs)])
        self.obs = self.normalise(raw, update=True)
        self.option = np.zeros(cfg.num_envs, dtype=np.int64)
        self.episode_start = np.ones(cfg.num_envs, dtype=bool)
        self.episode_return = np.zeros(cfg.num_envs)
        self.global_step = 0
        self.update = 0
        self.recent_returns: list[float] = []

    # -- normalisation -------------------------------------------------------------------

    def normalise(self, raw: np.ndarray, update: bool) -> np.ndarray:
        """Observations standardised by their running statistics (updated first if
        ``update``) and clipped to [-obs_clip, obs_clip]; images (the cnn trunks) scaled to
        [0, 1] by their largest pixel value instead."""
        if self.image is not None:
            return raw.astype(np.float64) / self.image.high
        if not self.cfg.normalize_obs:
            return raw.astype(np.float64)
        if update:
            self.obs_rms.update(raw)
        return standardise(raw, self.obs_rms, self.cfg.obs_clip)

    def scale(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        """Reward (its sign where ``cfg.signed_rewards``) divided by the std of the discounted
        return (psi acts in this scale)."""
        if self.cfg.signed_rewards:
            reward = np.sign(reward)
        if not self.cfg.scale_rewards:
            return reward
        return scale_rewards(
            reward, done, self.running_return, self.ret_rms, self.cfg.gamma, self.cfg.reward_clip
        )

    # -- acting --------------------------------------------------------------------------

    def acting_heads(self) -> NumpyHeads:
        """The forward pass used to act during one rollout (the policy is fixed inside it)."""
        return NumpyHeads(self.net)

    def act(self, heads: NumpyHeads, obs: np.ndarray) -> dict[str, np.ndarray]:
        """One step of the option policy in every environment: terminate the running options
        with beta, draw new ones from mu where needed, then an action from pi
        (``acting.act_reference``; compiled when the heads are the network's own)."""
        terminate = self.cfg.n_options > 1
        if isinstance(heads, NumpyHeads):
            return act_compiled(
                heads, self.option, self.episode_start, obs, self.rng, terminate, self.discrete
            )
        std = None if self.discrete else heads.std
        return act_reference(heads(obs), std, self.option, self.episode_start, self.rng, terminate)

    def variance_estimates(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Every variance critic's estimate of Var[G | s, w] at normalised observations
        ``obs``, (B, W) each, keyed by its target's name: the one psi acts through and the side
        heads trained beside it for diagnosis."""
        h = NumpyHeads(self.net)(obs)
        out = {self.cfg.variance_head: h["sigma"]}
        if self.cfg.side_targets:
            with torch.no_grad():
                side = self.net.side_sigma(torch.as_tensor(obs, dtype=torch.float32)).double()
            for k, name in enumerate(self.cfg.side_targets):
                x = side[:, k].numpy()
                moment = head_target(name) == "moment"
                out[name] = np.maximum(x - h["q"] ** 2, 0.0) if moment else x
        return out

    def at_arrival(
        self, heads: NumpyHeads, obs: np.ndarray, option: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At s' with the running option w: the arrival moments U(s', w), sigma_U(s', w) and
        the termination advantage A_Q^beta - psi A_sigma^beta (``returns.arrival_moments``)."""
        u, sigma_u, a_q, a_sigma = self.arrival(heads(obs), option, "sigma")
        return u, sigma_u, a_q - self.cfg.psi * a_sigma

    def arrival(
        self, h: dict[str, np.ndarray], option: np.ndarray, key: str
    ) -> tuple[np.ndarray, ...]:
        """``returns.arrival_moments`` at s' with the running option w, for the variance
        ``h[key]`` (B, W) of the heads ``h`` evaluated there."""
        rows = np.arange(len(option))
        beta = h["beta"][rows, option] if self.cfg.n_options > 1 else np.zeros(len(option))
        v, sigma_v = mixture_moments(softmax(h["option_logits"]), h["q"], h[key])
        return arrival_moments(
            beta,
            h["q"][rows, option],
            h[key][rows, option],
            v,
            sigma_v,
            self.cfg.deliberation_cost,
        )

    def side_values(
        self, heads: NumpyHeads, obs: np.ndarray, next_obs: np.ndarray, option: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The side heads at (s_t, w_t) and their arrival values at s_{t+1} with w_t, (B, K)
        each: sigma_U for the variance targets; for "moment" (M = E[G^2]) the arrival second
        moment sigma_U + U^2 of the variance M - Q^2 (the law of total variance)."""
        rows = np.arange(len(option))
        with torch.no_grad():
            at_s = self.net.side_sigma(torch.as_tensor(obs, dtype=torch.float32)).double()
            at_next = self.net.side_sigma(torch.as_tensor(next_obs, dtype=torch.float32))
        h = heads(next_obs)
        now, arriving = at_s.numpy()[rows, :, option], np.empty((len(option), at_s.shape[1]))
        for k, name in enumerate(self.cfg.side_targets):
            x = at_next[:, k].double().numpy()
            if head_target(name) == "moment":
                u, sigma_u, _, _ = self.arrival({**h, "x": x - h["q"] ** 2}, option, "x")
                arriving[:, k] = sigma_u + u**2
            else:
                arriving[:, k] = self.arrival({**h, "x": x}, option, "x")[1]
        return now, arriving

    def collect(self) -> Rollout:
        """Run the policy for ``n_steps`` steps in every environment."""
        n, T = self.cfg.num_envs, self.cfg.n_steps
        obs_dim = self.obs.shape[1]
        keys = ("logp_a", "chosen", "switch", "logp_w", "q", "sigma", "v", "sigma_v")
        buf = {k: np.zeros((T, n)) for k in (*keys, "rewards", "terminated", "cut")}
        obs_b, next_b = np.zeros((T, n, obs_dim)), np.zeros((T, n, obs_dim))
        act_shape = () if self.discrete else self.envs.single_action_space.shape
        actions = np.zeros((T, n, *act_shape))
        options = np.zeros((T, n), dtype=np.int64)
        space = self.envs.single_action_space
        heads = self.acting_heads()
        for t in range(T):
            step = self.act(heads, self.obs)
            self.option = step["option"]
            env_action = (
                step["action"] if self.discrete else np.clip(step["action"], space.low, space.high)
            )
            raw_next, reward, term, trunc, next_raw = self.envs.step(env_action)
            done = term | trunc
            ended = bool(done.any())
            self.episode_return += reward
            if ended:
                for i in np.flatnonzero(done):
                    returns = self.recent_returns[-99:]
                    self.recent_returns = [*returns, float(self.episode_return[i])]
            obs_b[t], actions[t], options[t] = self.obs, step["action"], step["option"]
            for k in keys:
                buf[k][t] = step[k]
            buf["rewards"][t] = self.scale(reward, done)
            buf["terminated"][t], buf["cut"][t] = term, done
            self.obs = self.normalise(raw_next, update=True)
            next_b[t] = self.normalise(next_raw, update=False) if ended else self.obs
            self.episode_start = done
            if ended:
                self.episode_return[done] = 0.0
            self.global_step += n
        u, sigma_u, term_adv = (
            x.reshape(T, n)
            for x in self.at_arrival(heads, next_b.reshape(T * n, obs_dim), options.reshape(-1))
        )
        side = side_u_next = None
        if self.cfg.side_targets:
            side, side_u_next = (
                x.reshape(T, n, -1)
                for x in self.side_values(
                    heads,
                    obs_b.reshape(T * n, obs_dim),
                    next_b.reshape(T * n, obs_dim),
                    options.reshape(-1),
                )
            )
        return Rollout(
            side=side,
            side_u_next=side_u_next,
            obs=obs_b,
            next_obs=next_b,
            actions=actions,
            options=options,
            u_next=u,
            sigma_u_next=sigma_u,
            term_adv=term_adv,
            **buf,
        )

    # -- learning ------------------------------------------------------------------------

    def advantages(self, ro: Rollout) -> dict[str, np.ndarray]:
        """A_Q, A_sigma, the policy and option advantages and the critic targets
        (``returns.option_critic_advantages``)."""
        cfg = self.cfg
        return option_critic_advantages(
            ro.rewards,
            ro.terminated,
            ro.cut,
            ro.switch,
            ro.q,
            ro.sigma,
            ro.v,
            ro.sigma_v,
            ro.u_next,
            ro.sigma_u_next,
            cfg.gamma,
            cfg.gae_lambda,
            cfg.psi,
            cfg.deliberation_cost,
            cfg.variance_target,
            cfg.variance_lambda,
            {
                name: (ro.side[..., k], ro.side_u_next[..., k])
                for k, name in enumerate(cfg.side_targets)
                if ro.side is not None and ro.side_u_next is not None
            },
        )

    def batch(self, ro: Rollout, extra: dict[str, np.ndarray]) -> Minibatch:
        """The rollout and its advantages as flat tensors, one row per (step, environment).

        Rollout-level constants of the option and termination losses are added here: the option
        advantage normalised over the rollout's choice rows, and per-row weights that make
        each loss, summed over one epoch's minibatches, the mean over the rollout's choice rows
        (option policy) and non-terminal next states (terminations)."""
        cfg = self.cfg
        B = cfg.batch_size
        chosen, live = ro.chosen.reshape(-1), 1.0 - ro.terminated.reshape(-1)
        flat = {
            "obs": ro.obs.reshape(B, -1),
            "next_obs": ro.next_obs.reshape(B, -1),
            "actions": ro.actions.reshape(B, *ro.actions.shape[2:]),
            **{k: getattr(ro, k).reshape(-1) for k in ("options", "logp_a", "logp_w", "term_adv")},
            **{k: extra[k].reshape(-1) for k in ("adv", "ret_q", "ret_sigma")},
            "adv_option_n": choice_normalised(
                extra["adv_option"].reshape(-1), chosen, cfg.norm_adv
            ),
            "option_weight": chosen * cfg.n_minibatches / max(chosen.sum(), 1.0),
            "term_weight": live * cfg.n_minibatches / max(live.sum(), 1.0),
            "ret_side": np.stack(
                [extra[f"ret_side_{name}"].reshape(-1) for name in cfg.side_targets], axis=1
            )
            if cfg.side_targets
            else np.zeros((B, 0)),
        }
        data = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in flat.items()}
        data["options"] = data["options"].long()
        if self.discrete:
            data["actions"] = data["actions"].long()
        return Minibatch(**data)

    def losses(self, mb: Minibatch) -> dict[str, torch.Tensor]:
        """All loss terms of one minibatch (see docs/deep.md); the intra-option advantage is
        normalised over the minibatch, as PPO does."""
        cfg, net = self.cfg, self.net
        rows, options = torch.arange(mb.obs.shape[0]), mb.options
        h = net.heads(mb.obs, with_beta=False)
        if net.discrete:
            log_pi = torch.log_softmax(h["pi_out"][rows, options], -1)
            logp = log_pi.gather(1, mb.actions[:, None])[:, 0]
            entropy = -(log_pi.exp() * log_pi).sum(-1).mean()
        else:
            log_std = net.log_std[options]
            z = (mb.actions - h["pi_out"][rows, options]) / log_std.exp()
            logp = (-0.5 * z * z - log_std).sum(-1) - 0.5 * net.action_dim * LOG_2PI
            entropy = log_std.sum(-1).mean() + 0.5 * net.action_dim * (1.0 + LOG_2PI)
        log_ratio = logp - mb.logp_a
        pg = surrogate(log_ratio, normalised(mb.adv, cfg.norm_adv), cfg.clip)

        log_mu = torch.log_softmax(h["option_logits"], -1)
        option_entropy = -(log_mu.exp() * log_mu).sum(-1).mean()
        option_pg = torch.zeros(())
        if cfg.n_options > 1:
            logp_w = log_mu.gather(1, options[:, None])[:, 0]
            option_pg = weighted_surrogate(
                logp_w - mb.logp_w, mb.adv_option_n, cfg.clip, mb.option_weight
            )

        value = 0.5 * ((h["q"][rows, options] - mb.ret_q) ** 2).mean()
        variance = variance_loss(
            h["sigma"][rows, options], mb.ret_sigma, cfg.variance_loss, cfg.variance_loss_beta
        )
        side_variance = torch.zeros(())
        if net.side_targets:
            side = net.side_sigma(mb.obs)[rows, :, options]
            side_variance = side_variance_loss(
                side, mb.ret_side, tuple(map(head_loss, net.side_targets)), cfg.variance_loss_beta
            )

        term = torch.zeros(())
        if cfg.n_options > 1:
            beta = net.beta(mb.next_obs)[rows, options]
            term = (mb.term_weight * beta * mb.term_adv).sum()

        total = (
            pg
            + option_pg
            + cfg.vf_coef * value
            + term
            - cfg.ent_coef * entropy
            - cfg.option_ent_coef * option_entropy
        )
        with torch.no_grad():
            ratio = log_ratio.exp()
            approx_kl = ((ratio - 1.0) - log_ratio).mean()
            clip_fraction = ((ratio - 1.0).abs() > cfg.clip).float().mean()
        return {
            "total": total,
            "variance": cfg.sigma_coef * (variance + side_variance),
            "policy": pg,
            "option_policy": option_pg,
            "value": value,
            "variance_raw": variance,
            "side_variance_raw": side_variance,
            "termination": term,
            "entropy": entropy,
            "option_entropy": option_entropy,
            "approx_kl": approx_kl,
            "clip_fraction": clip_fraction,
        }

    def learn(self, ro: Rollout) -> dict[str, float]:
        """``n_epochs`` epochs of minibatch updates on one rollout; returns the loss terms
        averaged over all minibatches and the rollout's diagnostics."""
        cfg = self.cfg
        extra, data, lr = self.prepare_update(ro)
        size = cfg.batch_size // cfg.n_minibatches
        self.fused.read()
        packed = self.fused.pack(data)
        sums = torch.zeros(len(TERM_NAMES))
        for _ in range(cfg.n_epochs):
            shuffled = packed.rows(self.epoch_order())  # minibatches are then views
            for start in range(0, cfg.batch_size, size):
                sums += self.fused(shuffled.rows(slice(start, start + size)), lr)
        self.fused.write()
        return self.finish_update(ro, extra, sums)

    def prepare_update(self, ro: Rollout) -> tuple[dict[str, np.ndarray], Minibatch, torch.Tensor]:
        """Before an update: the learning rate of this update, lr0 (1 - update / n_updates)
        when annealed (set and returned), the advantages and the rollout as one batch."""
        cfg = self.cfg
        if cfg.anneal_lr:
            for group in self.optimizer.param_groups:
                group["lr"] = cfg.learning_rate * (1.0 - self.update / cfg.n_updates)
        extra = self.advantages(ro)
        lr = torch.tensor(self.optimizer.param_groups[0]["lr"])
        return extra, self.batch(ro, extra), lr

    def epoch_order(self) -> torch.Tensor:
        """The order of the rollout's rows in one epoch: a permutation from the run's generator."""
        return torch.randperm(self.cfg.batch_size, generator=self.generator)

    def finish_update(
        self, ro: Rollout, extra: dict[str, np.ndarray], sums: torch.Tensor
    ) -> dict[str, float]:
        """After an update: count it; the loss terms averaged over its minibatches (``sums``,
        in ``TERM_NAMES`` order) and the rollout's diagnostics."""
        cfg = self.cfg
        self.update += 1
        count = cfg.n_epochs * cfg.n_minibatches
        stats = dict(zip(TERM_NAMES, (sums / count).tolist(), strict=True))
        stats |= rollout_diagnostics(ro, extra, cfg.psi)
        stats |= side_head_fits(ro, extra, cfg.side_targets)
        if self.fused.ahead is not None:  # which updates ran the package (the first may not)
            stats["aot_update"] = float(self.fused.kind == "aot")
        for w in range(cfg.n_options):
            stats[f"option_{w}_share"] = float((ro.options == w).mean())
        for k, name in enumerate(cfg.side_targets):
            if ro.side is not None:
                stats[f"side_mean_{name}"] = float(ro.side[..., k].mean())
        return stats

    # -- checkpoints ---------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_KIND,
            "safeoc_version": safeoc.__version__,
            "model": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "obs_rms": self.obs_rms.state(),
            "ret_rms": self.ret_rms.state(),
            "running_return": torch.tensor(self.running_return),
            "torch_rng": self.generator.get_state(),
            "rng": torch.as_tensor(generator_state(self.rng).astype(np.int64)),
            "envs": [
                {k: torch.as_tensor(v) for k, v in snap.items()} for snap in self.envs.snapshots()
            ],
            "obs": torch.as_tensor(self.obs),
            "option": torch.as_tensor(self.option),
            "episode_start": torch.as_tensor(self.episode_start),
            "episode_return": torch.tensor(self.episode_return),
            "recent_returns": torch.tensor(self.recent_returns, dtype=torch.float64),
            "global_step": torch.tensor(self.global_step),
            "update": torch.tensor(self.update),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a ``state_dict``; one that does not fit this run's config (other options,
        another environment, missing entries) is a ``CheckpointError`` in one line."""
        try:
            self.restore(state)
        except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as err:
            if isinstance(err, CheckpointError):
                raise
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            raise CheckpointError(
                f"the checkpoint does not fit this run's config ({self.cfg.env}, "
                f"{self.cfg.n_options} options): {type(err).__name__} {first[:160]}"
            ) from None

    def restore(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.obs_rms.load(state["obs_rms"])
        self.ret_rms.load(state["ret_rms"])
        self.running_return = state["running_return"].numpy().copy()
        self.generator.set_state(state["torch_rng"])
        self.rng = generator_from_state(state["rng"].numpy().astype(np.uint64))
        if len(state["envs"]) != self.cfg.num_envs:
            raise CheckpointError(f"the checkpoint holds {len(state['envs'])} environments")
        restarted = self.envs.restore(
            [{k: v.numpy() for k, v in snap.items()} for snap in state["envs"]]
        )
        self.obs = state["obs"].numpy().copy()
        self.option = state["option"].numpy().copy()
        self.episode_start = state["episode_start"].numpy().copy()
        self.episode_return = state["episode_return"].numpy().copy()
        for i, raw in enumerate(restarted):  # an environment that cannot be snapshotted
            if raw is not None:
                self.obs[i] = self.normalise(np.asarray(raw, dtype=np.float64)[None], False)[0]
                self.episode_start[i] = True
                self.episode_return[i] = 0.0
                self.running_return[i] = 0.0
        self.recent_returns = state["recent_returns"].tolist()
        self.global_step, self.update = int(state["global_step"]), int(state["update"])


SIGMA_FLOOR = 1e-8  # added to sigma inside the gamma and beta-nll losses: log 0 never occurs


def variance_loss(sigma: torch.Tensor, y: torch.Tensor, loss: str, beta: float) -> torch.Tensor:
    """One variance head's loss on a minibatch, the mean over its rows of

        mse:       (sigma - y)^2 / 2
        gamma:     y / s + log s,                 s = sigma + SIGMA_FLOOR
        beta-nll:  sg(s)^beta (y / s + log s)     (Seitzer et al., 2022; sg: stopped gradient)

    Each is minimised, state by state, at sigma = E[y | s, w] (for the last two, less the floor
    of 1e-8): d/dsigma is (sigma - y) for mse and sg(s)^beta (s - y) / s^2 for the others, zero
    in expectation exactly there. With sigma = softplus(z), d/dz of the gamma loss is
    sigmoid(z) (1 - y / s) / s ~ (1 - y / s) where sigma is small: a relative error, so a
    state of variance 0.01 is fitted as surely as one of 1 (mse's (sigma - y) sigmoid(z) fades
    there). ``y`` is a variance target (>= 0; clipped at 0 against rounding)."""
    if loss == "mse":
        return 0.5 * ((sigma - y) ** 2).mean()
    s = sigma + SIGMA_FLOOR
    deviance = y.clamp_min(0.0) / s + torch.log(s)
    if loss == "beta-nll":
        deviance = deviance * s.detach() ** beta
    elif loss != "gamma":
        raise ValueError(f"unknown variance loss {loss!r}")
    return deviance.mean()


def side_variance_loss(
    side: torch.Tensor, y: torch.Tensor, losses: tuple[str, ...], beta: float
) -> torch.Tensor:
    """The side heads' losses summed, (B, K) values and targets, head k by ``losses[k]``
    (``variance_loss``); the squared-error heads together, as one mean per column."""
    mse = [k for k, loss in enumerate(losses) if loss == "mse"]
    total = torch.zeros(())
    if mse:
        picked = slice(None) if len(mse) == len(losses) else torch.tensor(mse)
        total = 0.5 * ((side[:, picked] - y[:, picked]) ** 2).mean(0).sum()
    for k, loss in enumerate(losses):
        if loss != "mse":
            total = total + variance_loss(side[:, k], y[:, k], loss, beta)
    return total


LOG_2PI = math.log(2.0 * math.pi)
# The loss terms ``SafePPOC.losses`` returns, in the order the update steps return them.
TERM_NAMES = (
    "total",
    "variance",
    "policy",
    "option_policy",
    "value",
    "variance_raw",
    "side_variance_raw",
    "termination",
    "entropy",
    "option_entropy",
    "approx_kl",
    "clip_fraction",
)


def silence_profiler_note() -> None:
    """Drop torch.compile's warning that the profiler marks inside ``Optimizer.step`` are
    ignored (they are only profiler labels; the warning would be every run's first line)."""
    logger = logging.getLogger("torch._dynamo.variables.ctx_manager")
    if not any(isinstance(f, ProfilerNoteFilter) for f in logger.filters):
        logger.addFilter(ProfilerNoteFilter())


class ProfilerNoteFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Profiler record function")


def normalised(adv: torch.Tensor, normalise: bool) -> torch.Tensor:
    """(adv - mean) / (std + 1e-8) over the rows (unbiased std); unchanged when ``normalise``
    is off or there is a single row."""
    if not normalise or adv.shape[0] < 2:
        return adv
    return (adv - adv.mean()) / (adv.std() + 1e-8)


def choice_normalised(adv: np.ndarray, chosen: np.ndarray, normalise: bool) -> np.ndarray:
    """The option advantage normalised with the mean and unbiased std of the rollout's choice
    rows (of all its rows when fewer than two are choices); zero outside the choice rows."""
    if not normalise:
        return adv * chosen
    rows = adv[chosen > 0] if (chosen > 0).sum() >= 2 else adv
    return chosen * (adv - rows.mean()) / (rows.std(ddof=1) + 1e-8)


def clipped_loss(log_ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's per-row loss -min(rho A, clip(rho, 1 - eps, 1 + eps) A), rho = exp(log_ratio)."""
    ratio = log_ratio.exp()
    return -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv)


def surrogate(log_ratio: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's clipped surrogate loss, the mean over the rows."""
    return clipped_loss(log_ratio, adv, clip).mean()


def weighted_surrogate(
    log_ratio: torch.Tensor, adv: torch.Tensor, clip: float, weight: torch.Tensor
) -> torch.Tensor:
    """PPO's clipped surrogate loss, sum_rows weight * loss."""
    return (weight * clipped_loss(log_ratio, adv, clip)).sum()


def explained_variance(prediction: np.ndarray, target: np.ndarray) -> float:
    """1 - Var[target - prediction] / Var[target] (nan when the target is constant)."""
    var = float(np.var(target))
    return float("nan") if var == 0 else 1.0 - float(np.var(target - prediction)) / var


def log_target_over_sigma(sigma: np.ndarray, target: np.ndarray) -> float:
    """log mean(y / sigma) over a rollout's rows: 0 when the head fits E[y] at every state in
    relative terms (E[y | s] / sigma(s) = 1), whatever the scale; > 0 when it is too small
    where its targets are, < 0 too large."""
    ratio = np.maximum(target, 0.0) / np.maximum(sigma, 1e-12)
    return float(np.log(max(float(ratio.mean()), 1e-300)))


def side_head_fits(
    ro: Rollout, extra: dict[str, np.ndarray], names: tuple[str, ...]
) -> dict[str, float]:
    """Per side head: the explained variance of its targets and ``log_target_over_sigma``."""
    if ro.side is None:
        return {}
    out = {}
    for k, name in enumerate(names):
        x, y = ro.side[..., k], extra[f"ret_side_{name}"]  # for "moment": E[G^2], its own
        out[f"explained_variance_side_{name}"] = explained_variance(x, y)
        out[f"log_target_over_sigma_side_{name}"] = log_target_over_sigma(x, y)
    return out


def rollout_diagnostics(ro: Rollout, extra: dict[str, np.ndarray], psi: float) -> dict[str, float]:
    """What the variance penalty does to one rollout, and how well the critics fit it:
    std(psi A_sigma) / std(A_Q), corr(A_Q - psi A_sigma, A_Q), the explained variance of the
    Q and sigma targets, the mean sigma against the mean squared deviation of the realised
    return from Q (``sigma_over_return_deviation``: about 1 when sigma has the return's
    variance; explained variance does not show a sigma that is several times too large), the
    option switches and the mean |TD error|."""
    a_q, a_sigma = extra["a_q"].reshape(-1), extra["a_sigma"].reshape(-1)
    adv = extra["adv"].reshape(-1)
    spread = float(a_q.std())
    corr = float(np.corrcoef(adv, a_q)[0, 1]) if spread > 0 and adv.std() > 0 else float("nan")
    choice_rate = float(ro.chosen.mean())
    return {
        "psi_adv_ratio": float(psi * a_sigma.std() / spread) if spread > 0 else float("nan"),
        "adv_corr": corr,
        "explained_variance_q": explained_variance(ro.q, extra["ret_q"]),
        "explained_variance_sigma": explained_variance(ro.sigma, extra["ret_sigma"]),
        "log_target_over_sigma": log_target_over_sigma(ro.sigma, extra["ret_sigma"]),
        "sigma_mean": float(ro.sigma.mean()),
        "return_deviation_mean": float(extra["ret_dev1"].mean()),
        "sigma_over_return_deviation": float(
            ro.sigma.mean() / max(extra["ret_dev1"].mean(), 1e-12)
        ),
        "termination_rate": choice_rate,
        "mean_option_duration": 1.0 / max(choice_rate, 1e-9),
        "abs_td_mean": float(np.abs(extra["delta"]).mean()),
    }
