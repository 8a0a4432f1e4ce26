"""Bad input as a user types it, through the real command in a child process: exit status 2,
one line naming the offending value or file, no traceback, and every file that existed before
left as it was."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from safeoc.cli import main
from safeoc.deep.training import load_checkpoint
from safeoc.io import write_text
from safeoc.tabular.train import load_run


def safeoc(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "safeoc.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )


def hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def assert_refused(result: subprocess.CompletedProcess[str], message: str) -> None:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and message in result.stderr, result.stderr


@pytest.fixture
def workspace(tmp_path: Path) -> Path:
    """A user's folder with files of their own, a file, and a run made by safeoc."""
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("years of work")
    (tmp_path / "notes.txt").write_text("mine")
    assert (
        main(
            [
                "train",
                "tabular",
                "--trials",
                "2",
                "--episodes",
                "3",
                "--out",
                str(tmp_path / "run"),
                "--no-progress",
            ]
        )
        == 0
    )
    return tmp_path


@pytest.mark.parametrize(
    ("args", "where", "message"),
    [
        (
            ["reproduce", "fourrooms", "--quick", "--out", ".", "--overwrite"],
            ".",
            "the current directory",
        ),
        (
            ["reproduce", "fourrooms", "--quick", "--out", "precious", "--overwrite"],
            ".",
            "safeoc did not make it",
        ),
        (
            ["reproduce", "fourrooms", "--quick", "--out", "precious"],
            ".",
            "precious exists; pass --overwrite",
        ),
        (["reproduce", "fourrooms", "--quick", "--out", "notes.txt"], ".", "notes.txt is a file"),
        (["train", "tabular", "--out", ".", "--overwrite"], "run", "the current directory"),
        (["train", "tabular", "--out", "..", "--overwrite"], "run", "one of its parents"),
        (["train", "tabular", "--out", "precious", "--overwrite"], ".", "safeoc did not make it"),
        (["train", "tabular", "--out", "notes.txt"], ".", "notes.txt is a file"),
        (
            ["train", "deep", "--env", "CartPole-v1", "--out", "precious", "--overwrite"],
            ".",
            "safeoc did not make it",
        ),
    ],
)
def test_nothing_is_deleted_that_safeoc_did_not_make(
    workspace: Path, args: list[str], where: str, message: str
) -> None:
    before = hashes(workspace)
    result = safeoc(args, workspace / where)
    assert_refused(result, message)
    assert hashes(workspace) == before


def test_overwrite_replaces_a_run_safeoc_made(workspace: Path) -> None:
    result = safeoc(
        [
            "train",
            "tabular",
            "--trials",
            "2",
            "--episodes",
            "4",
            "--out",
            "run",
            "--overwrite",
            "--no-progress",
        ],
        workspace,
    )
    assert result.returncode == 0, result.stderr
    assert (workspace / "run" / ".safeoc").is_file() and "x 4 episodes" in result.stdout


def interrupted(
    args: list[str], ready: Callable[[], bool], cwd: Path, group: bool = False
) -> subprocess.CompletedProcess[str]:
    """Run the command, send SIGINT once ``ready()`` holds (to the command only, or with
    ``group`` to its process group, as a terminal's Ctrl-C does), return its outcome."""

    def default_ctrl_c() -> None:
        # A shell without job control starts background jobs with SIGINT ignored, and the
        # children would inherit that: restore Ctrl-C's default as a terminal has it.
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        if group:
            os.setpgid(0, 0)

    process = subprocess.Popen(
        [sys.executable, "-m", "safeoc.cli", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_ctrl_c,
    )
    deadline = time.monotonic() + 120
    while not ready() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.2)
    if group:
        os.killpg(process.pid, signal.SIGINT)
    else:
        process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=120)
    return subprocess.CompletedProcess(process.args, process.returncode, out, err)


