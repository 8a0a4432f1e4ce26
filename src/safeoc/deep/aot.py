"""The compiled minibatch update ahead of time: one shared library per graph, cached on disk.

``torch.compile`` traces the update again in every process (Dynamo, ~3 s, after importing
the compiler, ~1.4 s) before its cached kernels load. Here the update's graph is captured once
(``make_fx`` of ``FusedAdamUpdate.fused_step`` as a function of flat tensors), compiled by
AOTInductor into a package and stored under a key of everything the graph depends on; a later
process loads the package through PyTorch's C++ loader in some milliseconds, without importing
the compiler at all. A package that is not there yet is built by a child process
(``python -m safeoc.deep.aot_build``, one thread, so that every build of a graph is the same;
that module captures and compiles the graph and imports this one, never the other way round).
By default a run waits for it before its first update (``AheadOfTime.wait_for``), so that
every update runs the package and a seed's numbers do not depend on the cache or on timing; with
``compile_start="eager"`` the run goes on with the eager update meanwhile and switches to the
package at the first update after it is ready (``FusedAdamUpdate.switch_when_built``).

The package computes what ``fused_step`` computes: the same equations, compiled by the same
Inductor; the tests hold it to the eager update within the compiled path's tolerance.
"""

from __future__ import annotations

import getpass
import hashlib
import json
import logging
import os
import platform
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path
from typing import Any

import torch

PACKAGE_SUFFIX = ".pt2"
SOURCE_ROOT = Path(__file__).resolve().parents[1]  # the safeoc package


def cache_root() -> Path:
    """Where packages live: ``safeoc_aot`` in Inductor's cache folder (``TORCHINDUCTOR_CACHE_DIR``,
    else ``torchinductor_<user>`` in the temporary folder, as Inductor chooses it), so that one
    setting moves or clears both caches."""
    root = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if not root:
        try:
            user = getpass.getuser()
        except (KeyError, OSError):
            user = f"uid_{os.getuid()}"
        user = re.sub(r"[\\/:*?\"<>|]", "_", user)
        root = os.path.join(tempfile.gettempdir(), f"torchinductor_{user}")
    return Path(root) / "safeoc_aot"


