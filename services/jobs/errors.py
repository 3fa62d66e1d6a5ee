"""The job layer's errors: what the REST API and the CLI map to status codes and exit codes."""

from __future__ import annotations

__all__ = ["JobNotFound", "JobConflict", "JobCancelled", "JobFailed"]


class JobNotFound(LookupError):
    """Unknown job id or experiment id (HTTP 404)."""


class JobConflict(RuntimeError):
    """The request conflicts with the job's state (HTTP 409)."""


class JobCancelled(Exception):
    """Raised inside a job's thread when a cancel request is honoured."""


class JobFailed(Exception):
    """Raised inside a job's thread: the job fails with this message (field: reason)."""