def test_ctrl_c_keeps_the_checkpoint_says_how_to_resume_and_exits_130(tmp_path: Path) -> None:
    run = tmp_path / "tab"
    args = ["train", "tabular", "--trials", "4", "--episodes", "100000", "--checkpoint-every", "20"]
    args += ["--out", str(run), "--no-progress"]
    result = interrupted(
        args, lambda: (run / "metrics.parquet").is_file() and load_run(run).episode >= 40, tmp_path
    )
    assert result.returncode == 130 and "Traceback" not in result.stderr
    assert result.stderr.startswith("interrupted: ") and result.stderr.count("\n") == 1
    assert "--resume" in result.stderr
    state = load_run(run)  # the checkpoint and its metrics agree
    assert 40 <= state.episode < 100000 and state.metrics.shape[1] == state.episode
    again = safeoc(
        [
            "train",
            "tabular",
            "--out",
            str(run),
            "--resume",
            "--episodes",
            str(state.episode + 20),
            "--no-progress",
        ],
        tmp_path,
    )
    assert again.returncode == 0, again.stderr

    deep = tmp_path / "deep"
    args = ["train", "deep", "--env", "CartPole-v1", "--steps", "10000000", "--no-compile"]
    args += ["--n-steps", "256"]
    args += [
        "--minibatches",
        "4",
        "--checkpoint-every",
        "1",
        "--out",
        str(deep),
        "--no-progress",
        "--no-tensorboard",
    ]
    progress = deep / "progress.csv"
    result = interrupted(
        args, lambda: progress.is_file() and progress.read_text().count("\n") >= 3, tmp_path
    )
    assert result.returncode == 130 and "Traceback" not in result.stderr
    assert result.stderr.startswith("interrupted: ") and "--resume" in result.stderr
    again = safeoc(
        [
            "train",
            "deep",
            "--out",
            str(deep),
            "--resume",
            "--max-updates",
            "1",
            "--no-progress",
            "--no-tensorboard",
        ],
        tmp_path,
    )
    assert again.returncode == 0, again.stderr


@pytest.mark.parametrize("group", [False, True], ids=["command", "process group"])
def test_ctrl_c_stops_a_sweep_at_once_and_no_run_starts_after_it(
    tmp_path: Path, group: bool
) -> None:
    # Eight runs of about a second each on two workers, Ctrl-C once the first has finished:
    # the sweep exits 130 at once with one line, and no run finishes after it (a pool's
    # workers left to themselves would train all eight).
    sweep = tmp_path / "s.toml"
    sweep.write_text(
        'trainer = "tabular"\nseeds = [0, 1, 2, 3, 4, 5, 6, 7]\n[base]\ntrials = 2\n'
        "episodes = 4000\n"
    )
    out = tmp_path / "out"

    def finished() -> int:
        return len(list(out.glob("*/result.json")))

    args = ["sweep", str(sweep), "--out", str(out), "--workers", "2"]
    result = interrupted(args, lambda: finished() >= 1, tmp_path, group=group)
    assert result.returncode == 130, result.stderr
    assert result.stderr.startswith("interrupted: ") and result.stderr.count("\n") == 1
    done = finished()
    time.sleep(3)
    assert finished() == done < 8
    again = safeoc(["sweep", "--status", str(sweep), "--out", str(out)], tmp_path)
    assert again.returncode == 0 and f"{done} finished" in again.stdout, again.stdout


def test_a_sweep_with_a_failed_run_exits_1(tmp_path: Path) -> None:
    sweep = tmp_path / "bad.toml"
    sweep.write_text('trainer = "tabular"\n[base]\ntrials = 1\nepisodes = 2\nenv = "Nope-v0"\n')
    result = safeoc(["sweep", str(sweep), "--out", str(tmp_path / "out")], tmp_path)
    assert (
        result.returncode == 1 and "1 failed" in result.stdout and "Traceback" not in result.stderr
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["train", "tabular", "--psi", "1e300"],
            "psi must be a finite number in [-1e+06, 1e+06], got 1e+300",
        ),
        (["train", "tabular", "--temperature", "inf"], "temperature must be a finite number"),
        (
            ["train", "tabular", "--temperature", "1e-300"],
            "temperature must be a finite number in [1e-06",
        ),
        (["train", "tabular", "--q-init", "nan"], "q_init must be a finite number"),
        (["train", "tabular", "--alpha-q", "1e308"], "alpha_q must be a finite number in [0, 1]"),
        (["train", "deep", "--ent-coef", "nan"], "ent_coef must be a finite number"),
        (
            ["train", "deep", "--deliberation-cost", "inf"],
            "deliberation_cost must be a finite number",
        ),
        (["train", "deep", "--psi", "1e300"], "psi must be a finite number in [-1e+06, 1e+06]"),
        (["train", "deep", "--steps", "10"], "total_steps 10 is below one rollout of 2048 steps"),
        (["train", "deep", "--lr", "0"], "learning_rate must be a finite number in (0, 1]"),
    ],
)
def test_values_that_would_train_garbage_are_refused(
    tmp_path: Path, args: list[str], message: str
) -> None:
    result = safeoc([*args, "--out", "run"], tmp_path)
    assert_refused(result, message)
    assert not (tmp_path / "run").exists()  # nothing written


