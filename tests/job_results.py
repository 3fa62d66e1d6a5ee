"""Comparing two jobs' results: what is left when what names or times a particular run is
dropped (its id, wall time, the validation experiments' ids)."""

from __future__ import annotations


def comparable(result: dict, ignore: tuple[str, ...] = ()) -> dict:
    """``result`` without ``job_id``, ``wall_s`` and the ``ignore`` keys, each controller
    without its ``validation_id``."""
    skip = ("job_id", "wall_s", "controllers", *ignore)
    return {k: v for k, v in result.items() if k not in skip} | {
        name: {k: v for k, v in c.items() if k != "validation_id"}
        for name, c in result["controllers"].items()
    }
