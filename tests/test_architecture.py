"""The rooms of the package and the direction of their imports (docs/architecture.md)."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).parents[1] / "src"

ROOMS = {
    "base": ("safeoc.io", "safeoc.checks", "safeoc.checkpoint", "safeoc.returns", "safeoc.runs"),
    "envs": ("safeoc.envs",),
    "tabular": ("safeoc.tabular",),
    "deep": ("safeoc.deep",),
    "plotting": ("safeoc.plotting",),
    "experiments": ("safeoc.experiments",),
    "interface": ("safeoc.agents", "safeoc.options", "safeoc.cli", "safeoc.cli_reference"),
}
MAY_IMPORT = {
    "base": {"base"},
    "envs": {"base", "envs"},
    "tabular": {"base", "envs", "tabular"},
    "deep": {"base", "envs", "deep"},
    "plotting": {"base", "envs", "plotting"},
    "experiments": {"base", "envs", "tabular", "deep", "plotting", "experiments"},
    "interface": set(ROOMS),
}


def room_of(module: str) -> str | None:
    for room, prefixes in ROOMS.items():
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return room
    return None  # the package itself: ``import safeoc`` (its version, the registrations)


def imports(path: Path) -> set[str]:
    """Every safeoc module ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
    return {m for m in found if m == "safeoc" or m.startswith("safeoc.")}


def violations(src: Path) -> list[str]:
    """Imports against ``MAY_IMPORT`` in the package under ``src``, and modules in no room."""
    wrong = []
    for path in sorted((src / "safeoc").rglob("*.py")):
        name = ".".join(path.relative_to(src).with_suffix("").parts).removesuffix(".__init__")
        if name == "safeoc":
            continue
        room = room_of(name)
        if room is None:
            wrong.append(f"{name} is in no room of docs/architecture.md")
            continue
        for target in imports(path):
            target_room = room_of(target)
            if target_room is not None and target_room not in MAY_IMPORT[room]:
                wrong.append(f"{name} ({room}) imports {target} ({target_room})")
    return wrong


def test_every_module_is_in_a_room_and_imports_only_the_rooms_below() -> None:
    assert len(list((SRC / "safeoc").rglob("*.py"))) > 30
    assert violations(SRC) == []


def test_the_rule_catches_an_import_upwards_and_a_module_outside_the_rooms(
    tmp_path: Path,
) -> None:
    (tmp_path / "safeoc" / "deep").mkdir(parents=True)
    (tmp_path / "safeoc" / "deep" / "x.py").write_text(
        "def f():\n    from safeoc.tabular.train import load_run\n"
    )
    (tmp_path / "safeoc" / "stray.py").write_text("import safeoc.io\n")
    assert violations(tmp_path) == [
        "safeoc.deep.x (deep) imports safeoc.tabular.train (tabular)",
        "safeoc.stray is in no room of docs/architecture.md",
    ]


def module_graph(src: Path) -> dict[str, set[str]]:
    """Each module of the package under ``src`` and the package's modules it imports (at the
    top or inside a function; ``from safeoc.x import y`` counts as an import of safeoc.x, or
    of safeoc.x.y where that is a module)."""
    names = {
        ".".join(path.relative_to(src).with_suffix("").parts).removesuffix(".__init__"): path
        for path in (src / "safeoc").rglob("*.py")
    }
    graph = {}
    for name, path in names.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module in names:
                subs = {f"{node.module}.{a.name}" for a in node.names} & set(names)
                targets |= subs or {node.module}
            elif isinstance(node, ast.Import):
                targets |= {a.name for a in node.names if a.name in names}
        graph[name] = targets - {name}
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The circles of imports among modules other than the package itself (``safeoc``,
    whose ``__init__`` registers what the rooms below offer), each from its first module in
    sorted order."""
    circles = []
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> None:
        for nxt in sorted(graph.get(node, ())):
            if nxt == "safeoc":
                continue
            if nxt in path:
                circle = path[path.index(nxt) :]
                start = circle.index(min(circle))
                circle = circle[start:] + circle[:start]
                if circle not in circles:
                    circles.append(circle)
            elif nxt not in done:
                visit(nxt, [*path, nxt])
        done.add(node)

    for name in sorted(graph):
        if name != "safeoc" and name not in done:
            visit(name, [name])
    return circles


def test_no_module_imports_itself_through_others() -> None:
    assert import_circles(module_graph(SRC)) == []


def test_the_circle_check_sees_a_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "safeoc": {"a"}, "e": {"safeoc"}}
    assert import_circles(graph) == [["a", "b", "c"]]
    assert import_circles({"a": {"b"}, "b": set()}) == []
