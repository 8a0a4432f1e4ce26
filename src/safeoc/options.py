"""Command-line options generated from the configuration dataclasses.

Each field of a config (``TabularRunConfig``, ``SOCConfig``, ``PPOCConfig``) becomes one option:
its flag (``--`` and the field name with dashes, or a shorter name given here), its type, the
first line of the field's docstring as help and the dataclass default in brackets, so that the
help cannot drift from the code. The command receives the values the user gave as one table of
settings, from which the config is built (an unset option keeps the config's default).
"""

from __future__ import annotations

import ast
import functools
import inspect
import itertools
import json
import textwrap
import typing
from collections.abc import Callable, Iterable
from dataclasses import MISSING, dataclass, fields
from enum import Enum
from typing import Annotated, Any, Literal

import typer


@dataclass(frozen=True)
class ConfigOption:
    """One config field as a command-line option."""

    name: str
    flag: str
    kind: Any  # the option's Python type: int, float, str, bool
    choices: tuple[str, ...] | None
    json_table: bool
    default: Any
    help: str

    def parameter(self) -> inspect.Parameter:
        """The option as a keyword parameter that Typer reads (default None: not given)."""
        extra: dict[str, Any] = {}
        kind = self.kind
        if self.choices is not None:  # Typer offers an Enum's values as the choices
            kind = Enum(self.name, {c: c for c in self.choices}, type=str)  # type: ignore[misc]
        elif self.json_table:
            extra["metavar"] = "<json>"
        if self.kind is bool:
            name = self.flag[2:]
            decls: tuple[str, ...] = (f"--{name}/--no-{name}",)
        else:
            decls = (self.flag,)
        info = typer.Option(*decls, help=f"{self.help} [{shown(self.default)}]", **extra)
        return inspect.Parameter(
            self.name,
            inspect.Parameter.KEYWORD_ONLY,
            default=None,
            annotation=Annotated[kind | None, info],
        )

    def value(self, given: Any) -> Any:
        """The setting from the command-line value."""
        if self.json_table:
            return json_object(self.flag, given)
        return given.value if isinstance(given, Enum) else given


class OptionError(ValueError):
    """A command-line value that cannot become a setting (one line, exit status 2)."""


def json_object(flag: str, text: str) -> dict[str, Any]:
    """A command-line value that must be a JSON object."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise OptionError(f"{flag} must be a JSON object, got {text!r} ({err})") from None
    if not isinstance(value, dict):
        raise OptionError(f"{flag} must be a JSON object, got {text!r}")
    return value


def shown(default: Any) -> str:
    """A default as the help shows it."""
    if isinstance(default, bool):
        return "yes" if default else "no"
    if default is None:
        return "none"
    if isinstance(default, dict):
        return json.dumps(default)
    return str(default)


def field_docs(cls: type) -> dict[str, str]:
    """The docstring of each field of a dataclass: the string literal written right after the
    field in the class body (as Sphinx and tyro read them)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for field_node, doc in itertools.pairwise(body):
        if (
            isinstance(field_node, ast.AnnAssign)
            and isinstance(field_node.target, ast.Name)
            and isinstance(doc, ast.Expr)
            and isinstance(doc.value, ast.Constant)
            and isinstance(doc.value.value, str)
        ):
            docs[field_node.target.id] = inspect.cleandoc(doc.value.value)
    return docs


def config_options(
    cls: type, flags: dict[str, str] | None = None, skip: Iterable[str] = ()
) -> list[ConfigOption]:
    """One option per field of the dataclass ``cls`` (but ``skip``), flags renamed by
    ``flags``; every field needs a docstring."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    out = []
    for f in fields(cls):
        if f.name in skip:
            continue
        if f.name not in docs:
            raise TypeError(f"{cls.__name__}.{f.name} has no docstring for its --help")
        default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
        kind, choices, table = option_type(hints[f.name])
        out.append(
            ConfigOption(
                name=f.name,
                flag=(flags or {}).get(f.name, "--" + f.name.replace("_", "-")),
                kind=kind,
                choices=choices,
                json_table=table,
                default=default,
                help=docs[f.name].split("\n\n")[0].replace("\n", " ").replace("``", ""),
            )
        )
    return out


def option_type(hint: Any) -> tuple[Any, tuple[str, ...] | None, bool]:
    """(type, choices, is a JSON table) of a field's type hint."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is Literal:
        return str, tuple(str(a) for a in typing.get_args(hint)), False
    if typing.get_origin(hint) is dict:
        return str, None, True
    if args and typing.get_origin(hint) is not None and len(args) == 1:  # X | None
        return option_type(args[0])
    if hint in (int, float, str, bool):
        return hint, None, False
    raise TypeError(f"no command-line option for a field of type {hint!r}")


def with_config_options(
    options: list[ConfigOption],
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Give a command the ``options`` besides its own parameters; it is called with
    ``settings``, the table of the options the user gave (their setting values)."""

    def decorate(command: Callable[..., Any]) -> Callable[..., Any]:
        own = [
            p
            for p in inspect.signature(command, eval_str=True).parameters.values()
            if p.name != "settings"
        ]
        names = {o.name for o in options}
        clash = names & {p.name for p in own}
        if clash:
            raise TypeError(f"{command.__name__} defines {sorted(clash)} itself")

        @functools.wraps(command)
        def run(**values: Any) -> Any:
            given = [(o, values.pop(o.name)) for o in options]
            settings = {o.name: o.value(v) for o, v in given if v is not None}
            return command(**values, settings=settings)

        run.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
            [*own, *(o.parameter() for o in options)]
        )
        return run

    return decorate