def edited(config: dict[str, object], change: str) -> str:
    """config.json text after one of the edits a user might make by hand."""
    soc = dict(config["soc"])  # type: ignore[arg-type]
    if change == "no soc":
        return json.dumps({k: v for k, v in config.items() if k != "soc"})
    if change == "soc without psi":
        return json.dumps({**config, "soc": {k: v for k, v in soc.items() if k != "psi"}})
    if change == "kappa_at_start 'no'":
        return json.dumps({**config, "soc": {**soc, "kappa_at_start": "no"}})
    if change == "soc null":
        return json.dumps({**config, "soc": None})
    if change == "gamma as a string":
        return json.dumps({**config, "soc": {**soc, "gamma": "0.99"}})
    if change == "a list":
        return "[]"
    if change == "newer version":
        return json.dumps({**config, "config_version": 99})
    return json.dumps(config)[:-7]  # cut off: not JSON


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("no soc", "lacks the fields ['soc']"),
        ("soc without psi", "(soc) lacks the fields ['psi']"),
        ("kappa_at_start 'no'", "kappa_at_start must be true or false, got 'no'"),
        ("soc null", "soc must be a table of settings, got None"),
        ("gamma as a string", "gamma must be a finite number in [0, 1], got '0.99'"),
        ("a list", "must hold a JSON object, got list"),
        ("newer version", "has config_version 99"),
        ("cut off", "config.json is not valid JSON"),
    ],
)
def test_a_damaged_config_is_refused_on_resume_and_evaluate(
    workspace: Path, change: str, message: str
) -> None:
    path = workspace / "run" / "config.json"
    path.write_text(edited(json.loads(path.read_text()), change))
    before = hashes(workspace)
    for args in (["train", "tabular", "--out", "run", "--resume"], ["evaluate", "run", "--exact"]):
        assert_refused(safeoc(args, workspace), message)
    assert hashes(workspace) == before


def test_a_damaged_deep_config_or_sweep_result_is_refused(tmp_path: Path) -> None:
    run = tmp_path / "deep"
    args = ["train", "deep", "--env", "CartPole-v1", "--steps", "256", "--n-steps", "128"]
    assert (
        main([*args, "--minibatches", "4", "--out", str(run), "--no-progress", "--no-tensorboard"])
        == 0
    )
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({k: v for k, v in config.items() if k != "psi"}))
    before = hashes(tmp_path)
    assert_refused(
        safeoc(["train", "deep", "--out", "deep", "--resume"], tmp_path), "lacks the fields ['psi']"
    )
    assert_refused(safeoc(["evaluate", "deep"], tmp_path), "lacks the fields ['psi']")
    assert hashes(tmp_path) == before
    sweep = tmp_path / "tiny.toml"
    sweep.write_text('trainer = "tabular"\n[base]\ntrials = 1\nepisodes = 2\n')
    assert main(["sweep", str(sweep), "--out", str(tmp_path / "sw")]) == 0
    (result,) = (tmp_path / "sw").glob("*/result.json")
    result.write_text("{not json")
    assert_refused(
        safeoc(["sweep", str(sweep), "--out", "sw"], tmp_path), "result.json is not valid JSON"
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('trainer = "tabular"\nname = "../.."', "name must be a plain folder name"),
        ('trainer = "tabular"\nname = "/etc"', "name must be a plain folder name"),
        ('trainer = "tabular"\nruns = [1, 2]', "[[runs]] must be a non-empty list of tables"),
        (
            'trainer = "tabular"\nseeds = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]\n[grid]\n'
            "psi = [" + ", ".join(str(k / 1000) for k in range(100)) + "]\n"
            "alpha_q = [" + ", ".join(str(k / 1000) for k in range(101)) + "]\n",
            "101,000 runs is more than 100,000",
        ),
    ],
)
def test_sweep_files_that_would_write_elsewhere_or_explode_are_refused(
    tmp_path: Path, text: str, message: str
) -> None:
    (tmp_path / "s.toml").write_text(text)
    before = hashes(tmp_path)
    assert_refused(safeoc(["sweep", "s.toml", "--out", "out"], tmp_path), message)
    assert hashes(tmp_path) == before and not (tmp_path / "out").exists()


def test_a_folder_as_sweep_file_is_one_line(tmp_path: Path) -> None:
    assert_refused(safeoc(["sweep", "."], tmp_path), "cannot read the sweep file .")


def test_written_files_follow_the_umask(tmp_path: Path) -> None:
    write_text(tmp_path / "a.txt", "x")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~mask


