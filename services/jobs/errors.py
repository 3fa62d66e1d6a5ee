"""The job layer's errors: what the REST API and the CLI map to status codes and exit codes."""

from __future__ import annotations

__all__ = [
    "JobNotFound", "JobConflict", "AxisBusy", "AxisUnavailable", "QueueFull", "JobCancelled",
    "JobFailed",
]  # fmt: skip


class JobNotFound(LookupError):
    """Unknown job id or experiment id (HTTP 404)."""


class JobConflict(RuntimeError):
    """The request conflicts with the job's state (HTTP 409)."""


class JobCancelled(Exception):
    """Raised inside a job's thread when a cancel request is honoured."""


class JobFailed(Exception):
    """Raised inside a job's thread: the job fails with this message (field: reason)."""


class AxisBusy(JobConflict):
    """Another owner holds the axis lease: ``axis M/A is busy: job <id> since <time>`` (HTTP
    409, ``settle run`` exit code 3)."""


class AxisUnavailable(RuntimeError):
    """No node serves the axis at the endpoint (HTTP 404 / ``settle run`` exit code 2)."""


class QueueFull(RuntimeError):
    """The manager already runs its maximum number of live jobs (HTTP 429)."""
