"""The update compiled ahead of time (``compiler="aot"``): its package's cache key, its build
in a child process (waited for by default, so that a seed's numbers do not depend on the cache
or on timing; with ``compile_start="eager"`` in the background while the run updates eagerly,
then the switch), and its numbers against the eager update's."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import socket
import subprocess
import threading
import warnings
from pathlib import Path

import pandas as pd
import pytest
import torch

from safeoc.deep.aot import (
    BUILD_TIMES,
    OUTSIDE_THE_GRAPH,
    AheadOfTime,
    building_marker,
    cache_root,
    expected_build_time,
    graph_settings,
)
from safeoc.deep.aot_build import example_for_config, functional_step
from safeoc.deep.config import PPOCConfig
from safeoc.deep.fused import ISA_MARKER, remember_vector_isa, trust_probed_vector_isa
from safeoc.deep.ppoc import SafePPOC
from safeoc.deep.training import train_deep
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
    inside = {
        "clip": 0.3,
        "vf_coef": 0.7,
        "ent_coef": 0.05,
        "max_grad_norm": 0.4,
        "variance_max_grad_norm": 0.0,
    }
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
    # With the eager start, a first run finds no package: it starts the child build and updates
    # eagerly; once the package is there it switches at the start of an update. Its numbers
    # stay the eager run's to the tolerances of the torch.compile test (tests/test_deep.py),
    # learning rate annealed.
    # A second run finds the package and runs it from its first update.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = small_config()
    eager = SafePPOC(cfg)
    first = SafePPOC(dataclasses.replace(cfg, compile=True, compiler="aot", compile_start="eager"))
    assert learn_alike(first, eager)["aot_update"] == 0.0
    assert first.fused.kind == "eager" and first.fused.pending is not None
    build = first.fused.ahead.build
    assert build is not None and os.getsid(build.pid) == build.pid  # its own session: no Ctrl-C
    assert build.wait(timeout=600) == 0, first.fused.pending.with_suffix(".log").read_text()
    package = first.fused.pending
    assert package.is_file() and not building_marker(package).exists()
    assert {p.name for p in package.parent.iterdir()} == {package.name, f"{package.stem}.log"}
    assert first.fused.ahead.waits is False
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
    cfg = small_config(compile=True, compiler="aot", compile_start="eager")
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
    cfg = small_config(compile=True, compiler="aot", compile_start="eager")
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


def empty_cache_and_package(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> tuple[AheadOfTime, Path]:
    """A compiled aot run's builder and its package's path, in an empty cache under
    ``tmp_path`` whose package folder exists."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    cfg = small_config(compile=True, compiler="aot")
    path = package_of(cfg)
    path.parent.mkdir(parents=True)
    return AheadOfTime(dataclasses.asdict(cfg), notify=lambda note: None), path


class FakeBuild:
    """A child build (``subprocess.Popen``'s place) that writes its package, or fails without
    it, at its ``polls``-th poll."""

    def __init__(self, path: Path, polls: int, writes: bool = True) -> None:
        self.path, self.polls, self.writes = path, polls, writes

    def poll(self) -> int | None:
        self.polls -= 1
        if self.polls > 0:
            return None
        if self.writes:
            self.path.touch()
        return 0 if self.writes else 1

    def wait(self, timeout: float | None = None) -> int:
        return 0 if self.writes else 1


def fake_children(
    monkeypatch: pytest.MonkeyPatch, polls: int = 1, writes: bool = True
) -> list[Path]:
    """Child builds replaced by ``FakeBuild``s; returns the packages they were started for."""
    started: list[Path] = []

    def popen(command: list[str], **kwargs: object) -> FakeBuild:
        started.append(Path(command[-1]))
        return FakeBuild(started[-1], polls, writes)

    monkeypatch.setattr("safeoc.deep.aot.subprocess.Popen", popen)
    return started