def test_a_checkpoint_from_another_run_is_refused(tmp_path: Path) -> None:
    tiny = ["--trials", "2", "--episodes", "3", "--no-progress"]
    assert main(["train", "tabular", *tiny, "--out", str(tmp_path / "four")]) == 0
    assert main(["train", "tabular", *tiny, "--options", "2", "--out", str(tmp_path / "two")]) == 0
    (tmp_path / "four" / "checkpoint.npz").write_bytes(
        (tmp_path / "two" / "checkpoint.npz").read_bytes()
    )
    before = hashes(tmp_path)
    for args in (
        ["train", "tabular", "--out", "four", "--resume"],
        ["evaluate", "four", "--exact"],
    ):
        assert_refused(safeoc(args, tmp_path), "holds theta of shape (2, 104, 2, 4)")
    assert hashes(tmp_path) == before

    deep = [
        "--steps",
        "256",
        "--n-steps",
        "128",
        "--minibatches",
        "4",
        "--no-progress",
        "--no-tensorboard",
    ]
    assert (
        main(["train", "deep", "--env", "CartPole-v1", *deep, "--out", str(tmp_path / "cart")]) == 0
    )
    assert (
        main(["train", "deep", "--env", "Pendulum-v1", *deep, "--out", str(tmp_path / "pend")]) == 0
    )
    (tmp_path / "pend" / "checkpoint.pt").write_bytes(
        (tmp_path / "cart" / "checkpoint.pt").read_bytes()
    )
    state = torch.load(tmp_path / "cart" / "checkpoint.pt", weights_only=True)
    del state["optimizer"]
    torch.save(state, tmp_path / "cart" / "checkpoint.pt")  # the right tag, an entry missing
    before = hashes(tmp_path)
    for run in ("pend", "cart"):
        for args in (["train", "deep", "--out", run, "--resume"], ["evaluate", run]):
            assert_refused(safeoc(args, tmp_path), "the checkpoint does not fit this run's config")
    assert hashes(tmp_path) == before


@pytest.mark.parametrize(
    ("args", "message", "status"),
    [
        (["train", "tabular", "--out", "/proc/safeoc_run"], "(/proc/safeoc_run", 2),
        (["train", "tabular", "--out", "x" * 300], "File name too long", 2),
        (["train", "tabular", "--trials", "1000000000", "--out", "big"], "GiB of free memory", 2),
        (["train", "tabular", "--options", "10000000", "--out", "big"], "GiB of free memory", 2),
        (
            ["train", "deep", "--options", "10000000", "--out", "big"],
            "n_options must be at most 1024",
            2,
        ),
    ],
)
def test_paths_and_sizes_that_cannot_work_are_one_line(
    tmp_path: Path, args: list[str], message: str, status: int
) -> None:
    before = hashes(tmp_path)
    result = safeoc(args, tmp_path)
    assert result.returncode == status and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.count("\n") == 1 and message in result.stderr, result.stderr
    assert hashes(tmp_path) == before and not (tmp_path / "big").exists()


def test_a_monte_carlo_too_large_for_memory_is_one_line(workspace: Path) -> None:
    before = hashes(workspace)
    result = safeoc(["evaluate", "run", "--monte-carlo", "1000000000"], workspace)
    assert_refused(result, "roll-outs per start state needs about")
    assert hashes(workspace) == before


