"""MkDocs hooks of the documentation site (mkdocs.yml): pages from outside ``docs/``.

- The committed reports (``results/*/report.md`` and their figures), ``benchmarks/RESULTS.md``
  and ``CHANGELOG.md`` become pages, read from the repository at build time.
- A committed report that the navigation does not list yet is added to its "Results" section,
  titled by the report's first heading, so committing a new experiment's report cannot break
  ``mkdocs build --strict`` (which refuses a page left out of the navigation).
- ``cli.md`` is generated from the Typer app (``safeoc.cli_reference``).
- Relative links in every page are resolved against the page's file in the repository: a link
  to a file that is a page or an image of the site points to it there; a link to any other
  file of the repository (source, run folders, JSON) becomes the file's path as inline code,
  since the site does not hold it. A link to a path that does not exist is left alone, so
  ``mkdocs build --strict`` fails on it.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mkdocs.structure.files import Files

ROOT = Path(__file__).resolve().parent
LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")


def outside_pages() -> dict[str, str]:
    """Repository path -> site path of every file taken from outside docs/."""
    pages = {"benchmarks/RESULTS.md": "benchmarks.md", "CHANGELOG.md": "changelog.md"}
    for report in sorted(ROOT.glob("results/*/report.md")):
        folder = report.parent
        for f in [report, *sorted(folder.rglob("*.png"))]:
            rel = f.relative_to(ROOT).as_posix()
            pages[rel] = "reports/" + f.relative_to(ROOT / "results").as_posix()
    return pages


def site_path_of(repo_path: str) -> str | None:
    """Where a repository file is on the site, or None."""
    if repo_path.startswith("docs/"):
        return repo_path.removeprefix("docs/")
    return outside_pages().get(repo_path)


def report_title(report: Path) -> str:
    """A report's first Markdown heading, or its folder's name."""
    for line in report.read_text().splitlines():
        if line.startswith("# "):
            return line[2:].strip()
    return report.parent.name


def nav_paths(nav: Any) -> set[str]:
    """Every page path a (nested) navigation lists."""
    if isinstance(nav, str):
        return {nav}
    if isinstance(nav, dict):
        return set().union(*(nav_paths(v) for v in nav.values()))
    if isinstance(nav, list):
        return set().union(*(nav_paths(v) for v in nav))
    return set()


def with_every_report(nav: list[Any]) -> list[Any]:
    """``nav`` with each committed report it lacks appended to its "Results" section (before
    "Benchmarks"), or to a new "Results" section at its end."""
    listed = nav_paths(nav)
    missing = [
        {report_title(ROOT / repo): site}
        for repo, site in outside_pages().items()
        if repo.endswith("/report.md") and site not in listed
    ]
    if not missing:
        return nav
    out = [dict(e) if isinstance(e, dict) else e for e in nav]
    for entry in out:
        if isinstance(entry, dict) and "Results" in entry:
            section = list(entry["Results"])
            at = next(
                (i for i, e in enumerate(section) if isinstance(e, dict) and "Benchmarks" in e),
                len(section),
            )
            entry["Results"] = section[:at] + missing + section[at:]
            return out
    return [*out, {"Results": missing}]


def on_config(config: Any) -> Any:
    if config.get("nav"):
        config["nav"] = with_every_report(config["nav"])
    return config


def on_files(files: Files, config: Any) -> Files:
    from mkdocs.structure.files import File

    for repo_path, site_path in outside_pages().items():
        files.append(File.generated(config, site_path, abs_src_path=str(ROOT / repo_path)))
    from safeoc.cli_reference import cli_reference

    files.append(File.generated(config, "cli.md", content=cli_reference()))
    return files


def repo_path_of_page(src_uri: str) -> str:
    for repo_path, site_path in outside_pages().items():
        if site_path == src_uri:
            return repo_path
    return "docs/" + src_uri


def on_page_markdown(markdown: str, page: Any, config: Any, files: Files) -> str:
    here = posixpath.dirname(repo_path_of_page(page.file.src_uri))
    site_here = posixpath.dirname(page.file.src_uri)

    def rewrite(match: re.Match[str]) -> str:
        bang, text, target = match.groups()
        if re.match(r"^[a-z]+:|^#|^/", target):
            return match.group(0)
        path, _, anchor = target.partition("#")
        repo_path = posixpath.normpath(posixpath.join(here, path))
        if not (ROOT / repo_path).exists():
            return match.group(0)  # broken: left for --strict to report
        site_path = site_path_of(repo_path)
        if site_path is None:
            return f"{text} (`{repo_path}`)" if text and text != repo_path else f"`{repo_path}`"
        rel = posixpath.relpath(site_path, site_here or ".")
        return f"{bang}[{text}]({rel}{'#' + anchor if anchor else ''})"

    return LINK.sub(rewrite, markdown)
