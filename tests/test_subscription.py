"""Event subscriptions: progress events coalesce for a reader that is behind, other events keep
their order, a full queue drops into one summary, and the job side never waits for the reader."""

from __future__ import annotations

import queue

import pytest

from services.jobs.subscription import Subscription


def _ev(seq: int, kind: str, **data) -> dict:
    return {"job_id": "j", "seq": seq, "time": 0.0, "kind": kind, "data": data}


def test_progress_coalesces_between_ordered_events():
    wakes = []
    sub = Subscription(on_ready=lambda: wakes.append(1))
    sub.put(_ev(1, "phase", phase="esc"))
    for i in range(5):
        sub.put(_ev(2 + 2 * i, "experiment", index=i))
        sub.put(_ev(3 + 2 * i, "iteration", iteration=i))
    sub.put(_ev(20, "phase", phase="validation"))
    sub.put(_ev(21, "experiment", index=5))
    got = sub.drain()
    assert [(e["kind"], e["seq"]) for e in got] == [
        ("phase", 1), ("experiment", 10), ("iteration", 11), ("phase", 20), ("experiment", 21)
    ]  # fmt: skip
    assert got[1]["data"] == {"index": 4, "coalesced": 5}
    assert got[2]["data"] == {"iteration": 4, "coalesced": 5}
    assert "coalesced" not in got[4]["data"]
    assert wakes == [1]  # woken once, when the first event arrived at an empty queue
    assert sub.empty() and sub.drain() == []


def test_a_reader_that_never_reads_costs_bounded_memory_and_gets_a_summary():
    sub = Subscription(maxlen=8)
    for i in range(1000):  # only non-coalescing events: the worst case
        sub.put(_ev(i, "state", state="running"))
    for i in range(10_000):
        sub.put(_ev(i, "experiment", index=i))
    first = sub.get(timeout=0)
    assert first == {"kind": "dropped", "data": {"events": 993}}
    rest = sub.drain()
    assert len(rest) == 8 and rest[-1]["data"]["index"] == 9_999
    with pytest.raises(queue.Empty):
        sub.get(timeout=0.01)
