"""Checks of configuration values, shared by every config: one line naming the field and the
value, raised as ``ValueError`` (the command line prints it and exits 2)."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np


def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_number(
    name: str, value: Any, low: float, high: float = math.inf, open_low: bool = False
) -> None:
    """``value`` is a finite number in [low, high] (or (low, high] with ``open_low``); an
    infinite ``high`` is no upper bound."""
    below = value <= low if open_low and is_number(value) else is_number(value) and value < low
    if not is_number(value) or not math.isfinite(value) or below or value > high:
        if math.isinf(high):
            bound = f"{'>' if open_low else '>='} {low:g}"
            raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")
        bracket = "(" if open_low else "["
        raise ValueError(
            f"{name} must be a finite number in {bracket}{low:g}, {high:g}], got {value!r}"
        )


def note_risk_seeking(psi: float, echo: Callable[[str], None] | None) -> None:
    """Tell ``echo`` when a new run's psi is negative: the objective Q - psi sigma then rewards
    variance (a risk-seeking agent)."""
    if psi < 0 and echo is not None:
        echo(
            f"note: psi = {psi:g} < 0 rewards the variance of return (a risk-seeking agent); "
            "psi > 0 penalises it, psi = 0 is the risk-neutral option-critic"
        )


def check_int(name: str, value: Any, low: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def check_bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")


def free_memory_bytes() -> int | None:
    """Memory available to this process now (Linux), or None where it cannot be told."""
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(what: str, needed_bytes: float) -> None:
    """Refuse (one line, with the estimate) to allocate more than the free memory."""
    free = free_memory_bytes()
    if free is not None and needed_bytes > free:
        raise ValueError(
            f"{what} needs about {needed_bytes / 2**30:,.1f} GiB, more than the "
            f"{free / 2**30:,.1f} GiB of free memory"
        )


class Diverged(RuntimeError):
    """Training produced a NaN or an infinite value; the run keeps its last good checkpoint
    (the command line prints the message and exits 1)."""


def first_non_finite(arrays: dict[str, Any]) -> str | None:
    """The name of the first array (NumPy or PyTorch) holding a NaN or an infinity, or None."""
    for name, value in arrays.items():
        if not bool(np.isfinite(np.asarray(value)).all()):
            return name
    return None
