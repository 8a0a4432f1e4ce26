"""The update compiled ahead of time (``compiler="aot"``): its package's cache key, its build
in a child process while the run updates eagerly, the switch, and its numbers against the
eager update's."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import threading
import warnings
from pathlib import Path

import pandas as pd
import pytest
import torch

from safeoc.deep.aot import (
    OUTSIDE_THE_GRAPH,
    AheadOfTime,
    building_marker,
    ensure_package,
    example_for_config,
    functional_step,
    graph_settings,
)
from safeoc.deep.config import PPOCConfig
from safeoc.deep.fused import ISA_MARKER, remember_vector_isa, trust_probed_vector_isa
from safeoc.deep.ppoc import SafePPOC
from safeoc.experiments.sweeps import run_sweep

SMALL = dict(n_steps=64, num_envs=2, n_minibatches=4, n_epochs=2)


def small_config(**changes: object) -> PPOCConfig:
    # 5 rollouts, so that the annealed learning rate moves in the updates compared below.
    base = {**SMALL, "env": "Pendulum-v1", "psi": 0.1, "max_grad_norm": 0.05}
    return PPOCConfig(**{**base, **changes}, total_steps=5 * 64 * 2)


def package_of(cfg: PPOCConfig) -> Path:
    agent = SafePPOC(dataclasses.replace(cfg, compile=False))
    ro = agent.collect()
    agent.fused.read()
    packed = agent.fused.pack(agent.batch(ro, agent.advantages(ro)))
    table = packed.rows(slice(0, cfg.batch_size // cfg.n_minibatches)).table
    return agent.fused.package_path_for(AheadOfTime(dataclasses.asdict(cfg)), table)


def test_the_package_key_follows_the_graph_not_the_settings_outside_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = small_config(compiler="aot")
    path = package_of(cfg)
    assert path.parent == tmp_path / "safeoc_aot"
    same = (
        dataclasses.replace(cfg, seed=3),
        dataclasses.replace(cfg, total_steps=cfg.total_steps * 2),
        dataclasses.replace(cfg, threads=2, checkpoint_every=3, compiler="torch"),
        dataclasses.replace(cfg, psi=0.2, gamma=0.9, variance_target="td"),  # outside the graph
    )
    for other in same:
        assert package_of(other) == path
    changed = (
        dataclasses.replace(cfg, vf_coef=0.7),  # a constant of the loss
        dataclasses.replace(cfg, n_options=3),  # the shapes
        dataclasses.replace(cfg, n_minibatches=2),  # the minibatch's rows
        dataclasses.replace(cfg, max_grad_norm=0.5),  # the clip
        dataclasses.replace(cfg, side_variance_heads=True),  # more heads
    )
    paths = {package_of(other) for other in changed}
    assert path not in paths and len(paths) == len(changed)
    monkeypatch.setattr("torch.backends.cpu.get_cpu_capability", lambda: "another CPU's ISA")
    assert package_of(cfg) != path
    assert "seed" not in graph_settings(dataclasses.asdict(cfg))


def traced_update(cfg: PPOCConfig) -> tuple[str, list[torch.Tensor]]:
    """The update's graph as the package is built from it: its code (ops and the constants in
    them) and its tensor constants."""
    from torch.fx.experimental.proxy_tensor import make_fx

    step, args, _ = example_for_config(dataclasses.asdict(cfg))
    graph = make_fx(functional_step(step))(*(a.clone() for a in args))
    constants = [v for _, v in sorted(vars(graph).items()) if isinstance(v, torch.Tensor)]
    return graph.code, constants


def test_the_settings_the_key_leaves_out_never_reach_the_graph() -> None:
    # One package serves every value of a setting that acts before the update (advantages,
    # rewards, observations, the schedule): changing any one of them leaves the traced graph
    # as it was, while settings of the loss or the clip change it (so the check can fail).
    base = small_config(side_variance_heads=True)
    code, constants = traced_update(base)
    outside = {
        "seed": 3,
        "total_steps": 2 * base.total_steps,
        "psi": 0.7,
        "gamma": 0.9,
        "gae_lambda": 0.5,
        "n_epochs": 3,
        "learning_rate": 1e-3,
        "anneal_lr": False,
        "variance_target": "td",
        "variance_lambda": 0.5,
        "deliberation_cost": 0.1,
        "normalize_obs": False,
        "obs_clip": 3.0,
        "scale_rewards": False,
        "reward_clip": 2.0,
        "sign_rewards": True,
    }
    assert set(outside) == OUTSIDE_THE_GRAPH
    for name, value in outside.items():
        other_code, other_constants = traced_update(dataclasses.replace(base, **{name: value}))
        assert other_code == code, name
        assert len(other_constants) == len(constants), name
        assert all(map(torch.equal, other_constants, constants)), name
    inside = {"clip": 0.3, "vf_coef": 0.7, "ent_coef": 0.05, "max_grad_norm": 0.4}
    for name, value in inside.items():
        assert traced_update(dataclasses.replace(base, **{name: value}))[0] != code, name


def assert_close_runs(a: SafePPOC, b: SafePPOC) -> None:
    for (name, pa), pb in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)
        sa, sb = a.optimizer.state[pa], b.optimizer.state[pb]
        assert float(sa["step"]) == float(sb["step"])
        for key in ("exp_avg", "exp_avg_sq"):  # relative to the largest entry, as compiled
            assert float((sa[key] - sb[key]).abs().max()) <= 1e-4 * float(sb[key].abs().max())


def learn_alike(a: SafePPOC, b: SafePPOC) -> dict[str, float]:
    stats_a, stats_b = a.learn(a.collect()), b.learn(b.collect())
    for key in ("total", "variance", "policy", "value", "termination", "approx_kl"):
        assert stats_a[key] == pytest.approx(stats_b[key], rel=1e-4, abs=1e-6), key
    return stats_a


def test_a_run_builds_its_package_in_the_background_and_switches_to_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A first run finds no package: it starts the child build and updates eagerly; once the
    # package is there it switches at the start of an update. Its numbers stay the eager run's
    # to the tolerances of the torch.compile test (tests/test_deep.py), learning rate annealed.
    # A second run finds the package and runs it from its first update.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = small_config()
    eager = SafePPOC(cfg)
    first = SafePPOC(dataclasses.replace(cfg, compile=True, compiler="aot"))
    assert learn_alike(first, eager)["aot_update"] == 0.0
    assert first.fused.kind == "eager" and first.fused.pending is not None
    build = first.fused.ahead.build
    assert build is not None and os.getsid(build.pid) == build.pid  # its own session: no Ctrl-C
    assert build.wait(timeout=600) == 0, first.fused.pending.with_suffix(".log").read_text()
    package = first.fused.pending
    assert package.is_file() and not building_marker(package).exists()
    assert {p.name for p in package.parent.iterdir()} == {package.name, f"{package.stem}.log"}
    assert (tmp_path / ISA_MARKER).is_file()  # the child remembered the ISA it probed
    for _ in range(2):
        assert learn_alike(first, eager)["aot_update"] == 1.0
    assert first.fused.kind == "aot" and first.fused.pending is None
    assert first.optimizer.param_groups[0]["lr"] == pytest.approx(cfg.learning_rate * 3 / 5)
    assert_close_runs(first, eager)

    again, eager = SafePPOC(first.cfg), SafePPOC(cfg)
    for _ in range(3):
        assert learn_alike(again, eager)["aot_update"] == 1.0
    assert again.fused.ahead.build is None  # nothing built again
    assert_close_runs(again, eager)
    # Parameters frozen later (the package has no mask for them) take torch.compile.
    frozen = next(p for p in again.net.parameters() if p.ndim == 2)
    frozen.requires_grad_(False)
    before = frozen.detach().clone()
    again.learn(again.collect())
    assert again.fused.kind == "torch" and torch.equal(frozen, before)


def test_a_build_under_way_elsewhere_is_not_started_twice(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = small_config(compile=True, compiler="aot")
    marker = building_marker(package_of(cfg))
    marker.parent.mkdir(parents=True)
    marker.touch()  # another process's fresh marker
    agent = SafePPOC(cfg)
    agent.learn(agent.collect())
    assert agent.fused.kind == "eager" and agent.fused.ahead.build is None


def a_dead_process() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


def test_a_killed_builds_marker_is_taken_over_at_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A marker names its build's process: while that process lives no second build starts;
    # once it is gone (a killed build) the next update builds, without waiting BUILD_STALE_S.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr("safeoc.deep.aot.sys.executable", "false")  # a child that fails at once
    cfg = small_config(compile=True, compiler="aot")
    marker = building_marker(package_of(cfg))
    marker.parent.mkdir(parents=True)
    marker.write_text(f"{os.getpid()} {socket.gethostname()}\n")  # a live build
    agent = SafePPOC(cfg)
    agent.learn(agent.collect())
    assert agent.fused.ahead.build is None and agent.fused.pending is not None
    marker.write_text(f"{a_dead_process()} {socket.gethostname()}\n")  # killed
    agent.learn(agent.collect())
    assert agent.fused.ahead.build is not None and agent.fused.ahead.build.wait(timeout=60)
    marker.write_text(f"{a_dead_process()} another-host\n")  # maybe alive: left alone
    another = SafePPOC(cfg)
    another.learn(another.collect())
    assert another.fused.ahead.build is None


def sweep_config_and_package(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> tuple[dict[str, object], Path]:
    """A compiled aot run's config (as a sweep worker gets it) and its package's path, in an
    empty cache under ``tmp_path`` whose package folder exists."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = small_config(compile=True, compiler="aot")
    path = package_of(cfg)
    path.parent.mkdir(parents=True)
    return dataclasses.asdict(cfg), path


