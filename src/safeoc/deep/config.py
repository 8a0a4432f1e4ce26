"""Settings of Safe-PPOC: a frozen dataclass, checked on creation, with one docstring per
field (its first line is the field's command-line help). Kept apart from ``ppoc.py`` so that
reading or checking settings needs no PyTorch."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Literal

from safeoc.checks import check_bool, check_int, check_number
from safeoc.io import require_fields
from safeoc.returns import ACTING_TARGETS, VARIANCE_LOSSES, VARIANCE_TARGETS, head_name

# From 20 default rollouts the compiled update pays for its first compilation (measured in
# benchmarks/RESULTS.md: a 40,960-step run ~1.5x faster with the compile cache warm).
COMPILE_FROM_STEPS = 40_960
MAX_OPTIONS = 1024
# Settings that change how fast a run goes, not what it computes: a saved config may lack them.
OPERATIONAL_FIELDS = frozenset(
    {"threads", "checkpoint_every", "compile", "compiler", "compile_start", "subprocess_envs"}
)
COMPILERS = ("torch", "aot")
COMPILE_STARTS = ("wait", "eager")


@dataclass(frozen=True)
class PPOCConfig:
    """Settings of Safe-PPOC (defaults: the PPOC reference, 2 options, psi 0). Each field's
    docstring: its first line is its command-line help, the rest the detail."""

    env: str = "Hopper-v5"
    """Gymnasium id (Box observations; Box or Discrete actions)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Environment arguments, as JSON on the command line, e.g. '{"frame_skip": 5}'."""
    num_envs: int = 1
    """Parallel environments."""
    total_steps: int = 1_000_000
    """Environment steps of the run (all environments together)."""
    seed: int = 0
    """Seed of the network, the generators and the environments."""
    n_options: int = 2
    """Options; 1 is plain PPO."""
    psi: float = 0.0
    """Variance penalty psi, in scaled-reward units (0: PPOC; < 0 risk-seeking)."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.95
    """GAE lambda, for A_Q and A_sigma alike."""
    n_steps: int = 2048
    """Rollout length per environment."""
    n_epochs: int = 10
    """Epochs per update."""
    n_minibatches: int = 32
    """Minibatches per epoch."""
    learning_rate: float = 3e-4
    """Adam learning rate."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over the run."""
    clip: float = 0.2
    """PPO clip range epsilon."""
    vf_coef: float = 0.5
    """Weight of the critic loss."""
    sigma_coef: float = 0.5
    """Weight of the variance-critic loss."""
    variance_target: Literal["td", "deviation", "dve"] = "deviation"
    """Variance critic's target: deviation, td (the paper's), dve (docs/deep.md).

    deviation (the default, chosen by the Monte Carlo oracle of the critic study): the squared
    deviation of the lambda-return from Q with the variance bootstrapped where it bootstraps
    (lambda: ``variance_lambda``); td: reward delta^2, discount gamma^2 (Theorem 1), which
    counts Q's error at every future state; dve: Sherstan et al.'s direct estimator of the
    lambda-return's variance (reward delta^2, discount (gamma lambda)^2)."""
    variance_lambda: float = 1.0
    """Lambda of the deviation target (1: the return to the rollout's end)."""
    variance_loss: Literal["mse", "gamma", "beta-nll"] = "mse"
    """Variance critic's loss: mse, gamma or beta-nll (each fits E[target]; docs/deep.md).

    mse: (sigma - y)^2 / 2, whose gradient is an absolute error, so the few high-variance
    states dominate it; gamma: the Gamma deviance y / sigma + log sigma, whose gradient is a
    relative error (1 - y / sigma), so every scale is fitted alike; beta-nll: the gamma loss
    weighted by a stopped sigma^beta (Seitzer et al., 2022; ``variance_loss_beta``), between
    the two. All three are minimised, state by state, at sigma = E[y]."""
    variance_loss_beta: float = 0.5
    """beta of the beta-nll variance loss (0: the gamma loss; 2: mse's gradient)."""
    side_variance_heads: bool = False
    """Also train every other target's variance critic on the same data, for diagnosis.

    Each side head has its own trunk and gradient clip; psi acts through ``variance_target``
    only, so the run is otherwise the same (``safeoc check-critic`` compares all heads)."""
    side_variance_losses: bool = False
    """Also train the acting target's variance critic with every other loss, for diagnosis.

    Side heads as ``side_variance_heads``' (own trunk, own clip, read by nothing psi acts
    through), named ``target:loss``; with ``side_variance_heads`` both sets are trained."""
    network: Literal["auto", "mlp", "cnn", "cnn-shared"] = "auto"
    """Trunks: auto (cnn for H x W x C images, else mlp), mlp, cnn or cnn-shared.

    mlp: 2x64 tanh; cnn: MinAtar's network (one 3x3 convolution of 16 channels, then 128 units)
    in each of the three trunks; cnn-shared: one such trunk for critic and actor, read by the
    variance critic through a stopped gradient. Images are scaled to [0, 1] instead of
    normalised by running statistics."""
    ent_coef: float = 0.0
    """Action entropy bonus."""
    option_ent_coef: float = 0.01
    """Option-policy entropy bonus."""
    deliberation_cost: float = 0.0
    """Termination cost xi."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, per group (variance critic; each side head; the rest)."""
    variance_max_grad_norm: float | None = None
    """Gradient-norm clip of the variance critic's group and each side head's (none: as
    max_grad_norm; 0: no clip).

    A clip at a fixed norm cuts the rare large gradients of the scale-free losses (gamma,
    beta-nll) on targets that are mostly tiny with rare large values, and so moves their fixed
    point below E[target] (benchmarks/variance_loss_rare_events.py); unclipped they fit it."""
    norm_adv: bool = True
    """Normalise the advantages."""
    normalize_obs: bool = True
    """Normalise observations by running statistics."""
    obs_clip: float = 5.0
    """Clip of the normalised observations."""
    scale_rewards: bool = True
    """Scale rewards by the running std of the discounted return."""
    reward_clip: float = 10.0
    """Clip of the scaled rewards."""
    sign_rewards: bool | None = None
    """Train on the sign of each reward (none: on for ALE games); logged returns stay the game's.

    The Atari convention (Mnih et al., 2015): sign(r) in {-1, 0, 1} replaces r before the
    reward scaling; every logged and evaluated return is still the sum of the game's rewards."""
    threads: int = 1
    """PyTorch threads."""
    checkpoint_every: int = 10
    """Updates between checkpoints."""
    compile: bool | None = None
    """torch.compile the update (none: on for runs of 40,960 steps or more)."""
    compiler: Literal["torch", "aot"] = "aot"
    """How a compiled update is built: aot (once, cached on disk) or torch (torch.compile).

    aot: the update's graph is compiled once ahead of time into a package cached on disk
    (beside Inductor's cache) and loaded by later runs in milliseconds, without tracing it again
    (torch.compile spends ~3-6 s on that in every process); the first run of a setting on a
    machine builds it (``compile_start``). torch: torch.compile in every process, from the
    first update."""
    compile_start: Literal["wait", "eager"] = "wait"
    """No aot package yet: wait for its build, or start eagerly (the numbers then depend on timing).

    wait (the default): the package is built (or another process's build of it awaited) before
    the first update, so every update runs it and a seed's numbers do not depend on the cache
    or on timing; the first run of a setting on a machine waits for the build once. eager: the
    run updates eagerly while the package is built in the background and switches to it once it
    is there: it starts sooner, but its numbers then depend on when the build ends (the eager
    and compiled updates round differently; ``aot_update`` in progress.csv says which ran)."""
    subprocess_envs: bool = False
    """Step each environment in its own process, on its own core."""

    def __post_init__(self) -> None:
        if not isinstance(self.env, str):
            raise ValueError(f"env must be an environment id, got {self.env!r}")
        if not isinstance(self.env_kwargs, dict):
            raise ValueError(f"env_kwargs must be a table of arguments, got {self.env_kwargs!r}")
        for name in (
            "num_envs",
            "total_steps",
            "n_options",
            "n_steps",
            "n_epochs",
            "n_minibatches",
            "threads",
            "checkpoint_every",
        ):
            check_int(name, getattr(self, name), 1)
        check_int("seed", self.seed, 0)
        if self.n_options > MAX_OPTIONS:
            raise ValueError(f"n_options must be at most {MAX_OPTIONS}, got {self.n_options}")
        if self.network not in ("auto", "mlp", "cnn", "cnn-shared"):
            raise ValueError(f"network must be auto, mlp, cnn or cnn-shared, got {self.network!r}")
        if self.variance_target not in ACTING_TARGETS:
            raise ValueError(
                f"variance_target must be one of {', '.join(ACTING_TARGETS)}, "
                f"got {self.variance_target!r}"
            )
        if self.variance_loss not in VARIANCE_LOSSES:
            raise ValueError(
                f"variance_loss must be one of {', '.join(VARIANCE_LOSSES)}, "
                f"got {self.variance_loss!r}"
            )
        check_number("variance_loss_beta", self.variance_loss_beta, 0.0, 2.0)
        for name in ("gamma", "gae_lambda", "variance_lambda"):
            check_number(name, getattr(self, name), 0.0, 1.0)
        check_number("psi", self.psi, -1e6, 1e6)
        check_number("learning_rate", self.learning_rate, 0.0, 1.0, open_low=True)
        check_number("clip", self.clip, 0.0, 10.0, open_low=True)
        for name in ("vf_coef", "sigma_coef", "ent_coef", "option_ent_coef", "deliberation_cost"):
            check_number(name, getattr(self, name), 0.0, 1e6)
        for name in ("max_grad_norm", "obs_clip", "reward_clip"):
            check_number(name, getattr(self, name), 0.0, 1e9, open_low=True)
        if self.variance_max_grad_norm is not None:
            check_number("variance_max_grad_norm", self.variance_max_grad_norm, 0.0, 1e9)
        for name in (
            "anneal_lr",
            "norm_adv",
            "normalize_obs",
            "scale_rewards",
            "subprocess_envs",
            "side_variance_heads",
            "side_variance_losses",
        ):
            check_bool(name, getattr(self, name))
        if self.sign_rewards not in (None, True, False):
            raise ValueError(
                f"sign_rewards must be true, false or null (auto), got {self.sign_rewards!r}"
            )
        if self.compile not in (None, True, False):
            raise ValueError(f"compile must be true, false or null (auto), got {self.compile!r}")
        if self.compiler not in COMPILERS:
            raise ValueError(
                f"compiler must be one of {', '.join(COMPILERS)}, got {self.compiler!r}"
            )
        if self.compile_start not in COMPILE_STARTS:
            raise ValueError(
                f"compile_start must be one of {', '.join(COMPILE_STARTS)}, "
                f"got {self.compile_start!r}"
            )
        if self.total_steps < self.n_steps * self.num_envs:
            raise ValueError(
                f"total_steps {self.total_steps} is below one rollout of "
                f"{self.n_steps * self.num_envs} steps (n_steps x num_envs)"
            )
        if (self.n_steps * self.num_envs) % self.n_minibatches:
            raise ValueError(
                f"n_steps x num_envs ({self.n_steps * self.num_envs}) must be a "
                f"multiple of n_minibatches ({self.n_minibatches})"
            )

    @property
    def clip_norms(self) -> tuple[float, float]:
        """The clip norms of the rest and of each variance group (inf: no clip)."""
        v = (
            self.max_grad_norm
            if self.variance_max_grad_norm is None
            else self.variance_max_grad_norm
        )
        return self.max_grad_norm, (v if v > 0 else float("inf"))

    @property
    def batch_size(self) -> int:
        return self.n_steps * self.num_envs

    @property
    def variance_head(self) -> str:
        """The name of the variance head psi acts through (``returns.head_name``)."""
        return head_name(self.variance_target, self.variance_loss)

    @property
    def side_targets(self) -> tuple[str, ...]:
        """The names of the side variance heads (``returns.head_name``): every other target
        with the acting head's loss (``side_variance_heads``), then the acting target with every
        other loss (``side_variance_losses``)."""
        names = []
        if self.side_variance_heads:
            names += [
                head_name(t, self.variance_loss)
                for t in VARIANCE_TARGETS
                if t != self.variance_target
            ]
        if self.side_variance_losses:
            names += [
                head_name(self.variance_target, loss)
                for loss in VARIANCE_LOSSES
                if loss != self.variance_loss
            ]
        return tuple(names)

    @property
    def compiled(self) -> bool:
        """Whether the update runs through ``torch.compile``: as set, or by default (None)
        for runs of at least ``COMPILE_FROM_STEPS`` steps, where its one-off cost of some
        seconds is small against the run."""
        if self.compile is not None:
            return self.compile
        return self.total_steps >= COMPILE_FROM_STEPS

    @property
    def signed_rewards(self) -> bool:
        """Whether training sees sign(r): as set, or by default (None) for ALE games."""
        if self.sign_rewards is not None:
            return self.sign_rewards
        return self.env.startswith("ALE/")

    @property
    def n_updates(self) -> int:
        return max(1, self.total_steps // self.batch_size)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "the config") -> PPOCConfig:
        """The config of a saved run (every field but the operational ones present)."""
        data = {k: v for k, v in data.items() if k not in ("trainer", "safeoc_version")}
        version = data.pop("config_version", 1)
        if version == 1:  # written before runs had env_kwargs
            data.setdefault("env_kwargs", {})
        if version <= 2:  # written before the variance target was a setting: the paper's
            data.setdefault("variance_target", "td")
            data.setdefault("variance_lambda", 1.0)
            data.setdefault("side_variance_heads", False)
        if version <= 3:  # written before the trunks were a setting: auto picks what they used
            data.setdefault("network", "auto")
        if version <= 4:  # written before rewards could be signed: auto, which is off for
            data.setdefault("sign_rewards", None)  # every environment those versions could run
        if version <= 5:  # written before the variance loss was a setting: the squared error
            data.setdefault("variance_loss", "mse")
            data.setdefault("variance_loss_beta", 0.5)
            data.setdefault("side_variance_losses", False)
        if version <= 6:  # written before the variance groups' clip was a setting: max_grad_norm
            data.setdefault("variance_max_grad_norm", None)
        # Written before the compiler was a setting: torch.compile was the one compiled path.
        data.setdefault("compiler", "torch")
        require_fields(data, {f.name for f in fields(cls)}, OPERATIONAL_FIELDS, where)
        try:
            return cls(**data)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
