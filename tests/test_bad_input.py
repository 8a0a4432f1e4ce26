"""Bad input as a user types it, through the real command in a child process: exit status 2,
one line naming the offending value or file, no traceback, and every file that existed before
left as it was."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

from safeoc.cli import main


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