def test_a_sweep_worker_takes_over_a_killed_builds_marker(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config, path = sweep_config_and_package(tmp_path, monkeypatch)
    building_marker(path).write_text(f"{a_dead_process()} {socket.gethostname()}\n")
    monkeypatch.setattr("safeoc.deep.aot.build_package", lambda step, args, p: p.touch())

    def wait(seconds: float) -> None:
        raise AssertionError("waited for a build that is gone")

    monkeypatch.setattr("safeoc.deep.aot.time.sleep", wait)
    assert ensure_package(config) == path  # built here at once
    assert path.is_file() and not building_marker(path).exists()


def test_the_compiler_setting_is_checked() -> None:
    with pytest.raises(ValueError, match="compiler must be one of torch, aot, got 'jit'"):
        PPOCConfig(compiler="jit")


def test_a_failed_build_leaves_the_run_eager_with_a_warning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr("safeoc.deep.aot.sys.executable", "false")  # a child that fails
    agent = SafePPOC(small_config(compile=True, compiler="aot"))
    agent.learn(agent.collect())
    assert agent.fused.ahead.build.wait(timeout=60) != 0
    with pytest.warns(RuntimeWarning, match=r"build of the update failed \(see .*\.log\)"):
        agent.learn(agent.collect())
    assert agent.fused.kind == "eager" and agent.fused.pending is None
    assert not building_marker(package_of(agent.cfg)).exists()  # a later run tries again
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        agent.learn(agent.collect())  # warned once


def test_a_sweep_builds_the_package_before_its_runs_so_every_update_runs_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Two workers, two seeds of one graph: one builds the package in its process, the other
    # waits for it; neither run updates eagerly, so their numbers do not depend on timing.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(
        'trainer = "deep"\nseeds = [0, 1]\n[base]\nenv = "CartPole-v1"\ntotal_steps = 512\n'
        'n_steps = 128\nn_minibatches = 4\ncompile = true\ncompiler = "aot"\n'
    )
    outcome = run_sweep(sweep, tmp_path / "out", workers=2)
    assert not outcome.failures and len(outcome.rows) == 2
    for folder in (tmp_path / "out").iterdir():
        if folder.is_dir():
            assert (pd.read_csv(folder / "progress.csv")["aot_update"] == 1.0).all(), folder
    (package,) = (tmp_path / "cache" / "safeoc_aot").iterdir()  # built once, no child's log
    assert package.suffix == ".pt2"


