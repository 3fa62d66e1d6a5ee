"""Waiting on real processes in tests: poll a condition, read a node's execution counter."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from services.embedded import EmbeddedAxis


def until(pred, timeout_s: float, what: str, poll_s: float = 0.05) -> Any:
    """``pred()``'s first truthy value, polling every ``poll_s`` s; AssertionError after
    ``timeout_s`` s naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        out = pred()
        if out:
            return out
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def executions(node: EmbeddedAxis) -> int:
    """Requests that reached the node's backend (AxisInfo.executions)."""
    return node.client.info(node.machine, node.axis).executions


def descendants(pid: int) -> set[int]:
    """Every live descendant of ``pid`` now (from /proc)."""
    kids: dict[int, set[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            kids.setdefault(int(fields[1]), set()).add(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for k in kids.get(todo.pop(), ()):
            out.add(k)
            todo.append(k)
    return out


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False
