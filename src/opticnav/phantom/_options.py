"""Validation helpers of the phantom's option dataclasses (ValueError naming the field)."""

from __future__ import annotations

import math


def _finite(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def number(owner: str, name: str, value, lo: float, hi: float) -> float:
    """``value`` as a float in [lo, hi], else ValueError ``owner.name: ...``."""
    if not _finite(value) or not lo <= value <= hi:
        raise ValueError(f"{owner}.{name}: a number in [{lo}, {hi}], got {value!r}")
    return float(value)


def integer(owner: str, name: str, value, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi] (no bool), else ValueError."""
    if isinstance(value, bool) or not _finite(value) or int(value) != value \
            or not lo <= value <= hi:
        raise ValueError(f"{owner}.{name}: an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def pair(owner: str, name: str, value, lo: float, hi: float, *, ordered: bool = True
         ) -> tuple[float, float]:
    """``value`` as (a, b) floats in [lo, hi] (a <= b when ``ordered``), else ValueError."""
    try:
        p = tuple(value)
    except TypeError:
        p = ()
    if len(p) != 2 or not all(_finite(x) and lo <= x <= hi for x in p) or \
            (ordered and p[0] > p[1]):
        what = "(min, max) with min <= max" if ordered else "(a, b)"
        raise ValueError(f"{owner}.{name}: {what}, each in [{lo}, {hi}], got {value!r}")
    return float(p[0]), float(p[1])