def test_a_package_being_built_elsewhere_is_waited_for(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config, path = sweep_config_and_package(tmp_path, monkeypatch)
    building_marker(path).touch()  # another process builds it ...
    threading.Timer(0.5, path.touch).start()  # ... and is done in half a second

    def build_here(*args: object) -> None:
        raise AssertionError("built again")

    monkeypatch.setattr("safeoc.deep.aot.build_package", build_here)
    assert ensure_package(config, poll_s=0.05) == path
    building_marker(path).unlink()
    path.unlink()
    monkeypatch.setattr("safeoc.deep.aot.build_package", lambda step, args, p: p.touch())
    assert ensure_package(config) == path and path.is_file()  # none there: built here
    assert not building_marker(path).exists()


def test_a_probed_vector_isa_is_trusted_only_where_the_marker_matches(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Builds and compiled runs skip the compiler's probe of the CPU's vector instruction set
    # when an earlier process remembered the one it picked, for this torch and these CPU flags.
    import torch._inductor.config as inductor_config
    from torch._inductor.cpu_vec_isa import pick_vec_isa

    if not pick_vec_isa():
        pytest.skip("this CPU has no vector instruction set the compiler uses")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(inductor_config.cpp, "vec_isa_ok", None)
    assert not trust_probed_vector_isa()  # nothing remembered in this cache
    remember_vector_isa()
    saved = json.loads((tmp_path / ISA_MARKER).read_text())
    assert saved["isa"] == str(pick_vec_isa()) and saved["torch"] == torch.__version__
    assert trust_probed_vector_isa() and inductor_config.cpp.vec_isa_ok is True
    for key in ("torch", "cpu", "isa"):
        inductor_config.cpp.vec_isa_ok = None
        (tmp_path / ISA_MARKER).write_text(json.dumps({**saved, key: "another"}))
        assert not trust_probed_vector_isa(), key
        assert inductor_config.cpp.vec_isa_ok is None, key


def test_a_run_says_when_it_builds_its_package_and_when_it_switches(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # No real build: the "child" writes the package file at the start of update 3 (two updates
    # after the build began), and the "package" is the eager step. What is checked is what the
    # run says, once each, and that progress.csv agrees.
    from safeoc.deep import fused
    from safeoc.deep.training import train_deep

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))
    agents: list[SafePPOC] = []
    looked = []
    switch = fused.FusedAdamUpdate.switch_when_built

    def switch_when_built(self: fused.FusedAdamUpdate, path: Path) -> None:
        looked.append(path)
        if len(looked) == 2:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.touch()
        switch(self, path)

    monkeypatch.setattr(AheadOfTime, "start_build", lambda self, path: None)
    monkeypatch.setattr(fused.FusedAdamUpdate, "switch_when_built", switch_when_built)
    monkeypatch.setattr(fused, "LoadedStep", lambda path: agents[0].fused.eager_step)
    monkeypatch.setattr(
        "safeoc.deep.training.SafePPOC", lambda cfg: agents.append(SafePPOC(cfg)) or agents[-1]
    )
    notes: list[str] = []
    cfg = small_config(compile=True, compiler="aot")
    train_deep(tmp_path / "run", cfg, progress=False, tensorboard=False, echo=notes.append)
    building, switched = notes
    assert "is being built in the background (log: " in building and ".log)" in building
    assert switched == "note: the compiled update is built: update 3 and later ones run it"
    aot = pd.read_csv(tmp_path / "run" / "progress.csv")["aot_update"].tolist()
    assert aot == [0.0, 0.0, 1.0, 1.0, 1.0]
