"""Building the package of one update graph: ``python -m safeoc.deep.aot_build CONFIG PACKAGE``.

The child process a run starts (``aot.AheadOfTime.start_build``) when its update's package is
not in the cache: it builds an agent of the run's config to learn the update's shapes and an
example minibatch, captures ``FusedAdamUpdate.fused_step`` at it (``make_fx``, then
``torch.export``) and compiles it with AOTInductor into the package (``build_package``). Kept
apart from ``aot.py`` (keys, markers, loading, waiting), which ``fused.py`` and ``ppoc.py``
import: this module imports them, so no module imports back.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from safeoc.deep.aot import (
    PACKAGE_SUFFIX,
    AheadOfTime,
    building_marker,
    sign_marker,
)
from safeoc.deep.config import PPOCConfig
from safeoc.deep.fused import PackedRows, remember_vector_isa, trust_probed_vector_isa
from safeoc.deep.ppoc import SafePPOC


def functional_step(step: Callable[..., torch.Tensor]) -> Callable[..., tuple[torch.Tensor, ...]]:
    """``step(theta, m, v, t, lr, packed)``, which updates its first four inputs in place, as a
    function of the same tensors (the table for ``packed``) that returns them updated."""

    def pure(theta, m, v, t, lr, table):
        theta, m, v, t = theta.clone(), m.clone(), v.clone(), t.clone()
        terms = step(theta, m, v, t, lr, PackedRows(table))
        return theta, m, v, t, terms

    return pure


def build_package(
    step: Callable[..., torch.Tensor], args: tuple[torch.Tensor, ...], path: Path
) -> None:
    """Capture ``step`` at the example ``args`` (theta, m, v, t, lr, table), compile it with
    AOTInductor and write the package to ``path`` (atomically: a reader sees all or nothing).
    The CPU's vector ISA is taken from an earlier probe on this machine where there is one, and
    remembered after the build (``fused.trust_probed_vector_isa``): the probe compiles and runs
    test programs, ~4 s of a build on the project's machine."""
    from torch.fx.experimental.proxy_tensor import make_fx

    trust_probed_vector_isa()
    graph = make_fx(functional_step(step))(*(a.clone() for a in args))
    program = torch.export.export(graph, tuple(a.clone() for a in args), strict=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.stem}.{os.getpid()}.partial{PACKAGE_SUFFIX}")
    try:
        torch._inductor.aoti_compile_and_package(program, package_path=str(partial))
        os.replace(partial, path)
        remember_vector_isa()
    finally:
        partial.unlink(missing_ok=True)


def example_for_config(
    config: dict[str, Any],
) -> tuple[Callable[..., torch.Tensor], tuple[torch.Tensor, ...], Path]:
    """The update of a run with ``config``, example inputs of it (an agent of that config, one
    rollout, its first minibatch) and the path of its package."""
    cfg = PPOCConfig.from_dict({**config, "compile": False, "threads": 1})
    agent = SafePPOC(cfg)
    try:
        ro = agent.collect()
    finally:
        agent.envs.close()
    fused = agent.fused
    fused.read()
    packed = fused.pack(agent.batch(ro, agent.advantages(ro)))
    table = packed.rows(slice(0, cfg.batch_size // cfg.n_minibatches)).table
    lr = torch.tensor(float(cfg.learning_rate))
    args = (fused.theta, fused.m, fused.v, fused.t, lr, table)
    return fused.fused_step, args, fused.package_path_for(AheadOfTime(config), table)


def build_for_config(config: dict[str, Any], path: Path) -> None:
    """Build the package at ``path`` of the update of a run with ``config``."""
    step, args, built = example_for_config(config)
    if built != path:
        raise SystemExit(f"the config builds {built.name}, not {path.name}")
    build_package(step, args, path)


def main(argv: list[str] | None = None) -> int:
    """``python -m safeoc.deep.aot CONFIG.json PACKAGE``: build one package (a child of a run)."""
    spec, target = (argv if argv is not None else sys.argv[1:])[:2]
    path = Path(target)
    torch.set_num_threads(1)
    sign_marker(building_marker(path))
    try:
        build_for_config(json.loads(Path(spec).read_text()), path)
    finally:
        building_marker(path).unlink(missing_ok=True)
        Path(spec).unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
