"""The command line: output of each command and one-line errors for bad values."""

from __future__ import annotations

import subprocess
import sys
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


def test_console_entry_point_flushes_output_and_exit_codes() -> None:
    # ``safeoc.cli.run`` ends the process with os._exit after flushing and the exit handlers.
    ok = subprocess.run(
        [sys.executable, "-m", "safeoc.cli", "env", "show"], capture_output=True, text=True
    )
    assert ok.returncode == 0 and "104 free states" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "safeoc.cli", "env", "show", "--env", "Nope-v0"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and bad.stderr.count("\n") == 1


def test_tabular_help_shows_the_configs_true_defaults(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every default in `train tabular --help` is the dataclass's (a typed-in one had drifted:
    --temperature said 1.0), and bracketed text is shown, not read as markup."""
    from dataclasses import fields

    from safeoc.tabular.soc import SOCConfig
    from safeoc.tabular.train import TabularRunConfig

    monkeypatch.setenv("COLUMNS", "200")
    assert main(["train", "tabular", "--help"]) == 0
    entries = capsys.readouterr().out.split("\n  --")[1:]  # one per option, wrapped lines joined
    lines = {"--" + e.split()[0]: " ".join(e.split()) for e in entries}
    option = {"n_options": "--options"}
    defaults = {f.name: f.default for f in fields(SOCConfig)}
    defaults |= {n: getattr(TabularRunConfig(), n) for n in ("trials", "episodes", "seed")}
    defaults["checkpoint_every"] = TabularRunConfig().checkpoint_every
    for name, default in defaults.items():
        flag = option.get(name, "--" + name.replace("_", "-"))
        line = lines[flag]
        shown = line.rsplit("[", 1)[1].split("]")[0]
        if isinstance(default, bool):
            assert shown == ("yes" if default else "no"), (name, line)
        elif isinstance(default, str):
            assert shown == default, (name, line)
        else:
            assert float(shown) == default, (name, line)
    assert "Threads [all cores]" in lines["--workers"]
