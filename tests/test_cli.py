"""The command line: output of each command and one-line errors for bad values."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import pytest

from safeoc.cli import main


def test_env_show_prints_grid(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["env", "show"]) == 0
    out = capsys.readouterr().out
    grid = out.splitlines()[:13]
    assert sum(row.count("F") for row in grid) == 15 and sum(row.count("G") for row in grid) == 1
    assert "state 62" in out and "104 free states" in out


def test_env_show_png(tmp_path: Path) -> None:
    path = tmp_path / "fig1.png"
    assert main(["env", "show", "--render", "png", "--out", str(path)]) == 0
    image = mpimg.imread(path)
    assert image.shape[:2] == (400, 400)


def test_env_show_unknown_env(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["env", "show", "--env", "Nope-v0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: unknown environment 'Nope-v0'") and "\n" not in err


def test_env_show_not_a_grid(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["env", "show", "--env", "CartPole-v1"]) == 2
    assert "not one" in capsys.readouterr().err


def test_bad_choice_exits_nonzero() -> None:
    assert main(["env", "show", "--render", "jpeg"]) == 2
