"""The command line's checks of its flags: a bad value is a ``ValueError`` whose message names the flag
(``jaxmpc._cli`` prints it as one line and exits with status 2, before any work)."""

from __future__ import annotations

import math

__all__ = ["choices", "flag_int", "flag_number"]


def flag_number(flag: str, value: float, low: float, high: float) -> float:
    """A finite number in [low, high], or a ``ValueError`` naming the flag."""
    if not math.isfinite(value):
        raise ValueError(f"{flag} must be a finite number, got {value}")
    if not low <= value <= high:
        raise ValueError(f"{flag} must be in [{low:g}, {high:g}], got {value:g}")
    return value


def flag_int(flag: str, value: int | None, low: int, high: int) -> int | None:
    if value is not None and not low <= value <= high:
        raise ValueError(f"{flag} must be an integer in [{low}, {high}], got {value}")
    return value


def choices(allowed) -> str:
    """The ``metavar`` of a flag with a fixed set of values.  The value itself is checked in the command
    (``_validation.check_choice``): argparse's ``choices`` would print the usage line beside the error."""
    return "{" + ",".join(allowed) + "}"
