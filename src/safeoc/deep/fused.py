"""The minibatch update of Safe-PPOC on one flat parameter vector: eager, or one compiled graph.

One call computes the gradient of the loss, clips it per parameter group and takes the Adam
step, on one flat vector that holds every parameter (and two more for Adam's moments):

    g_k   <- g_k * min(1, c / (||g_k|| + 1e-6))          for each group k (||.|| over the group)
    m     <- beta1 m + (1 - beta1) g,     v <- beta2 v + (1 - beta2) g^2,     t <- t + 1
    theta <- theta - lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)

These are the equations of ``torch.nn.utils.clip_grad_norm_`` per group followed by
``torch.optim.Adam`` (the tests hold the update to them). Short runs take the gradient by
autograd and the step eagerly; long runs compile all of it into one graph (``torch.func.grad``)
after a one-off compilation of some seconds, cached on disk: 3-5x faster on one CPU thread,
without the autograd engine and most per-operation dispatch. Neither uses ``torch.optim``,
whose first use imports the compiler (~1 s): Adam's moments live in ``AdamState``, in
``torch.optim.Adam``'s state-dict format. The flat state is read from the network and the
``AdamState`` before each rollout's update and written back after it, so checkpoints, acting
and either path see ordinary parameters and Adam state (a run may switch paths on resume).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from safeoc.deep.aot import AheadOfTime, LoadedStep, build_is_alive, building_marker

Batch = Any  # a NamedTuple of tensors with one row per sample (``ppoc.Minibatch``)
Losses = Callable[[Batch], dict[str, torch.Tensor]]


class PackedRows(NamedTuple):
    """A batch's tensors side by side in one float table, one row per sample."""

    table: torch.Tensor

    def rows(self, index: torch.Tensor | slice) -> PackedRows:
        return PackedRows(self.table[index])


class LossModule(nn.Module):
    """``losses`` as a module whose parameters are the network's, so that ``functional_call``
    can evaluate it at a flat parameter vector."""

    def __init__(self, net: nn.Module, losses: Losses) -> None:
        super().__init__()
        self.net = net
        self.losses = losses

    def forward(self, mb: Batch) -> dict[str, torch.Tensor]:
        return self.losses(mb)


