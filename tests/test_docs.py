"""The documentation: tutorials run as written, relative links resolve, the CLI reference lists
every command and option, and the public API has docstrings naming its arguments."""

from __future__ import annotations

import importlib
import inspect
import re
import shutil
import socket
import subprocess
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = [
    p for p in sorted((ROOT / "docs" / "tutorials").glob("*.md")) if "```python" in p.read_text()
]
RAY_TUTORIAL = ROOT / "docs" / "tutorials" / "ray.md"
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)
BASH = re.compile(r"^```bash\n(.*?)^```", re.S | re.M)


def python_blocks(page: Path) -> list[str]:
    return FENCE.findall(page.read_text())


@pytest.mark.parametrize("page", TUTORIALS, ids=lambda p: p.stem)
def test_a_tutorials_code_runs_as_written(
    page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocks = python_blocks(page)
    assert blocks, f"{page.name} has no Python code"
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": "__tutorial__"}
    for block in blocks:  # one session, as a reader typing them in order would
        exec(compile(block, str(page), "exec"), namespace)


@pytest.mark.xdist_group("ray")  # its `ray stop --force` stops every Ray cluster here
def test_the_ray_tutorial_runs_as_written(tmp_path: Path) -> None:
    # Its bash blocks in one shell, from a copy of the repository's examples, with a free port
    # where the page says 6380; the sweep's results must be there at the end.
    if shutil.which("ray") is None:
        pytest.skip("ray is not installed (pip install -e '.[ray]')")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    script = "\n".join(BASH.findall(RAY_TUTORIAL.read_text())).replace("6380", str(port))
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    try:
        done = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", script],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        subprocess.run(["ray", "stop", "--force"], capture_output=True)
    assert done.returncode == 0, done.stderr[-2000:]
    frame = pd.read_parquet(tmp_path / "runs" / "ray_tiny" / "results.parquet")
    assert len(frame) == 4 and set(frame["psi"]) == {0.0, 0.1}
    assert (tmp_path / "runs" / "ray_tiny" / "aggregate.md").is_file()


def relative_links(page: Path) -> list[str]:
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    text = re.sub(r"`[^`\n]*`", "", text)
    links = [m.group(1) for m in LINK.finditer(text)]
    return [t for t in links if not re.match(r"^[a-z]+:|^#", t)]


PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
GENERATED = {ROOT / "docs" / "cli.md"}  # written by mkdocs_hooks.py when the site is built


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page: Path) -> None:
    broken = [
        link
        for link in relative_links(page)
        if not (target := (page.parent / link.partition("#")[0]).resolve()).exists()
        and target not in GENERATED
    ]
    assert not broken, f"{page.relative_to(ROOT)}: links to nothing: {broken}"


def test_the_link_check_sees_a_broken_link(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("[ok](page.md) [gone](missing.md#x) `[code](nope.md)` [web](https://x.org)\n")
    assert relative_links(page) == ["page.md", "missing.md#x"]


API_MODULES = (
    "safeoc.agents",
    "safeoc.envs",
    "safeoc.returns",
    "safeoc.tabular.soc",
    "safeoc.tabular.exact",
    "safeoc.tabular.montecarlo",
    "safeoc.runs",
)


def public_callables() -> list[tuple[str, object]]:
    """Every public function and class of the API reference's modules, and every public
    method of those classes."""
    found = []
    for name in API_MODULES:
        module = importlib.import_module(name)
        for attr in sorted(vars(module)):
            obj = getattr(module, attr)
            if attr.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
                continue
            if inspect.isfunction(obj):
                found.append((f"{name}.{attr}", obj))
            elif inspect.isclass(obj):
                found.append((f"{name}.{attr}", obj))
                for m, member in vars(obj).items():
                    if not m.startswith("_") and inspect.isfunction(member):
                        found.append((f"{name}.{attr}.{m}", member))
    return found


def undocumented(obj: object) -> list[str]:
    """What a docstring lacks: all of it, or the names of the parameters it does not mention."""
    doc = inspect.getdoc(obj) or ""
    if not doc.strip():
        return ["a docstring"]
    if not inspect.isfunction(obj):
        return []
    signature = inspect.signature(obj)
    params = [p for p in signature.parameters if p not in ("self", "cls")]
    gaps = [p for p in params if not re.search(rf"\b{re.escape(p)}\b", doc)]
    returns = signature.return_annotation
    if returns not in (None, "None", inspect.Signature.empty) and not re.search(
        r"^(Returns|Yields):", doc, re.M
    ):
        gaps.append("a Returns section")
    return gaps


def test_every_public_name_has_a_docstring_naming_its_arguments() -> None:
    gaps = {name: gap for name, obj in public_callables() if (gap := undocumented(obj))}
    assert not gaps, gaps


def test_the_docstring_check_sees_a_missing_argument() -> None:
    def documented(alpha: float, beta: float) -> float:
        """alpha times 2.

        Args:
            alpha: a number.
        """
        return 2 * alpha + 0 * beta

    assert undocumented(documented) == ["beta", "a Returns section"]
    assert undocumented(lambda: None) == ["a docstring"]


def test_the_cli_reference_lists_every_command_and_option() -> None:
    from safeoc.cli_reference import cli_reference, command_tree, walk

    page = cli_reference()
    for words, command in walk(command_tree(), ("safeoc",)):
        assert f"## `{' '.join(words)}`" in page
        for param in command.params:
            if param.param_type_name == "option" and not param.hidden:
                assert f"`{param.opts[0]}`" in page, (words, param.opts)
    (line,) = [x for x in page.splitlines() if x.startswith("| `--variance-target` |")]
    assert line.startswith("| `--variance-target` | td \\| deviation \\| dve |")
    assert line.endswith("[deviation] |")  # the deep trainer's defaults come from PPOCConfig


def load_hooks() -> object:
    spec = importlib.util.spec_from_file_location("mkdocs_hooks", ROOT / "mkdocs_hooks.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_committed_report_missing_from_the_navigation_is_added_to_results() -> None:
    hooks = load_hooks()
    title = hooks.report_title(ROOT / "results" / "mujoco" / "report.md")
    assert title == "Fig. 5 at the paper's scale: PPO, PPOC and Safe-PPOC"
    results = [{"The four rooms": "reports/fourrooms/report.md"}, {"Benchmarks": "benchmarks.md"}]
    nav = [{"Home": "index.md"}, {"Results": results}]
    listed = hooks.with_every_report(nav)
    section = listed[1]["Results"]
    assert section[0] == results[0] and section[-1] == results[-1]  # before Benchmarks
    assert {title: "reports/mujoco/report.md"} in section
    added = set().union(*(e.values() for e in section[1:-1]))
    assert added == {
        f"reports/{p.parent.name}/report.md"
        for p in ROOT.glob("results/*/report.md")
        if p.parent.name != "fourrooms"
    }
    assert nav[1]["Results"] == results  # the given navigation is not changed
    assert hooks.with_every_report(listed) == listed
    assert hooks.on_config({"nav": nav})["nav"] == listed  # what the build uses
    alone = hooks.with_every_report([{"Home": "index.md"}])
    assert alone[0] == {"Home": "index.md"} and "Results" in alone[1]
