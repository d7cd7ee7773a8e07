"""Constructor checks that say which parameter is wrong, what it must be, and what it got."""

from __future__ import annotations

from collections.abc import Collection
from numbers import Integral, Real

__all__ = ["check_choice", "check_integer", "check_real"]


def check_integer(owner: str, name: str, value: object, minimum: int) -> int:
    """``value`` as an int; TypeError unless an integer (bools are not), ValueError below ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise TypeError(f"{owner}: {name} must be an integer, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise ValueError(f"{owner}: {name} must be >= {minimum}, got {value}")
    return int(value)


def check_real(owner: str, name: str, value: object, minimum: float | None = None,
               maximum: float | None = None, positive: bool = False) -> float:
    """``value`` as a float; TypeError unless a number, ValueError outside the range or NaN."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{owner}: {name} must be a number, got {value!r} ({type(value).__name__})")
    number = float(value)
    if number != number:
        raise ValueError(f"{owner}: {name} must be a number, got NaN")
    if positive and number <= 0:
        raise ValueError(f"{owner}: {name} must be > 0, got {value}")
    if minimum is not None and number < minimum:
        raise ValueError(f"{owner}: {name} must be >= {minimum}, got {value}")
    if maximum is not None and number > maximum:
        raise ValueError(f"{owner}: {name} must be <= {maximum}, got {value}")
    return number


def check_choice(owner: str, name: str, value: object, choices: Collection[str]) -> str:
    """``value`` when it is one of ``choices``; ValueError naming them otherwise."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{owner}: {name} must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value