def test_one_writer_per_run_folder(tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = ["train", "tabular", "--trials", "4", "--episodes", "1000000"]
    args += ["--checkpoint-every", "20", "--out", str(run), "--no-progress"]
    first = subprocess.Popen(
        [sys.executable, "-m", "safeoc.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while not (run / "metrics.parquet").is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        for args in (
            ["train", "tabular", "--out", "run", "--overwrite", "--trials", "2"],
            ["train", "tabular", "--out", "run", "--resume"],
            ["evaluate", "run", "--exact"],
        ):
            result = safeoc(args, tmp_path)
            assert_refused(result, "run is in use by another safeoc process")
        assert first.poll() is None  # the first run goes on, its files intact
        assert (run / "checkpoint.npz").is_file() and (run / "config.json").is_file()
    finally:
        first.kill()
        first.wait()


# Environments that go wrong the way a user's can: a rare reward too large to square
# (tabular), a NaN reward after 3,000 steps (deep). Registered by a launcher that then runs
# the command line as `safeoc` does.
ENVS = '''
import sys
import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv


class RareHugeReward(gym.Env):
    """One step from state 0: reward 0 (p 0.99) or 1e160 (p 0.01), whose square is inf."""

    observation_space = gym.spaces.Discrete(3)
    action_space = gym.spaces.Discrete(2)

    def __init__(self):
        self.P = {
            0: {a: [(0.99, 1, 0.0, True), (0.01, 2, 1e160, True)] for a in range(2)},
            1: {a: [(1.0, 1, 0.0, True)] for a in range(2)},
            2: {a: [(1.0, 2, 0.0, True)] for a in range(2)},
        }
        self.initial_state_distrib = np.array([1.0, 0.0, 0.0])


class NaNRewardPendulum(PendulumEnv):
    steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        NaNRewardPendulum.steps += 1
        reward = np.nan if NaNRewardPendulum.steps == 3000 else reward
        return obs, reward, terminated, truncated, info


gym.register("test/RareHugeReward-v0", entry_point=RareHugeReward, max_episode_steps=5)
gym.register("test/NaNRewardPendulum-v0", entry_point=NaNRewardPendulum, max_episode_steps=200)
'''
LAUNCHER = ENVS + "from safeoc.cli import run\n\nrun()\n"


def launch(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    (cwd / "launcher.py").write_text(LAUNCHER)
    return subprocess.run(
        [sys.executable, "launcher.py", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def assert_diverged(result: subprocess.CompletedProcess[str]) -> str:
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.count("\n") == 1 and "became NaN or infinite" in result.stderr
    return result.stderr


def test_a_diverging_tabular_run_stops_naming_the_episode_and_keeps_its_checkpoint(
    tmp_path: Path,
) -> None:
    base = ["train", "tabular", "--env", "test/RareHugeReward-v0", "--trials", "2"]
    base += ["--checkpoint-every", "10", "--no-progress"]
    message = assert_diverged(launch([*base, "--episodes", "400", "--out", "run"], tmp_path))
    episode = int(message.split("in episode ")[1].split(";")[0])
    good = int(message.split("checkpoint at episode ")[1].split(" ")[0])
    assert good == (episode - 1) // 10 * 10 and " of trial " in message
    exec(ENVS, {})  # so that this process knows the environment too
    saved = load_run(tmp_path / "run")
    assert saved.episode == good and saved.metrics.shape[1] == good
    assert all(np.isfinite(a).all() for a in saved.tables.arrays().values())
    # Independently: the same run stopped one episode earlier is finite; at that episode not.
    short = ["--checkpoint-every", "1000", "--out"]
    assert launch([*base, "--episodes", str(episode - 1), *short, "a"], tmp_path).returncode == 0
    assert f"in episode {episode};" in assert_diverged(
        launch([*base, "--episodes", str(episode), *short, "b"], tmp_path)
    )


def test_a_diverging_deep_run_stops_naming_the_update_and_keeps_its_checkpoint(
    tmp_path: Path,
) -> None:
    args = ["train", "deep", "--env", "test/NaNRewardPendulum-v0", "--steps", "5120"]
    args += ["--n-steps", "256", "--epochs", "1", "--minibatches", "1", "--checkpoint-every", "5"]
    args += ["--no-compile", "--no-progress", "--no-tensorboard", "--out", "run"]
    message = assert_diverged(launch(args, tmp_path))
    # Step 3,000 lies in the 12th rollout of 256 steps; the last checkpoint before is update 10.
    assert "in update 12;" in message and "checkpoint at update 10 " in message, message
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert int(state["update"]) == 10
    assert all(torch.isfinite(v).all() for v in state["model"].values())


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 4 MiB tmpfs holding a finished tabular run (mounting needs root, as on CI)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)]).returncode:
        pytest.skip("needs permission to mount a tmpfs")
    try:
        args = ["train", "tabular", "--trials", "2", "--episodes", "30", "--out", "run"]
        assert safeoc([*args, "--no-progress"], disk).returncode == 0
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=True)


def fill(disk: Path) -> None:
    """Write to ``disk`` until it is full."""
    with (disk / "filler").open("wb", buffering=0) as f:
        for size in (1 << 16, 1 << 10, 1):
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError:
                pass


def paths(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


DEEP_TINY = ["--env", "CartPole-v1", "--steps", "256", "--n-steps", "128", "--no-compile"]
COMMANDS_THAT_WRITE = [
    ["train", "tabular", "--trials", "2", "--episodes", "30", "--out", "new", "--no-progress"],
    ["train", "tabular", "--out", "run", "--resume", "--episodes", "300", "--no-progress"],
    ["train", "deep", *DEEP_TINY, "--no-progress", "--no-tensorboard", "--out", "new"],
    ["evaluate", "run", "--exact"],
    ["evaluate", "run", "--monte-carlo", "20"],
    ["sweep", str(Path(__file__).parents[1] / "examples/sweeps/tiny.toml"), "--out", "new"],
    ["reproduce", "fourrooms", "--quick", "--out", "new"],
    ["env", "show", "--render", "png", "--out", "new.png"],
    ["env", "show", "--out", "new.txt"],
]


@pytest.mark.parametrize("args", COMMANDS_THAT_WRITE, ids=lambda a: " ".join(a[:2]))
def test_a_full_disk_is_one_line_exit_1_and_leaves_nothing_behind(
    small_disk: Path, args: list[str]
) -> None:
    fill(small_disk)
    before, listing = hashes(small_disk), paths(small_disk)
    result = safeoc(args, small_disk)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert lines and "No space left on device" in lines[-1], result.stderr
    assert f"({small_disk}" in lines[-1] or "(new" in lines[-1] or "(run" in lines[-1], lines
    assert hashes(small_disk) == before and paths(small_disk) == listing
    (small_disk / "filler").unlink()  # with space again, the run goes on from its checkpoint
    resume = ["train", "tabular", "--out", "run", "--resume", "--episodes", "40", "--no-progress"]
    assert safeoc(resume, small_disk).returncode == 0
    assert load_run(small_disk / "run").episode == 40


@pytest.mark.parametrize("args", COMMANDS_THAT_WRITE, ids=lambda a: " ".join(a[:2]))
def test_a_read_only_folder_is_one_line_exit_2(small_disk: Path, args: list[str]) -> None:
    before = hashes(small_disk)
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    result = safeoc(args, small_disk)
    assert_refused(result, "Read-only file system")
    assert hashes(small_disk) == before


def test_plot_curves_with_a_runs_metrics_deleted_is_one_line(tmp_path: Path) -> None:
    tiny = Path(__file__).parents[1] / "examples/sweeps/tiny.toml"
    assert safeoc(["sweep", str(tiny), "--out", "sw"], tmp_path).returncode == 0
    metrics = next((tmp_path / "sw").glob("psi=*/metrics.parquet"))
    metrics.unlink()
    before = hashes(tmp_path)
    assert_refused(safeoc(["plot", "curves", "sw"], tmp_path), str(metrics.relative_to(tmp_path)))
    assert hashes(tmp_path) == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "tabular", "--env", ":::", "--out", "new"], "bad environment id ':::'"),
        (["train", "tabular", "--env", "a:", "--out", "new"], "expected Id (e.g. 'Hopper-v5'"),
        (["train", "deep", "--env", "x:y:z", "--out", "new"], "or module:Id"),
        (["evaluate", "run", "--monte-carlo", "10", "--seed", "-1"], "--seed must be >= 0, got -1"),
        (["evaluate", "run", "--exact", "--seed", "-3"], "--seed must be >= 0, got -3"),
        (["theory", "check", "--seed", "-1"], "--seed must be >= 0, got -1"),
        (["reproduce", "fourrooms", "--quick", "--seed", "-2", "--out", "new"], "got -2"),
        (["train", "tabular", "--alpha-nu", "-1", "--out", "new"], "alpha_nu must be a finite"),
        (["train", "tabular", "--alpha-sigma", "1.5", "--out", "new"], "in [0, 1], got 1.5"),
        (["train", "deep", "--variance-loss", "l1", "--out", "new"], "'l1' is not one of"),
        (["train", "deep", "--compile-start", "later", "--out", "new"], "'later' is not one of"),
        (["reproduce", "no_such_experiment", "--out", "new"], "no experiment 'no_such_experiment'"),
        (["reproduce", "mujoco", "--out", "new", "--workers", "0"], "--workers must be at least 1"),
        (["reproduce", "nosuch"], "known: critic_loss_study"),
        (
            ["train", "tabular", "--env-kwargs", '{"nosuch": 1}', "--out", "new"],
            "(FourRoomsEnv.__init__() got an unexpected keyword argument 'nosuch')",
        ),
        (["train", "tabular", "--trials", "abc", "--out", "new"], "integer (got 'abc')"),
        (["power", "fourrooms_deep", "--effect=big"], "number (got 'big')"),
        (
            ["reproduce", "fourrooms", "--quick", "--out", "notes.txt/new"],
            "Not a directory (notes.txt/new)",
        ),
    ],
)
def test_the_last_bad_inputs_name_their_value(
    workspace: Path, args: list[str], message: str
) -> None:
    before = hashes(workspace)
    assert_refused(safeoc(args, workspace), message)
    assert hashes(workspace) == before and not (workspace / "new").exists()