def source_digest() -> str:
    """sha256 of every Python file of safeoc: any change of the code may change the graph."""
    digest = hashlib.sha256()
    for path in sorted(SOURCE_ROOT.rglob("*.py")):
        digest.update(path.relative_to(SOURCE_ROOT).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def graph_key(settings: dict[str, Any], shapes: dict[str, Any]) -> str:
    """The cache key of one update graph: the run's settings that reach the graph, the shapes of
    its inputs, the torch version, the CPU's vector instruction set that the package's kernels
    use (a cache folder shared between machines must not serve one CPU another's code) and the
    source of safeoc."""
    facts = {
        "settings": settings,
        "shapes": shapes,
        "torch": torch.__version__,
        "cpu": [platform.machine(), torch.backends.cpu.get_cpu_capability()],
        "source": source_digest(),
    }
    return hashlib.sha256(json.dumps(facts, sort_keys=True, default=str).encode()).hexdigest()[:32]


class LoadedStep:
    """A package's update as ``step(theta, m, v, t, lr, packed)``: in place, as ``fused_step``."""

    def __init__(self, path: Path) -> None:
        self.loader = torch._C._aoti.AOTIModelPackageLoader(str(path), "model", False, 1, -1)

    def __call__(
        self,
        theta: torch.Tensor,
        m: torch.Tensor,
        v: torch.Tensor,
        t: torch.Tensor,
        lr: torch.Tensor,
        packed: Any,
    ) -> torch.Tensor:
        outs = self.loader.boxed_run([theta, m, v, t, lr, packed.table])
        for into, out in zip((theta, m, v, t), outs, strict=False):
            into.copy_(out)
        return outs[4]


BUILD_STALE_S = 900.0  # a build marker older than this is taken to be a dead build's


class AheadOfTime:
    """Where the packages of one run's update live and how to build one: from the run's config
    (``dataclasses.asdict`` of its ``PPOCConfig``) in a child process,
    ``python -m safeoc.deep.aot_build``. ``notify`` receives the notes of a wait for a build."""

    def __init__(self, config: dict[str, Any], notify: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.build: subprocess.Popen[bytes] | None = None
        self.notify = notify if notify is not None else LOG.info

    @property
    def waits(self) -> bool:
        """Whether a run waits for its package before its first update (``compile_start``)."""
        return self.config.get("compile_start", "wait") == "wait"

    def package_path(self, shapes: dict[str, Any]) -> Path:
        return cache_root() / f"{graph_key(graph_settings(self.config), shapes)}{PACKAGE_SUFFIX}"

    def start_build(self, path: Path) -> None:
        """Build ``path`` in a child process, unless a live marker says another process builds
        it already (``claim_marker``). The child runs at the run's priority (the sooner it is
        built the sooner the run goes fast) in a session of its own, so that a Ctrl-C of the
        run leaves the build to finish for the next run."""
        marker = building_marker(path)
        if not claim_marker(marker):
            return
        spec = path.with_suffix(".json")
        spec.write_text(json.dumps(self.config))
        with open(path.with_suffix(".log"), "wb") as log:
            self.build = subprocess.Popen(
                [sys.executable, "-m", "safeoc.deep.aot_build", str(spec), str(path)],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**os.environ, "OMP_NUM_THREADS": "1"},
                start_new_session=True,
            )

    def failed(self) -> bool:
        """Whether this process's child build ended without writing its package."""
        return self.build is not None and self.build.poll() not in (None, 0)

    def wait_for(self, path: Path, poll_s: float = 0.2) -> bool:
        """Make the package at ``path`` exist before going on: build it in a child process, or
        wait while another process builds it (a live marker; a dead build's marker is taken
        over and the package built here). True once it is there; False when this process's
        build failed (its log says why)."""
        started = time.monotonic()
        self.start_build(path)
        who = "building it" if self.build is not None else "another process is building it"
        self.notify(
            f"note: the compiled update of these settings is not in the cache yet: {who} "
            f"before the first update, so that the run's numbers do not depend on timing "
            f"({expected_build_time()}, once per setting and machine; "
            f"log: {path.with_suffix('.log')})"
        )
        noted = started
        while not path.is_file():
            if self.build is not None and self.build.poll() is not None:
                if path.is_file():
                    break
                return False
            if self.build is None and not build_is_alive(building_marker(path)):
                self.start_build(path)
            if time.monotonic() - noted >= STILL_WAITING_S:
                noted = time.monotonic()
                self.notify(
                    f"note: still waiting for the compiled update's build "
                    f"({noted - started:.0f} s so far; log: {path.with_suffix('.log')})"
                )
            time.sleep(poll_s)
        seconds = time.monotonic() - started
        if self.build is not None:
            record_build_time(seconds)
            with suppress(subprocess.TimeoutExpired):  # reaped once it has tidied up
                self.build.wait(timeout=CHILD_EXIT_S)
        self.notify(f"note: the compiled update is built ({seconds:.0f} s); every update runs it")
        return True


LOG = logging.getLogger("safeoc")
CHILD_EXIT_S = 30.0  # how long a run waits for its build's child to exit after the package
STILL_WAITING_S = 60.0  # a note this often while a run waits for a build
BUILD_TIMES = "build_seconds.txt"  # one line per build of this machine: its seconds


def record_build_time(seconds: float) -> None:
    """Remember how long a build took here (for the next wait's note)."""
    with suppress(OSError), (cache_root() / BUILD_TIMES).open("a") as f:
        f.write(f"{seconds:.1f}\n")


def expected_build_time() -> str:
    """About how long a build takes: the median of this machine's earlier builds, or the
    project machine's measured range when there were none."""
    try:
        times = [float(x) for x in (cache_root() / BUILD_TIMES).read_text().split()]
    except (OSError, ValueError):
        times = []
    if not times:
        return "about 1 minute on a 2-core machine"
    return f"about {statistics.median(times[-20:]):.0f} s here before"


# Settings that act before the update and never in its graph (the advantages, the rewards, the
# observations, the schedule, the number of epochs): one package serves every value of them.
# tests/test_aot.py traces the graph with each changed and finds it the same.
OUTSIDE_THE_GRAPH = frozenset(
    {"seed", "total_steps", "psi", "gamma", "gae_lambda", "n_epochs", "learning_rate"}
    | {"anneal_lr", "variance_target", "variance_lambda", "deliberation_cost", "normalize_obs"}
    | {"obs_clip", "scale_rewards", "reward_clip", "sign_rewards"}
)


def graph_settings(config: dict[str, Any]) -> dict[str, Any]:
    """The settings of a run that can reach its update graph: all but the operational ones
    (threads, checkpoints, which compiler) and ``OUTSIDE_THE_GRAPH``."""
    from safeoc.deep.config import OPERATIONAL_FIELDS

    return {
        k: v
        for k, v in config.items()
        if k not in OUTSIDE_THE_GRAPH and k not in OPERATIONAL_FIELDS
    }


def building_marker(path: Path) -> Path:
    """The file that says the package at ``path`` is being built, and by which process."""
    return path.with_suffix(".building")


def claim_marker(marker: Path) -> bool:
    """Create the build marker for this process: True when created here (replacing the marker
    of a build that is gone, ``build_is_alive``), False when another build is under way."""
    marker.parent.mkdir(parents=True, exist_ok=True)
    while True:
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            return True
        except FileExistsError:
            if build_is_alive(marker):
                return False
            marker.unlink(missing_ok=True)


def sign_marker(marker: Path) -> None:
    """Write the building process (this one) and its host into its marker."""
    marker.write_text(f"{os.getpid()} {socket.gethostname()}\n")


def build_is_alive(marker: Path) -> bool:
    """Whether a marker stands for a build under way: younger than ``BUILD_STALE_S`` and, where
    it names a process of this host, that process still exists (a killed build's marker is then
    taken over at once instead of after ``BUILD_STALE_S``)."""
    if time_since_modified(marker) >= BUILD_STALE_S:
        return False
    try:
        pid, host = marker.read_text().split()
        owner = int(pid)
    except (OSError, ValueError):  # not signed yet
        return True
    return host != socket.gethostname() or process_exists(owner)


def process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def time_since_modified(path: Path) -> float:
    try:
        return time.time() - path.stat().st_mtime
    except OSError:
        return float("inf")
