"""Run folders and atomic file writes: nothing is ever left half-written."""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it onto ``path``.

    A crash or an exception inside ``write`` leaves ``path`` as it was, and no folder made for
    it; an ``OSError`` names ``path``, not the temporary file.
    """
    target = Path(path)
    tmp_name = ""
    with made_folder(target.parent):
        try:
            fd, tmp_name = tempfile.mkstemp(
                dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"
            )
            os.close(fd)
            write(Path(tmp_name))
            os.chmod(tmp_name, 0o666 & ~current_umask())  # not mkstemp's 0600: results are shared
            os.replace(tmp_name, target)
        except OSError as err:
            if err.filename in (None, tmp_name):  # a full disk: name the file meant
                raise OSError(err.errno, err.strerror or str(err), str(target)) from None
            raise
        finally:
            if tmp_name and os.path.exists(tmp_name):
                os.unlink(tmp_name)
    return target


@contextmanager
def made_folder(folder: Path) -> Iterator[Path]:
    """Make ``folder`` and its missing parents for the block; if the block fails, remove those
    of them that are still empty."""
    missing = []
    parent = folder
    while not parent.exists() and parent != parent.parent:
        missing.append(parent)
        parent = parent.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        yield folder
    except BaseException:
        for made in missing:  # deepest first
            with suppress(OSError):
                made.rmdir()
        raise


@contextmanager
def written_together(folder: Path) -> Iterator[Path]:
    """A staging folder beside ``folder`` for the block to write into; when the block succeeds
    its files are moved into ``folder`` (each by an atomic rename), when it fails none is: a
    set of result files is written whole or not at all."""
    with made_folder(folder.parent):
        staging = Path(
            tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.", suffix=".partial")
        )
        try:
            yield staging
            with made_folder(folder):
                for item in sorted(staging.iterdir()):
                    os.replace(item, folder / item.name)
        finally:
            shutil.rmtree(staging, ignore_errors=True)


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def write_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    return write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file; a damaged one is a ``ValueError`` naming it."""
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{p} is not valid JSON ({err})") from None


def read_table(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A JSON file that must hold an object (``ValueError`` naming the file otherwise)."""
    data = read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(data).__name__}")
    return data


# Of the config.json files safeoc writes. 2: deep configs hold env_kwargs (version 1 ones held
# none, so theirs is {}). 3: deep configs hold variance_target, variance_lambda and
# side_variance_heads (older runs used the paper's td target, no side heads). 4: deep configs
# hold network (older runs read as auto, which gives their MLP on every flat observation). A
# config without the key is of version 1. 5: deep configs hold sign_rewards (older runs trained
# on the rewards themselves). 6: deep configs hold variance_loss, variance_loss_beta and
# side_variance_losses (older runs fitted their variance critics by the squared error). 7: deep
# configs hold variance_max_grad_norm (older runs clipped the variance groups at max_grad_norm).
CONFIG_VERSION = 7


def read_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A run's ``config.json`` as a dict without its bookkeeping keys but ``config_version``;
    refused (``ValueError`` naming the file) if it is not a JSON object or comes from a newer
    safeoc."""
    data = read_table(path)
    version = data.get("config_version", 1)
    if not isinstance(version, int) or version > CONFIG_VERSION:
        raise ValueError(
            f"{path} has config_version {version!r}; this safeoc reads up to {CONFIG_VERSION}"
        )
    kept = {k: v for k, v in data.items() if k not in ("trainer", "safeoc_version")}
    return kept | {"config_version": version}


def require_fields(
    data: dict[str, Any], names: set[str], optional: frozenset[str], where: str
) -> None:
    """Refuse a saved config that lacks fields (other than ``optional`` ones) or has unknown
    ones: a saved config is never filled with defaults."""
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where} has unknown fields {unknown}")
    missing = sorted(names - set(data) - optional)
    if missing:
        raise ValueError(f"{where} lacks the fields {missing} (a saved config is never defaulted)")


MARKER_FILE = ".safeoc"  # in every folder safeoc makes; only such a folder is ever removed


def check_removable(folder: Path) -> None:
    """Refuse (``ValueError``, one line) to remove ``folder`` unless safeoc made it (its
    marker file is there), and never the current directory or one of its parents."""
    resolved, here = folder.resolve(), Path.cwd().resolve()
    if resolved == here or resolved in here.parents:
        raise ValueError(
            f"refusing to remove {folder}: it is the current directory or one of its parents"
        )
    if not (folder / MARKER_FILE).is_file():
        raise ValueError(
            f"refusing to remove {folder}: safeoc did not make it (no {MARKER_FILE} marker); "
            "remove it yourself or choose another --out"
        )