REPO = Path(__file__).parents[1]
TINY_SWEEP = str(REPO / "examples/sweeps/tiny.toml")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["reproduce", "critic-study", "--out", "report"], "another report than a critic study"),
        (["reproduce", "critic-study", "--out", "precious"], "not a critic study"),
        (["reproduce", "critic-study", "--out", "exp"], "another report than a critic study"),
        (
            ["reproduce", "critic-study", "--out", "study", "--report-only"],
            "holds the study of experiment critic_study: safeoc reproduce critic_study",
        ),
        (["sweep", TINY_SWEEP, "--out", "precious"], "not the runs of sweep 'tiny'"),
        (["sweep", TINY_SWEEP, "--out", "report"], "not the runs of sweep 'tiny'"),
        (["sweep", TINY_SWEEP, "--out", "sw"], "holds 1 runs that sweep 'tiny' does not plan"),
        (["reproduce", "fourrooms_deep", "--report-only", "--out", "exp"], "holds experiment"),
        (["reproduce", "critic_loss_study", "--out", "study"], "experiment 'critic_loss_study'"),
        (["reproduce", "critic-study", "--out", "running"], "is an experiment's folder"),
        (["reproduce", "critic-study", "--out", "new", "--fig5-out", "exp"], "no filed checks"),
        (
            ["reproduce", "critic-study", "--out", "study", "--fig5-out", "report"],
            "--fig5-out report is not the folder of an experiment",
        ),
        (["reproduce", "fourrooms_deep", "--out", "report"], "experiment 'fourrooms_deep'"),
        (["reproduce", "fourrooms_deep", "--out", "exp"], "holds experiment 'mujoco', not"),
        (["reproduce", "critic_study", "--out", "exp"], "holds experiment 'mujoco', not"),
        (["evaluate", "run", "--exact", "--out", "precious"], "not an evaluation"),
        (["evaluate", "run", "--monte-carlo", "20", "--out", "report"], "not an evaluation"),
        (["check-critic", "run", "--out", "precious"], "not a critic check"),
        (["env", "show", "--render", "png", "--out", "notes.txt"], "a path ending in .png"),
        (["power", "fourrooms_deep", "--out", "report"], "not the report of experiment"),
        (["power", "fourrooms_deep", "--out", "exp"], "but of experiment 'mujoco'"),
        (["bench", "tabular", "--trials", "0"], "--trials must be >= 1, got 0"),
    ],
)
def test_no_command_writes_into_a_folder_that_holds_something_else(
    workspace: Path, args: list[str], message: str
) -> None:
    (workspace / "report").mkdir()  # another command's report
    (workspace / "report" / "summary.json").write_text('{"claims": {}}')
    (workspace / "report" / "report.md").write_text("# the four rooms")
    (workspace / "sw").mkdir()  # another sweep's folder
    (workspace / "sw" / "sweep.json").write_text('{"name": "other"}')
    shutil.copytree(workspace / "run", workspace / "sw" / "run")
    (workspace / "study").mkdir()  # a shipped study's report
    for name in ("report.md", "summary.json"):
        shutil.copy(REPO / "results" / "critic_study" / name, workspace / "study" / name)
    (workspace / "running" / "runs").mkdir(parents=True)  # an experiment under way
    (workspace / "running" / "fourrooms_deep_stage1.toml").write_text("")
    (workspace / "study" / "runs").mkdir()
    (workspace / "exp" / "runs").mkdir(parents=True)  # another experiment's folder
    (workspace / "exp" / "summary.json").write_text('{"experiment": "mujoco", "checks": []}')
    before = hashes(workspace)
    assert_refused(safeoc(args, workspace), message)
    assert hashes(workspace) == before


