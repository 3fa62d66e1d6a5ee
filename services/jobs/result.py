"""Reading a job's result (the dict :class:`services.jobs.runner.JobRun` returns and the store
keeps): which of its controllers the tuner designed."""

from __future__ import annotations

from typing import Any

__all__ = ["tuned_name"]


def tuned_name(result: dict[str, Any] | None) -> str | None:
    """The tuned controller's name: the result's ``tuned``, or in a result from before that
    field the first controller listed (the runner lists the tuned one first); None without
    controllers."""
    controllers = (result or {}).get("controllers") or {}
    return (result or {}).get("tuned") or next(iter(controllers), None)
