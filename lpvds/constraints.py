"""Ranges of the numeric settings, declared beside them and checked where they are defined.

A settings dataclass lists ``CONSTRAINTS = {"xi": Interval(0, None, "neither", "the decay rate ξ [1/s]")}``
(the way scikit-learn's ``_parameter_constraints`` do) and calls :func:`check_settings` in
``__post_init__``: a value outside its range, NaN, ±inf or of the wrong type raises
:class:`lpvds.errors.SettingsError` (a ValueError) naming the setting, its range and what was given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral, Real

from lpvds.errors import SettingsError


@dataclass(frozen=True)
class Interval:
    """low..high (None: unbounded), ``closed`` "both", "left", "right" or "neither"; ``integer``: an int;
    ``optional``: None is allowed too; ``what``: the setting's meaning and unit, for the message."""

    low: float | None
    high: float | None
    closed: str = "both"
    what: str = ""
    integer: bool = False
    optional: bool = False

    def holds(self, v) -> bool:
        """Whether ``v`` is a finite number (an int if ``integer``) in the interval (or None, if optional)."""
        if v is None:
            return self.optional
        if isinstance(v, bool) or not isinstance(v, Integral if self.integer else Real):
            return False
        v = float(v)
        if not math.isfinite(v):
            return False
        low_ok = self.low is None or (v >= self.low if self.closed in ("both", "left") else v > self.low)
        high_ok = self.high is None or (v <= self.high if self.closed in ("both", "right") else v < self.high)
        return low_ok and high_ok

    def describe(self) -> str:
        """E.g. "a number > 0", "an integer in [2, 64]"."""
        kind = "an integer" if self.integer else "a finite number"
        left = "[" if self.closed in ("both", "left") else "("
        right = "]" if self.closed in ("both", "right") else ")"
        if self.high is None:
            rng = f"{'≥' if left == '[' else '>'} {self.low:g}" if self.low is not None else ""
        elif self.low is None:
            rng = f"{'≤' if right == ']' else '<'} {self.high:g}"
        else:
            rng = f"in {left}{self.low:g}, {self.high:g}{right}"
        return f"{kind} {rng}".strip() + (" or None" if self.optional else "")


def check_settings(settings, constraints: dict[str, Interval]) -> None:
    """Raise SettingsError for the first attribute of ``settings`` outside its Interval."""
    for name, rule in constraints.items():
        v = getattr(settings, name)
        if not rule.holds(v):
            what = f" ({rule.what})" if rule.what else ""
            raise SettingsError(f"{name}{what} must be {rule.describe()}, got {v!r}", name, v,
                                f"{rule.what or name} must be {rule.describe()}")
