"""The command-line reference as Markdown, generated from the Typer app (``safeoc.cli.app``),
so that the documentation site's page cannot drift from the commands."""

from __future__ import annotations

import enum
import typing
from typing import Any

import typer

HIDDEN_DEFAULTS = (None, "", ())


def command_tree() -> Any:
    """The click command behind ``safeoc``."""
    from safeoc.cli import app

    return typer.main.get_command(app)


def walk(command: Any, path: tuple[str, ...]) -> list[tuple[tuple[str, ...], Any]]:
    """Every command under ``command`` (groups first), depth first, in name order.

    Args:
        command: a click command or group.
        path: the words that call it (``("safeoc", "train")``).

    Returns:
        (words, command) for the command itself and each one below it.
    """
    found = [(path, command)]
    if is_group(command):
        for name in sorted(command.list_commands(None)):  # with the experiment files
            sub = command.get_command(None, name)
            if not sub.hidden:
                found += walk(sub, (*path, name))
    return found


def is_group(command: Any) -> bool:
    return hasattr(command, "commands")


def type_name(param: Any) -> str:
    """The kind of value a parameter takes, from its annotation."""
    if getattr(param, "is_flag", False):
        return "flag"
    kind = param.type_descriptor.annotation
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    kind = args[0] if args else kind
    if isinstance(kind, type) and issubclass(kind, enum.Enum):
        return " \\| ".join(str(m.value) for m in kind)
    return getattr(kind, "__name__", str(kind)).lower()


def default_text(param: Any) -> str:
    default = param.default
    if getattr(param, "required", False):
        return "required"
    if isinstance(default, enum.Enum):
        default = default.value
    return "" if default in HIDDEN_DEFAULTS or callable(default) else f"`{default}`"


def option_row(param: Any) -> str:
    """One table row: the option's names, its type, its default and its help."""
    names = ", ".join(f"`{n}`" for n in (*param.opts, *param.secondary_opts))
    text = (param.help or "").replace("|", "\\|").replace("\n", " ")
    return f"| {names} | {type_name(param)} | {default_text(param)} | {text} |"


def command_section(words: tuple[str, ...], command: Any) -> list[str]:
    """The Markdown section of one command: usage, help, arguments and options."""
    lines = [f"## `{' '.join(words)}`", ""]
    help_text = (command.help or "").strip()
    if help_text:
        lines += [help_text, ""]
    arguments = [p for p in command.params if p.param_type_name == "argument"]
    usage = [*words, "[OPTIONS]", *(a.name.upper() for a in arguments)]
    usage += ["COMMAND", "[ARGS]..."] if is_group(command) else []
    lines += ["```text", " ".join(usage), "```", ""]
    options = [p for p in command.params if p.param_type_name == "option" and not p.hidden]
    if is_group(command):
        subs = [n for n in sorted(command.commands) if not command.commands[n].hidden]
        lines += ["Commands: " + ", ".join(f"`{' '.join((*words, n))}`" for n in subs), ""]
    if arguments:
        lines += ["| argument | type | help |", "|---|---|---|"]
        for a in arguments:
            lines.append(f"| `{a.name.upper()}` | {type_name(a)} | {a.help or ''} |")
        lines.append("")
    if options:
        lines += ["| option | type | default | help |", "|---|---|---|---|"]
        lines += [option_row(p) for p in options]
        lines.append("")
    return lines


def cli_reference() -> str:
    """The whole reference page (Markdown): every command, every option with its default."""
    lines = [
        "# Command line",
        "",
        "Every command of `safeoc`, generated from the program itself when the site is built "
        "(`safeoc COMMAND --help` prints the same).",
        "",
    ]
    for words, command in walk(command_tree(), ("safeoc",)):
        lines += command_section(words, command)
    return "\n".join(lines)
