"""Zenoh key expressions of the HAL (DESIGN.md §3.1), versioned under ``settle/v1``."""

from __future__ import annotations

import re
from typing import Literal

PREFIX = "settle/v1"
Leaf = Literal["info", "experiment", "frf", "abort", "lease", "alive"]
LEAVES: tuple[Leaf, ...] = ("info", "experiment", "frf", "abort", "lease", "alive")
ALIVE_ALL = f"{PREFIX}/axis/*/*/alive"
_NAME_RE = re.compile(r"^[A-Za-z0-9_\-.]{1,64}$")
_ALIVE_RE = re.compile(rf"^{re.escape(PREFIX)}/axis/([^/]+)/([^/]+)/alive$")


def check_name(field: str, value: str) -> str:
    """Machine ids and axis names become key chunks: no ``/``, ``*``, ``$``, ``?``, ``#``."""
    if not isinstance(value, str) or not _NAME_RE.match(value):
        raise ValueError(f"{field}: {value!r} must match {_NAME_RE.pattern}")
    return value


def axis_key(machine: str, axis: str, leaf: Leaf) -> str:
    """``settle/v1/axis/<machine>/<axis>/<leaf>``."""
    if leaf not in LEAVES:
        raise ValueError(f"leaf: {leaf!r} is not one of {LEAVES}")
    return f"{PREFIX}/axis/{check_name('machine', machine)}/{check_name('axis', axis)}/{leaf}"


def parse_alive(key: str) -> tuple[str, str] | None:
    """``(machine, axis)`` of a liveliness key, or None if it is not one."""
    m = _ALIVE_RE.match(str(key))
    return (m.group(1), m.group(2)) if m else None
