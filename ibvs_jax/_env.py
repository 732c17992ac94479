"""The package's on/off environment switches (``IBVS_JAX_TRACE_CACHE``, ``IBVS_JAX_MALLOC_TRIM``):
one parser, so that every switch accepts and refuses the same values. No imports of the package."""

from __future__ import annotations

import os


def env_switch(name: str, default: bool = True) -> bool:
    """An on/off environment switch of the package: ``0/false/off/no`` or ``1/true/on/yes`` (any
    case), unset or empty = ``default``; anything else is a ``ValueError`` naming it."""
    v = os.environ.get(name, "").strip().lower()
    if v in ("0", "false", "off", "no"):
        return False
    if v in ("1", "true", "on", "yes"):
        return True
    if v == "":
        return default
    raise ValueError(f"{name} must be 0 (off) or 1 (on, the default); got {v!r}.")
