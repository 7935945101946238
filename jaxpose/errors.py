"""Errors raised on bad input, and checks of settings that raise them. Each message names the
file, entry, array or setting at fault."""

import math


class JaxposeInputError(ValueError):
    """Input that jaxpose cannot use: a malformed file, entry, array or setting."""


def check_count(name: str, value, minimum: int) -> None:
    """An integer setting (not a bool, which Python counts as one) of at least ``minimum``."""
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= minimum):
        raise JaxposeInputError(f"{name} must be an integer >= {minimum}, got {value!r}")


def check_number(name: str, value, low: float, low_ok: bool = False) -> None:
    """A finite number above ``low`` (or equal to it, with ``low_ok``)."""
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            and (value >= low if low_ok else value > low)):
        raise JaxposeInputError(f"{name} must be a finite number {'>=' if low_ok else '>'} {low}, got {value!r}")
