"""The command line: output of each command and one-line errors for bad values."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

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


RENAMED = {
    "tabular": {"n_options": "--options"},
    "deep": {
        "n_options": "--options",
        "total_steps": "--steps",
        "n_epochs": "--epochs",
        "n_minibatches": "--minibatches",
        "learning_rate": "--lr",
    },
}


def config_defaults(trainer: str) -> dict[str, object]:
    """Every setting of a trainer's config with its default, flat."""
    from dataclasses import asdict

    from safeoc.deep.config import PPOCConfig
    from safeoc.tabular.config import TabularRunConfig

    if trainer == "deep":
        return asdict(PPOCConfig())
    data = asdict(TabularRunConfig())
    soc = data.pop("soc")
    return {**data, **soc}


@pytest.mark.parametrize("trainer", ["tabular", "deep"])
def test_help_lists_every_config_field_with_its_default_at_80_columns(
    trainer: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`train TRAINER --help` has one option per config field, showing the dataclass's default
    (a typed-in one had drifted: --temperature said 1.0), and reads at 80 columns: no line is
    longer and no option name is cut."""
    monkeypatch.setenv("COLUMNS", "80")
    assert main(["train", trainer, "--help"]) == 0
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) <= 80
    assert "\u2026" not in text
    entries = text.split("\n  --")[1:]  # one per option, wrapped lines joined
    lines = {"--" + e.split()[0]: " ".join(e.split()) for e in entries}
    defaults = config_defaults(trainer)
    assert len(defaults) > 20
    for name, default in defaults.items():
        flag = RENAMED[trainer].get(name, "--" + name.replace("_", "-"))
        assert flag in lines, (name, sorted(lines))
        line = lines[flag]
        shown = line.rsplit("[", 1)[1].split("]")[0]
        if isinstance(default, bool):
            assert line.startswith(f"{flag[2:]} / --no-{flag[2:]}"), line
            assert shown == ("yes" if default else "no"), (name, line)
        elif default is None:
            assert shown == "none", (name, line)
        elif isinstance(default, dict):
            assert json.loads(shown) == default, (name, line)
        elif isinstance(default, str):
            assert shown == default, (name, line)
        else:
            assert float(shown) == default, (name, line)


def test_given_options_reach_the_saved_config(tmp_path: Path) -> None:
    """Values given on the command line (renamed flags, choices, JSON, flags) are the saved
    config's; the others keep the dataclass defaults."""
    out = tmp_path / "run"
    args = ["train", "tabular", "--out", str(out), "--trials", "2", "--episodes", "3"]
    args += ["--options", "3", "--bootstrap", "expected", "--kappa-at-start", "--no-progress"]
    args += ["--env", "FrozenLake-v1", "--env-kwargs", '{"is_slippery": false}', "--psi", "0.25"]
    assert main(args) == 0
    saved = json.loads((out / "config.json").read_text())
    want = config_defaults("tabular") | {
        "trials": 2,
        "episodes": 3,
        "n_options": 3,
        "bootstrap": "expected",
        "kappa_at_start": True,
        "env": "FrozenLake-v1",
        "env_kwargs": {"is_slippery": False},
        "psi": 0.25,
    }
    soc = saved.pop("soc")
    got = {**saved, **soc}
    for name, value in want.items():
        assert got[name] == value, name


def test_every_config_field_has_a_docstring() -> None:
    """The generated options need one docstring per field; a field without one is refused
    when the options are built."""
    from dataclasses import dataclass

    from safeoc.options import config_options, field_docs
    from safeoc.tabular.soc import SOCConfig

    assert field_docs(SOCConfig)["gamma"] == "Discount (paper: 0.99)."

    @dataclass
    class Half:
        a: int = 1
        """Documented."""
        b: int = 2

    with pytest.raises(TypeError, match=r"Half\.b has no docstring"):
        config_options(Half)


def test_a_missing_optional_dependency_is_one_line_naming_its_extra(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Evaluating a deep run where PyTorch is not installed (the base install): one line that
    names the extra to install, exit 2, no traceback."""
    import sys

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"trainer": "deep"}))
    monkeypatch.setitem(sys.modules, "torch", None)  # ``import torch`` now fails
    for name in [
        m for m in sys.modules if m.startswith("safeoc.deep.") and m != "safeoc.deep.config"
    ]:
        monkeypatch.delitem(sys.modules, name)
    assert main(["evaluate", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert "torch" in err and "pip install -e '.[deep]'" in err


def test_every_command_listing_says_what_it_does() -> None:
    """A command's line in ``--help`` is its docstring's first sentence, cut by click at the
    first ". ": it must not end at an abbreviation (e.g. "Fig.") or be empty."""
    import typer
    import typer.main

    from safeoc.cli import app

    def commands(group: Any, ctx: typer.Context) -> list[tuple[str, Any]]:
        found = []
        for name in group.list_commands(ctx):
            command = group.get_command(ctx, name)
            found.append((name, command))
            if hasattr(command, "list_commands"):
                found += [(f"{name} {n}", c) for n, c in commands(command, ctx)]
        return found

    root = typer.main.get_command(app)
    listed = commands(root, typer.Context(root))
    assert len(listed) > 15
    for name, command in listed:
        line = command.get_short_help_str(limit=200)
        assert line.strip(), name
        assert not line.endswith(("Fig.", "e.g.", "i.e.", "Eq.", "vs.")), (name, line)
