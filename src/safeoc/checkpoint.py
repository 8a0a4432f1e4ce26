"""Checkpoints as plain arrays (``.npz``, never pickle) and generator states as integers."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from safeoc.io import atomic_write

MASK64 = (1 << 64) - 1


class CheckpointError(ValueError):
    """A checkpoint that is not ours, is damaged, or does not fit the run."""


def generator_state(rng: np.random.Generator) -> np.ndarray:
    """A PCG64 generator's full state as 6 uint64: state hi/lo, inc hi/lo, has_uint32, uinteger."""
    st = rng.bit_generator.state
    if st["bit_generator"] != "PCG64":
        raise ValueError(f"only PCG64 generators can be saved, got {st['bit_generator']}")
    state, inc = int(st["state"]["state"]), int(st["state"]["inc"])
    return np.array(
        [state >> 64, state & MASK64, inc >> 64, inc & MASK64, st["has_uint32"], st["uinteger"]],
        dtype=np.uint64,
    )


def generator_from_state(words: np.ndarray) -> np.random.Generator:
    """Inverse of ``generator_state``."""
    w = [int(x) for x in np.asarray(words, dtype=np.uint64)]
    bit_gen = np.random.PCG64()
    bit_gen.state = {
        "bit_generator": "PCG64",
        "state": {"state": (w[0] << 64) | w[1], "inc": (w[2] << 64) | w[3]},
        "has_uint32": w[4],
        "uinteger": w[5],
    }
    return np.random.Generator(bit_gen)


def save_arrays(path: str | os.PathLike[str], arrays: dict[str, np.ndarray], kind: str) -> Path:
    """Write ``arrays`` and a ``format`` tag to an ``.npz`` file atomically."""

    def write(tmp: Path) -> None:
        with tmp.open("wb") as f:
            np.savez(f, format=np.array(kind), **arrays)

    return atomic_write(path, write)


def load_arrays(
    path: str | os.PathLike[str], kind: str, required: tuple[str, ...]
) -> dict[str, np.ndarray]:
    """Read an ``.npz`` written by ``save_arrays`` with tag ``kind``; refuse anything else."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"no checkpoint at {p}")
    try:
        with np.load(p, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        raise CheckpointError(f"{p} is not a readable safeoc checkpoint ({err})") from None
    found = str(arrays.get("format", ""))
    if found != kind:
        raise CheckpointError(f"{p} is not a {kind} checkpoint (format tag {found!r})")
    missing = [name for name in required if name not in arrays]
    if missing:
        raise CheckpointError(f"{p} lacks the arrays {missing}")
    return arrays