class AdamState:
    """Adam's hyper-parameters and per-parameter moments, without ``torch.optim``: the
    ``param_groups``, ``state`` and state dict of a one-group ``torch.optim.Adam(params, lr,
    betas, eps, fused=True)``, so checkpoints written with either load into the other. It is
    never stepped itself: ``FusedAdamUpdate`` reads and writes its state."""

    def __init__(
        self,
        params: Iterable[nn.Parameter],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.params = list(params)
        self.param_groups: list[dict[str, Any]] = [
            {
                "lr": lr,
                "betas": betas,
                "eps": eps,
                "weight_decay": 0,
                "amsgrad": False,
                "maximize": False,
                "foreach": None,
                "capturable": False,
                "differentiable": False,
                "fused": True,
                "decoupled_weight_decay": False,
                "params": self.params,
            }
        ]
        self.state: dict[nn.Parameter, dict[str, torch.Tensor]] = {}

    def state_dict(self) -> dict[str, Any]:
        """``torch.optim.Adam.state_dict()``'s form: state by parameter index, the group with
        its parameters' indices."""
        index = {id(p): i for i, p in enumerate(self.params)}
        group = {k: v for k, v in self.param_groups[0].items() if k != "params"}
        return {
            "state": {index[id(p)]: dict(moments) for p, moments in self.state.items()},
            "param_groups": [{**group, "params": list(range(len(self.params)))}],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load a ``state_dict`` (of this class or of ``torch.optim.Adam``) for the same
        parameters; ``ValueError`` when it holds other parameters."""
        (group,) = state["param_groups"]
        if len(group["params"]) != len(self.params):
            raise ValueError(
                f"the optimizer state has {len(group['params'])} parameters, "
                f"the network {len(self.params)}"
            )
        position = {i: n for n, i in enumerate(group["params"])}
        moments = {}
        for i, saved in state["state"].items():
            if not saved:  # a parameter torch.optim never stepped
                continue
            p = self.params[position[int(i)]]
            if saved["exp_avg"].shape != p.shape:
                raise ValueError(f"an Adam moment of shape {tuple(saved['exp_avg'].shape)}")
            moments[p] = {k: v.detach().clone() for k, v in saved.items()}
        self.state = moments
        self.param_groups[0].update({k: v for k, v in group.items() if k != "params"})


def clipped_by_group(g: torch.Tensor, sizes: list[int], norms: tuple[float, ...]) -> torch.Tensor:
    """g_k * min(1, c_k / (||g_k|| + 1e-6)) for each group k of the last axis (``sizes``
    entries each, clip norms ``norms``): one gradient (n,), or one per seed (S, n)."""
    clipped = []
    for part, c in zip(torch.split(g, sizes, dim=-1), norms, strict=True):
        norm = torch.linalg.vector_norm(part, dim=-1, keepdim=True)
        clipped.append(part * torch.clamp(c / (norm + 1e-6), max=1.0))
    return torch.cat(clipped, dim=-1)


class FusedAdamUpdate:
    """Gradient, per-group clipping and the Adam step of one minibatch on the flat parameters:
    by autograd, eagerly, or compiled together (``compiled``).

    ``groups`` are the clipping groups (lists of the network's parameters, together all of
    them); ``optimizer`` holds Adam's hyper-parameters and state (``AdamState``, or a
    ``torch.optim.Adam``: only read and written here, never stepped).
    """

    def __init__(
        self,
        net: nn.Module,
        losses: Losses,
        term_names: tuple[str, ...],
        groups: tuple[list[nn.Parameter], ...],
        optimizer: AdamState | torch.optim.Adam,
        max_grad_norm: float | tuple[float, ...],
        compiled: bool = True,
        ahead: AheadOfTime | None = None,
    ) -> None:
        self.module = LossModule(net, losses)
        self.term_names = term_names
        self.columns: dict[str, tuple[int, int, torch.dtype, tuple[int, ...]]] = {}
        self.batch_type: type = tuple
        names = {id(p): f"net.{name}" for name, p in net.named_parameters()}
        self.params = [p for group in groups for p in group]
        if sorted(map(id, self.params)) != sorted(names):
            raise ValueError("the clipping groups must hold every parameter exactly once")
        self.names = [names[id(p)] for p in self.params]
        self.shapes = [p.shape for p in self.params]
        self.sizes = [p.numel() for p in self.params]
        self.group_sizes = [sum(p.numel() for p in group) for group in groups]
        self.optimizer = optimizer
        hyper = optimizer.param_groups[0]
        (self.beta1, self.beta2), self.eps = hyper["betas"], hyper["eps"]
        norms = (
            (max_grad_norm,) * len(groups)
            if isinstance(max_grad_norm, float | int)
            else max_grad_norm
        )
        if len(norms) != len(groups):
            raise ValueError(f"one clip norm per group: {len(norms)} for {len(groups)} groups")
        self.max_grad_norm = float(norms[0])
        self.clip_norms = tuple(float(c) for c in norms)
        n = sum(self.sizes)
        self.theta, self.m, self.v = torch.zeros(n), torch.zeros(n), torch.zeros(n)
        self.t = torch.zeros(())
        self.compiled = compiled
        self.frozen: torch.Tensor | None = None
        self.step: Callable[..., torch.Tensor] = self.eager_step
        self.isa_known = True
        self.ahead = ahead
        self.pending: Path | None = None  # a package being built, used once it is there
        self.kind = "eager"  # which path the last update took: eager, torch or aot
        if compiled:
            self.step = self.first_aot_step if ahead else self.first_compiled_step

    def total_loss(
        self, theta: torch.Tensor, mb: Batch
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """total + variance loss at the flat parameters ``theta``, and every loss term."""
        terms = self.loss_terms(theta, mb)
        stacked = torch.stack([terms[k].detach() for k in self.term_names])
        return terms["total"] + terms["variance"], stacked

    def loss_terms(self, theta: torch.Tensor, mb: Batch) -> dict[str, torch.Tensor]:
        """Every loss term at the flat parameters ``theta``."""
        parts = torch.split(theta, self.sizes)
        params = {
            name: x.view(shape)
            for name, x, shape in zip(self.names, parts, self.shapes, strict=True)
        }
        return functional_call(self.module, params, (mb,))

    def fused_step(
        self,
        theta: torch.Tensor,
        m: torch.Tensor,
        v: torch.Tensor,
        t: torch.Tensor,
        lr: torch.Tensor,
        packed: PackedRows,
    ) -> torch.Tensor:
        """One minibatch, the compiled path: the gradient by ``torch.func.grad``, then
        ``clip_and_step``; returns the loss terms (in ``term_names`` order) before the step."""
        g, terms = grad(self.total_loss, has_aux=True)(theta, self.unpack(packed))
        self.clip_and_step(g, theta, m, v, t, lr)
        return terms

    def first_compiled_step(self, *args: Any) -> torch.Tensor:
        """Compile ``fused_step`` at the first minibatch, not when the agent is built: the
        compiler's import (~1 s) then falls in the first update, and the first rollout starts
        that much sooner."""
        self.isa_known = trust_probed_vector_isa()
        # A C++ wrapper around the compiled kernels: ~20% off each update against Python's.
        self.step = torch.compile(self.fused_step, dynamic=False, options={"cpp_wrapper": True})
        self.kind = "torch"
        return self.step(*args)

    def first_aot_step(self, *args: Any) -> torch.Tensor:
        """At the first minibatch of a run compiled ahead of time: load the package of this
        update's graph. One not built yet is built first (``AheadOfTime.wait_for``: every
        update then runs it; a failed build leaves the whole run eager, with a warning), or with
        ``compile_start="eager"`` built in the background while the run goes on eagerly until
        it is there (``read`` switches at the start of an update). Frozen parameters (a mask
        baked into the graph) take ``torch.compile`` instead."""
        ahead = self.ahead
        assert ahead is not None
        if self.frozen is not None:
            return self.first_compiled_step(*args)
        path = self.package_path_for(ahead, args[5].table)
        if not path.is_file() and ahead.waits and not ahead.wait_for(path):
            warn_failed_build(path)
            self.step = self.eager_step
        elif path.is_file():
            self.step, self.kind = LoadedStep(path), "aot"
        else:
            ahead.start_build(path)
            self.step, self.pending = self.eager_step, path
        return self.step(*args)

    def switch_when_built(self, path: Path) -> None:
        """At the start of an update: take the package once it is there; build it here if the
        other process that was building it is gone; stay eager for good (with a warning naming
        the build's log) if this process's build of it failed."""
        if path.is_file():
            self.step, self.kind, self.pending = LoadedStep(path), "aot", None
        elif self.ahead is not None and self.ahead.build is None:
            if not build_is_alive(building_marker(path)):
                self.ahead.start_build(path)
        elif self.ahead is not None and self.ahead.failed():
            self.pending = None
            warn_failed_build(path)

    def graph_shapes(self, table: torch.Tensor) -> dict[str, Any]:
        """Everything of this update besides the run's settings that its graph depends on."""
        return {
            "table": list(table.shape),
            "columns": self.columns,
            "batch": self.batch_type.__name__,
            "params": list(zip(self.names, self.sizes, strict=True)),
            "groups": self.group_sizes,
            "terms": self.term_names,
            "adam": [self.beta1, self.beta2, self.eps, self.max_grad_norm],
        } | ({"clips": list(self.clip_norms)} if len(set(self.clip_norms)) > 1 else {})

    def package_path_for(self, ahead: AheadOfTime, table: torch.Tensor) -> Path:
        return ahead.package_path(self.graph_shapes(table))

    def eager_step(
        self,
        theta: torch.Tensor,
        m: torch.Tensor,
        v: torch.Tensor,
        t: torch.Tensor,
        lr: torch.Tensor,
        packed: PackedRows,
    ) -> torch.Tensor:
        """One minibatch, the eager path: the gradient by autograd, then ``clip_and_step``."""
        leaf = theta.detach().requires_grad_()
        loss, terms = self.total_loss(leaf, self.unpack(packed))
        (g,) = torch.autograd.grad(loss, leaf)
        with torch.no_grad():
            self.clip_and_step(g, theta, m, v, t, lr)
        return terms

    def clip_and_step(
        self,
        g: torch.Tensor,
        theta: torch.Tensor,
        m: torch.Tensor,
        v: torch.Tensor,
        t: torch.Tensor,
        lr: torch.Tensor,
    ) -> None:
        """The equations of the module docstring after the gradient g, in place on theta, m,
        v and t. Parameters that do not require a gradient (``frozen``) count in no norm and
        keep their values, as ``torch.optim`` leaves a parameter without a gradient (their
        moments here are never written back: ``write``)."""
        frozen = self.frozen
        if frozen is not None:
            g = g.masked_fill(frozen, 0.0)
            before = theta.clone()
        self.adam_step(clipped_by_group(g, self.group_sizes, self.clip_norms), theta, m, v, t, lr)
        if frozen is not None:
            theta.copy_(torch.where(frozen, before, theta))

    def adam_step(
        self,
        g: torch.Tensor,
        theta: torch.Tensor,
        m: torch.Tensor,
        v: torch.Tensor,
        t: torch.Tensor,
        lr: torch.Tensor,
    ) -> None:
        """Adam's step of the module docstring after the clipped gradient g, in place on theta,
        m, v and t; element by element, so the same on a leading seed axis (``SeedAxisUpdate``)."""
        t.add_(1.0)
        m.mul_(self.beta1).add_(g, alpha=1.0 - self.beta1)
        v.mul_(self.beta2).addcmul_(g, g, value=1.0 - self.beta2)
        denom = v.sqrt() / torch.sqrt(1.0 - self.beta2**t) + self.eps
        theta.sub_(lr / (1.0 - self.beta1**t) * m / denom)

    def __call__(self, packed: PackedRows, lr: torch.Tensor) -> torch.Tensor:
        """Update on a minibatch of ``pack``'s rows."""
        terms = self.step(self.theta, self.m, self.v, self.t, lr, packed)
        if not self.isa_known:
            self.isa_known = remember_vector_isa()
        return terms

    def pack(self, data: Batch) -> PackedRows:
        """The rollout's tensors as one float table, one row per sample (fewer tensors make
        shuffling, slicing and the compiled call's input checks cheaper); ``unpack`` undoes it."""
        columns, start = {}, 0
        for key, x in data._asdict().items():
            width = x[0].numel()
            columns[key] = (start, start + width, x.dtype, tuple(x.shape[1:]))
            start += width
        self.columns, self.batch_type = columns, type(data)
        rows = data[0].shape[0]
        return PackedRows(torch.cat([x.reshape(rows, -1).float() for x in data], dim=1))

    def unpack(self, packed: PackedRows) -> Batch:
        table = packed.table
        return self.batch_type(
            **{
                key: table[:, a:b].reshape(table.shape[0], *shape).to(dtype)
                for key, (a, b, dtype, shape) in self.columns.items()
            }
        )

    def read(self) -> None:
        """Load the flat state from the network's parameters and the optimizer's state (zero
        moments for a parameter without any, as a fresh Adam's), and which entries belong to
        parameters that do not require a gradient (None when none do)."""
        if self.pending is not None:
            self.switch_when_built(self.pending)
        with torch.no_grad():
            torch.cat([p.reshape(-1) for p in self.params], out=self.theta)
            self.frozen = None
            if not all(p.requires_grad for p in self.params):
                self.frozen = torch.cat(
                    [torch.full((p.numel(),), not p.requires_grad) for p in self.params]
                )
                if self.kind == "aot" or self.pending is not None:  # a graph without the mask
                    self.step, self.pending = self.first_compiled_step, None
            states = [self.optimizer.state.get(p, {}) for p in self.params]
            if all(not s for s in states):
                self.m.zero_()
                self.v.zero_()
                self.t.zero_()
                return
            zeros = [torch.zeros(p.numel()) for p in self.params]
            for key, out in (("exp_avg", self.m), ("exp_avg_sq", self.v)):
                moments = [
                    s[key].reshape(-1) if s else z for s, z in zip(states, zeros, strict=True)
                ]
                torch.cat(moments, out=out)
            step = next(s["step"] for s in states if s)
            self.t.copy_(torch.as_tensor(step, dtype=torch.float32))

    def write(self) -> None:
        """Store the flat state back into the parameters and the optimizer's state."""
        with torch.no_grad():
            for p, x, m, v in zip(
                self.params,
                torch.split(self.theta, self.sizes),
                torch.split(self.m, self.sizes),
                torch.split(self.v, self.sizes),
                strict=True,
            ):
                if not p.requires_grad:
                    continue  # left alone, as torch.optim leaves it
                p.copy_(x.view(p.shape))
                self.optimizer.state[p] = {
                    "step": self.t.clone(),
                    "exp_avg": m.view(p.shape).clone(),
                    "exp_avg_sq": v.view(p.shape).clone(),
                }


class SeedAxisUpdate:
    """The eager minibatch update of S independent agents at once (one per seed, the same
    settings): ``FusedAdamUpdate``'s equations on flat parameters with a leading seed axis,
    theta, m and v of shape (S, n), each seed's gradient taken at its own parameters on its own
    minibatch by ``torch.func.vmap``, clipped by its own group norms. Seeds never mix: a seed's
    numbers do not depend on the other seeds' data. ``updates`` are the agents' own
    ``FusedAdamUpdate``s: their flat state is read before an update and written back after it,
    so each agent's network and Adam state stay its own (checkpoints, acting).

    Eager only: compiled, this graph ran slower than the seeds' own compiled updates one after
    another (torch.compile of the vmapped gradient, 0.3-0.8x on three tasks; benchmarks/
    RESULTS.md), so a compiled batch uses those (``seeds.SeedBatch``)."""

    def __init__(self, updates: list[FusedAdamUpdate]) -> None:
        lead = updates[0]
        for other in updates[1:]:
            if (other.names, other.sizes, other.clip_norms) != (
                lead.names,
                lead.sizes,
                lead.clip_norms,
            ):
                raise ValueError("the agents of a seed batch must have the same network")
        self.updates, self.lead = updates, lead
        n = sum(lead.sizes)
        self.theta, self.m = torch.zeros(len(updates), n), torch.zeros(len(updates), n)
        self.v, self.t = torch.zeros(len(updates), n), torch.zeros(())

    def seed_loss_and_terms(
        self, theta: torch.Tensor, table: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One seed's loss, total + variance, at its flat parameters on its minibatch (a packed
        table), and its loss terms in ``term_names`` order."""
        return self.lead.total_loss(theta, self.lead.unpack(PackedRows(table)))

    def __call__(self, tables: torch.Tensor, lr: torch.Tensor) -> torch.Tensor:
        """Update every seed on its minibatch of ``tables`` (S, rows, columns): the gradients
        and the loss terms (S, K) before the step from one forward pass, then every seed's
        gradient clipped by its own group norms and Adam, in place."""
        g, terms = vmap(grad(self.seed_loss_and_terms, has_aux=True))(self.theta, tables)
        with torch.no_grad():
            g = clipped_by_group(g, self.lead.group_sizes, self.lead.clip_norms)
            self.lead.adam_step(g, self.theta, self.m, self.v, self.t, lr)
        return terms

    def pack(self, data: list[Batch]) -> torch.Tensor:
        """Every seed's rollout as one packed table each, stacked: (S, rows, columns)."""
        return torch.stack([u.pack(d).table for u, d in zip(self.updates, data, strict=True)])

    def read(self) -> None:
        """Load the seeds' flat states (``FusedAdamUpdate.read``) onto the seed axis."""
        for s, u in enumerate(self.updates):
            u.read()
            if u.frozen is not None:
                raise ValueError("a seed batch trains every parameter (none may be frozen)")
            self.theta[s], self.m[s], self.v[s] = u.theta, u.m, u.v
        steps = {float(u.t) for u in self.updates}
        if len(steps) != 1:
            raise ValueError(f"the seeds of a batch are at different Adam steps: {sorted(steps)}")
        self.t.copy_(self.updates[0].t)

    def write(self) -> None:
        """Store each seed's row back into its agent (``FusedAdamUpdate.write``)."""
        for s, u in enumerate(self.updates):
            u.theta.copy_(self.theta[s])
            u.m.copy_(self.m[s])
            u.v.copy_(self.v[s])
            u.t.copy_(self.t)
            u.write()


def warn_failed_build(path: Path) -> None:
    """Warn that this process's build of the package at ``path`` failed and the run stays
    eager; its marker is removed, so that a later run tries again."""
    building_marker(path).unlink(missing_ok=True)
    warnings.warn(
        f"the ahead-of-time build of the update failed (see {path.with_suffix('.log')}); "
        "it stays eager",
        RuntimeWarning,
        stacklevel=3,
    )


ISA_MARKER = "safeoc_vector_isa.json"


def vector_isa_facts() -> tuple[Path, dict[str, str]] | None:
    """Where the marker of a probed vector ISA lives (beside the compiled-code cache, so it goes
    with that cache) and what it must match: this torch and this CPU's instruction sets."""
    try:
        from torch._inductor.cpu_vec_isa import x86_isa_checker
        from torch._inductor.runtime.cache_dir_utils import cache_dir

        return Path(cache_dir()) / ISA_MARKER, {
            "torch": torch.__version__,
            "cpu": " ".join(sorted(x86_isa_checker())),
        }
    except Exception:  # private torch modules: without them, torch probes as usual
        return None


def trust_probed_vector_isa() -> bool:
    """Skip the compiler's per-process probe of the CPU's vector instruction set (ten child
    processes, ~1.2 s at every start) when an earlier process on this machine, with this torch,
    probed it and compiled with it; True when it was skipped. The ISA picked without the probe
    is checked against the remembered one, and the probe is kept on any mismatch."""
    facts = vector_isa_facts()
    if facts is None or not facts[0].is_file():
        return False
    path, expected = facts
    try:
        import torch._inductor.config as inductor_config
        from torch._inductor.cpu_vec_isa import pick_vec_isa

        saved = json.loads(path.read_text())
        if {k: saved.get(k) for k in expected} != expected:
            return False
        inductor_config.cpp.vec_isa_ok = True
        if str(pick_vec_isa()) == saved.get("isa"):
            return True
        inductor_config.cpp.vec_isa_ok = None
    except Exception:
        return False
    return False


def remember_vector_isa() -> bool:
    """After a successful compiled step: record the ISA the probe picked (see above)."""
    facts = vector_isa_facts()
    if facts is None:
        return True
    path, expected = facts
    try:
        from torch._inductor.cpu_vec_isa import pick_vec_isa

        isa = pick_vec_isa()  # probed already in this process: a cached answer
        if isa:
            path.write_text(json.dumps({**expected, "isa": str(isa)}))
    except Exception:
        pass
    return True