def test_a_run_that_waits_takes_over_a_killed_builds_marker(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ahead, path = empty_cache_and_package(tmp_path, monkeypatch)
    building_marker(path).write_text(f"{a_dead_process()} {socket.gethostname()}\n")
    started = fake_children(monkeypatch)
    assert ahead.wait_for(path, poll_s=0.0) and started == [path]  # built here at once
    assert path.is_file()
    assert (cache_root() / BUILD_TIMES).read_text().count("\n") == 1  # remembered its time


def test_a_package_being_built_elsewhere_is_waited_for(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ahead, path = empty_cache_and_package(tmp_path, monkeypatch)
    building_marker(path).write_text(f"{os.getpid()} {socket.gethostname()}\n")  # alive ...
    threading.Timer(0.5, path.touch).start()  # ... and done in half a second
    notes: list[str] = []
    ahead.notify = notes.append
    started = fake_children(monkeypatch)
    assert ahead.wait_for(path, poll_s=0.05) and started == []
    waiting, built = notes
    assert "another process is building it before the first update" in waiting
    assert "about 1 minute" in waiting  # no build of this machine remembered yet
    assert built.startswith("note: the compiled update is built (") and "every update" in built
    assert not (cache_root() / BUILD_TIMES).exists()  # not built here: no time to remember
    # A long wait says so every STILL_WAITING_S seconds.
    path.unlink()
    monkeypatch.setattr("safeoc.deep.aot.STILL_WAITING_S", 0.0)
    threading.Timer(0.3, path.touch).start()
    del notes[:]
    assert ahead.wait_for(path, poll_s=0.1)
    assert any(n.startswith("note: still waiting for the compiled update's build (") for n in notes)
    monkeypatch.setattr("safeoc.deep.aot.STILL_WAITING_S", 60.0)
    # Another process's build that ends without its package: this process builds it.
    path.unlink()
    building_marker(path).write_text(f"{os.getpid()} {socket.gethostname()}\n")
    threading.Timer(0.3, building_marker(path).unlink).start()
    assert ahead.wait_for(path, poll_s=0.05) and started == [path] and path.is_file()
    assert re.fullmatch(r"about \d+ s here before", expected_build_time())  # remembered


def test_the_compiler_setting_is_checked() -> None:
    with pytest.raises(ValueError, match="compiler must be one of torch, aot, got 'jit'"):
        PPOCConfig(compiler="jit")


def test_a_failed_build_leaves_the_run_eager_with_a_warning(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr("safeoc.deep.aot.sys.executable", "false")  # a child that fails
    agent = SafePPOC(small_config(compile=True, compiler="aot", compile_start="eager"))
    agent.learn(agent.collect())
    assert agent.fused.ahead.build.wait(timeout=60) != 0
    with pytest.warns(RuntimeWarning, match=r"build of the update failed \(see .*\.log\)"):
        agent.learn(agent.collect())
    assert agent.fused.kind == "eager" and agent.fused.pending is None
    assert not building_marker(package_of(agent.cfg)).exists()  # a later run tries again
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        agent.learn(agent.collect())  # warned once
    # A run that waits for its build: eager from its first update to its last, warned once.
    waits = SafePPOC(small_config(compile=True, compiler="aot"))
    with pytest.warns(RuntimeWarning, match=r"build of the update failed \(see .*\.log\)"):
        assert waits.learn(waits.collect())["aot_update"] == 0.0
    assert waits.fused.kind == "eager" and waits.fused.pending is None
    assert not building_marker(package_of(waits.cfg)).exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert waits.learn(waits.collect())["aot_update"] == 0.0


def test_a_sweeps_runs_wait_for_their_package_so_every_update_runs_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Two workers, two seeds of one graph: one run builds the package, the other waits for
    # that build; neither run updates eagerly, so their numbers do not depend on timing.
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
    built = sorted(p.name for p in (tmp_path / "cache" / "safeoc_aot").iterdir())
    (package,) = [name for name in built if name.endswith(".pt2")]  # built once
    assert built == sorted([BUILD_TIMES, package, package.replace(".pt2", ".log")])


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
    # Restored by assignment: monkeypatch's undo removed the setting from Inductor's config,
    # and every later compilation in the process then failed.
    original = inductor_config.cpp.vec_isa_ok
    try:
        check_the_trusted_isa(tmp_path, inductor_config, pick_vec_isa)
    finally:
        inductor_config.cpp.vec_isa_ok = original


def check_the_trusted_isa(tmp_path: Path, inductor_config: object, pick_vec_isa: object) -> None:
    inductor_config.cpp.vec_isa_ok = None  # type: ignore[attr-defined]
    assert not trust_probed_vector_isa()  # nothing remembered in this cache
    remember_vector_isa()
    saved = json.loads((tmp_path / ISA_MARKER).read_text())
    assert saved["isa"] == str(pick_vec_isa()) and saved["torch"] == torch.__version__  # type: ignore[operator]
    assert trust_probed_vector_isa() and inductor_config.cpp.vec_isa_ok is True  # type: ignore[attr-defined]
    for key in ("torch", "cpu", "isa"):
        inductor_config.cpp.vec_isa_ok = None  # type: ignore[attr-defined]
        (tmp_path / ISA_MARKER).write_text(json.dumps({**saved, key: "another"}))
        assert not trust_probed_vector_isa(), key
        assert inductor_config.cpp.vec_isa_ok is None, key  # type: ignore[attr-defined]


def test_a_run_says_when_it_builds_its_package_and_when_it_switches(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The eager start. No real build: the "child" writes the package file at the start of
    # update 3 (two updates after the build began), and the "package" is the eager step. What
    # is checked is what the run says, once each, and that progress.csv agrees.
    from safeoc.deep import fused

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
    cfg = small_config(compile=True, compiler="aot", compile_start="eager")
    train_deep(tmp_path / "run", cfg, progress=False, tensorboard=False, echo=notes.append)
    building, switched = notes
    assert "is being built in the background (log: " in building and ".log)" in building
    assert switched == "note: the compiled update is built: update 3 and later ones run it"
    aot = pd.read_csv(tmp_path / "run" / "progress.csv")["aot_update"].tolist()
    assert aot == [0.0, 0.0, 1.0, 1.0, 1.0]


TIMING_COLUMNS = ("steps_per_second", "rollout_seconds", "update_seconds")


def run_numbers(folder: Path) -> tuple[pd.DataFrame, dict[str, object]]:
    """A run's progress.csv without its timing columns, and its checkpoint."""
    progress = pd.read_csv(folder / "progress.csv").drop(columns=list(TIMING_COLUMNS))
    return progress, torch.load(folder / "checkpoint.pt", weights_only=True)


def assert_equal_state(a: object, b: object, where: str = "checkpoint") -> None:
    """Two checkpoints' contents equal bit for bit: every tensor, number and entry."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for key in a:
            assert_equal_state(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, list | tuple):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_equal_state(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def assert_same_numbers(a: Path, b: Path) -> None:
    (progress_a, state_a), (progress_b, state_b) = run_numbers(a), run_numbers(b)
    pd.testing.assert_frame_equal(progress_a, progress_b, check_exact=True)
    assert_equal_state(state_a, state_b)


def built_elsewhere_after(package: Path, delay_s: float) -> None:
    """In the current cache (``cache_root``): a live marker of "another process" building
    ``package``'s graph, which writes a copy of ``package`` and removes its marker after
    ``delay_s`` seconds."""
    target = cache_root() / package.name
    marker = building_marker(target)
    marker.parent.mkdir(parents=True)
    marker.write_text(f"{os.getpid()} {socket.gethostname()}\n")

    def finish() -> None:
        target.write_bytes(package.read_bytes())
        marker.unlink()

    threading.Timer(delay_s, finish).start()


def test_a_seed_gives_the_same_numbers_with_an_empty_a_warm_or_a_slow_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The default compiled path: the first run finds an empty cache and builds the package (a
    # real child build), the second finds it there, the third finds another process building it
    # (a live marker) that takes a while and then writes it. Every run waits for the package
    # before its first update, so all three give the same progress.csv and checkpoint bit for
    # bit. (With compile_start="eager" the first run's updates would run eagerly while the
    # package is built, and its numbers differ from the second's from the first update on.)
    cfg = small_config(compile=True)
    assert cfg.compiler == "aot" and cfg.compile_start == "wait"

    def train(name: str, cache: Path) -> Path:
        monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(cache))
        notes: list[str] = []
        train_deep(tmp_path / name, cfg, progress=False, tensorboard=False, echo=notes.append)
        assert any("before the first update" in note for note in notes), notes
        return tmp_path / name

    cold = train("cold", tmp_path / "cache")
    assert (pd.read_csv(cold / "progress.csv")["aot_update"] == 1.0).all()
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))
    (package,) = cache_root().glob("*.pt2")
    notes: list[str] = []
    train_deep(tmp_path / "warm", cfg, progress=False, tensorboard=False, echo=notes.append)
    assert notes == []  # nothing to wait for
    assert_same_numbers(cold, tmp_path / "warm")

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "slow_cache"))
    built_elsewhere_after(package, delay_s=2.0)
    slow = train("slow", tmp_path / "slow_cache")
    assert_same_numbers(cold, slow)

    # A run stopped after two updates and resumed where the package is gone (another process
    # building it again) waits for it too: it ends where the uninterrupted run ends.
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "cache"))
    part = tmp_path / "resumed"
    train_deep(part, cfg, progress=False, tensorboard=False, max_updates=2)
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "resume_cache"))
    built_elsewhere_after(package, delay_s=1.0)
    notes = []
    train_deep(part, resume=True, progress=False, tensorboard=False, echo=notes.append)
    assert any("another process is building it" in note for note in notes), notes
    assert_same_numbers(cold, part)