def mark_folder(folder: Path, kind: str) -> None:
    """Create ``folder`` (and parents) and write the marker that says safeoc made it."""
    existed = folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    try:
        write_text(folder / MARKER_FILE, f"{kind}\n")
    except OSError:
        if not existed:
            shutil.rmtree(folder, ignore_errors=True)
        raise


@contextmanager
def removed_on_failure(folder: Path) -> Iterator[None]:
    """Remove ``folder``, a run folder just made, if the block fails: a run that could not
    write its config and first checkpoint (a full disk, Ctrl-C) leaves nothing behind."""
    try:
        yield
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def prepare_output_folder(folder: Path, kind: str, overwrite: bool, exists_hint: str) -> None:
    """Make ``folder`` an empty output folder of safeoc's: a non-empty one is refused with
    ``exists_hint`` unless ``overwrite``, and then removed only if ``check_removable`` allows;
    a path that is a file is refused."""
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder} is a file, not a folder")
    if folder.exists() and any(folder.iterdir()):
        if not overwrite:
            raise ValueError(f"{folder} exists; {exists_hint}")
        check_removable(folder)
        check_not_in_use(folder)
        shutil.rmtree(folder)
    mark_folder(folder, kind)


def check_own_output(
    folder: Path, own: Callable[[Path], bool], what: str, inputs: tuple[Path, ...] = ()
) -> None:
    """Refuse (``ValueError``, one line) an output folder that holds anything but ``what``:
    ``folder`` may be new, empty (its marker and the command's ``inputs``, such as its sweep
    file, aside) or ``own(folder)``, a folder of this command's own earlier output, which is
    then added to or replaced."""
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder} is a file, not a folder")
    skip = {p.resolve() for p in inputs}
    held = folder.is_dir() and any(
        p.name != MARKER_FILE and p.resolve() not in skip for p in folder.iterdir()
    )
    if held and not own(folder):
        raise ValueError(f"{folder} holds files that are not {what}; choose an empty or new folder")


def recorded_run(path: Path) -> str | None:
    """The name of the run folder a result file (``path``, JSON) records in its ``run``
    field, or None where it records none (an older file) or cannot be read."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    run = data.get("run") if isinstance(data, dict) else None
    name = Path(run).name if isinstance(run, str) else ""
    return name if name not in ("", "..") else None  # "." and ".." name no folder


def check_same_run(folder: Path, file: str, run: Path, what: str) -> None:
    """Refuse (``ValueError``, one line) an output folder whose ``file`` records another run
    than ``run``: its result would be replaced by this run's. Runs are told apart by their
    folder's name (a deep run's name carries a hash of its settings)."""
    found = recorded_run(folder / file)
    if found is not None and found != run.resolve().name:
        raise ValueError(
            f"{folder} holds {what} of run {found!r}, not of {run}; choose another folder"
        )


LOCK_FILE = ".lock"


@contextmanager
def run_lock(folder: Path) -> Iterator[None]:
    """Hold ``folder``'s lock (an empty ``.lock`` file, locked with ``flock``; the system
    releases it when the process dies) while the block runs: one writer per run folder. A
    second process is refused in one line (``ValueError``)."""
    try:
        import fcntl
    except ImportError:  # no POSIX locks on this system: no check
        yield
        return
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / LOCK_FILE).open("a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ValueError(
                f"{folder} is in use by another safeoc process; wait for it or stop it first"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def check_not_in_use(folder: Path) -> None:
    """``run_lock`` for an instant: refuse a folder another process holds."""
    if (folder / LOCK_FILE).is_file():
        with run_lock(folder):
            pass


def read_parquet(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read a parquet table from one snapshot of ``path``'s bytes.

    The reader opens a path more than once (footer, then pages); reading the bytes first keeps
    a concurrent ``atomic_write`` of the same file from mixing two versions.
    """
    import pandas as pd

    return pd.read_parquet(io.BytesIO(Path(path).read_bytes()))


class Interrupted(Exception):
    """Ctrl-C during training: the run keeps its last checkpoint; the message says where it
    stands and how to go on (the command line prints it in one line and exits 130)."""


class RunMismatch(ValueError):
    """A run folder holds a run whose settings differ from the requested ones."""


def check_same_settings(
    folder: str | os.PathLike[str],
    saved: dict[str, Any],
    requested: dict[str, Any],
    ignore: frozenset[str] = frozenset(),
) -> None:
    """Raise ``RunMismatch`` naming every field (outside ``ignore``) whose saved value differs
    from the requested one: a finished or partial run is never kept or resumed under settings
    it was not trained with."""
    names = sorted((set(saved) | set(requested)) - ignore)
    diffs = [
        f"{name} {saved.get(name)!r} (requested {requested.get(name)!r})"
        for name in names
        if saved.get(name) != requested.get(name)
    ]
    if diffs:
        raise RunMismatch(
            f"{folder} holds a run with other settings: {', '.join(diffs)}; "
            "use another output folder, or delete that run to train it anew"
        )