def test_a_sweep_on_a_ray_cluster_it_cannot_reach_writes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The connection is tried before anything is written (a real unreachable address can
    # take minutes to give up, so the connection's failure is made at once here).
    from safeoc.experiments import sweeps

    def unreachable(address: str) -> None:
        raise sweeps.SweepError(f"cannot connect to the Ray cluster at {address}: refused")

    monkeypatch.setattr(sweeps, "connect_ray", unreachable)
    with pytest.raises(sweeps.SweepError, match="cannot connect"):
        sweeps.run_sweep(TINY_SWEEP, tmp_path / "new", backend="ray", address="127.0.0.1:9")
    assert not (tmp_path / "new").exists()


def test_own_earlier_output_is_resumed_or_replaced(workspace: Path) -> None:
    # The same sweep into its folder resumes it; an evaluation into its own earlier folder and
    # a critic study's report into its own folder are replaced.
    assert safeoc(["sweep", TINY_SWEEP, "--out", "sw2"], workspace).returncode == 0
    again = safeoc(["sweep", TINY_SWEEP, "--out", "sw2"], workspace)
    assert again.returncode == 0 and "(4 were already)" in again.stdout, again.stdout
    # The file renamed, a seed added, kept in its own folder: its four runs are kept.
    grown = Path(TINY_SWEEP).read_text().replace("seeds = [0, 1]", "seeds = [0, 1, 2]")
    assert grown != Path(TINY_SWEEP).read_text()
    (workspace / "sw2" / "grown.toml").write_text(grown)
    again = safeoc(["sweep", "sw2/grown.toml", "--out", "sw2"], workspace)
    assert again.returncode == 0 and "(4 were already)" in again.stdout, again.stdout
    (workspace / "sw3").mkdir()  # a sweep file alone in the folder it names
    (workspace / "sw3" / "tiny.toml").write_text(Path(TINY_SWEEP).read_text())
    assert safeoc(["sweep", "sw3/tiny.toml", "--out", "sw3"], workspace).returncode == 0
    # A sweep of other settings under the same name would drop the six runs: refused.
    other = workspace / "other" / "tiny.toml"
    other.parent.mkdir()
    other.write_text(grown.replace("psi = [0.0, 0.1]", "psi = [0.3]"))
    assert_refused(safeoc(["sweep", str(other), "--out", "sw2"], workspace), "holds 6 runs")
    for _ in range(2):
        result = safeoc(["evaluate", "run", "--exact", "--out", "ev"], workspace)
        assert result.returncode == 0, result.stderr
    for _ in range(2):
        result = safeoc(["reproduce", "critic-study", "--out", "study"], workspace)
        assert result.returncode == 0, result.stderr


def test_an_evaluation_is_not_written_over_another_runs(workspace: Path) -> None:
    # An --out folder of one run's evaluation or critic check takes that run's again, and
    # refuses another run's (a copy under another name is another run); nothing is changed.
    deep = ["train", "deep", "--env", "safeoc/FrozenFourRooms-v0", "--options", "2"]
    deep += ["--steps", "256", "--num-envs", "2", "--n-steps", "128", "--no-compile"]
    assert main([*deep, "--no-tensorboard", "--no-progress", "--out", str(workspace / "d")]) == 0
    for run in ("run", "d"):
        shutil.copytree(workspace / run, workspace / f"{run}2")
    cases = [
        (["evaluate", "RUN", "--exact"], "run", "ev", "an evaluation of run 'run'"),
        (["evaluate", "RUN", "--exact"], "d", "dx", "an exact evaluation of run 'd'"),
        (["evaluate", "RUN", "--exact", "--from-tables"], "d", "dx", "of run 'd', not of d2"),
        (["check-critic", "RUN", "--states", "2", "--rollouts", "2"], "d", "cc", "check of run"),
    ]
    assert safeoc(["evaluate", "run", "--exact", "--out", "ev"], workspace).returncode == 0
    for args, run, out, message in cases:  # its own earlier output is replaced
        result = safeoc([run if a == "RUN" else a for a in args] + ["--out", out], workspace)
        assert result.returncode == 0, result.stderr
        before = hashes(workspace)
        other = [f"{run}2" if a == "RUN" else a for a in args] + ["--out", out]
        assert_refused(safeoc(other, workspace), message)
        assert hashes(workspace) == before
    # The same run by a link to it, or as "." from inside it, is the same run.
    (workspace / "link").symlink_to(workspace / "d")
    check = ["check-critic", "link", "--states", "2", "--rollouts", "2", "--out", "cc"]
    assert safeoc(check, workspace).returncode == 0
    inside = ["check-critic", ".", "--states", "2", "--rollouts", "2", "--out", "../cc"]
    assert safeoc(inside, workspace / "d").returncode == 0


def test_a_critic_study_of_one_run_folder_checks_that_run(tmp_path: Path) -> None:
    from safeoc.experiments.critic_study import study_runs

    run = tmp_path / "runs" / "r"
    args = ["train", "deep", *DEEP_TINY, "--no-progress", "--no-tensorboard", "--out", str(run)]
    assert safeoc(args, tmp_path).returncode == 0
    assert study_runs(run) == [run] and study_runs(run.parent) == [run]


def test_version_names_safeoc_and_its_dependencies(tmp_path: Path) -> None:
    from importlib.metadata import version

    import safeoc as package

    result = safeoc(["--version"], tmp_path)
    assert result.returncode == 0 and result.stderr == ""
    assert result.stdout.startswith(f"safeoc {package.__version__} (")
    assert f"torch {version('torch')}" in result.stdout
    assert f"gymnasium {version('gymnasium')}" in result.stdout
    assert result.stdout.count("\n") == 1


def test_a_bare_command_group_prints_its_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    assert "Commands:" in capsys.readouterr().out
    assert main(["train"]) == 0
    out = capsys.readouterr().out
    assert "tabular" in out and "deep" in out


def test_actor_step_sizes_above_1_train(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tiny = ["--trials", "1", "--episodes", "3", "--no-progress", "--alpha-theta", "2"]
    assert main(["train", "tabular", *tiny, "--alpha-kappa", "5", "--out", str(tmp_path)]) == 0
    soc = json.loads((tmp_path / "config.json").read_text())["soc"]
    assert soc["alpha_theta"] == 2.0 and soc["alpha_kappa"] == 5.0


def test_negative_psi_trains_as_risk_seeking_with_a_note(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tiny = ["--trials", "1", "--episodes", "3", "--no-progress", "--psi", "-0.5"]
    assert main(["train", "tabular", *tiny, "--out", str(tmp_path / "tab")]) == 0
    err = capsys.readouterr().err
    assert "note: psi = -0.5 < 0 rewards the variance of return (a risk-seeking agent)" in err
    deep = ["--steps", "256", "--n-steps", "128", "--minibatches", "4", "--no-tensorboard"]
    args = ["train", "deep", "--env", "CartPole-v1", *deep, "--no-progress", "--psi", "-2"]
    assert main([*args, "--out", str(tmp_path / "deep")]) == 0
    assert "note: psi = -2 < 0 rewards" in capsys.readouterr().err
    assert json.loads((tmp_path / "deep" / "config.json").read_text())["psi"] == -2.0
    assert main(["train", "tabular", *tiny[:-1], "0", "--out", str(tmp_path / "oc")]) == 0
    assert "risk-seeking" not in capsys.readouterr().err
