"""The job store contract, the same on SQLite and on a real PostgreSQL server: records, the
compare-and-set claims several instances rely on, the fleet-wide concurrency bound under
concurrent claimers, and orphans by heartbeat."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from services.bench.postgres_server import PostgresServer, postgres_process
from services.jobs.postgres_store import PostgresJobStore
from services.jobs.store import JobStore, SqlJobStore, open_store


@pytest.fixture(scope="module")
def pg() -> Iterator[PostgresServer]:
    with postgres_process() as server:
        yield server


@pytest.fixture
def pg_url(pg: PostgresServer) -> str:
    return pg.url


def _drop(url: str) -> None:
    import psycopg

    with psycopg.connect(url, autocommit=True) as c:
        c.execute("DROP TABLE IF EXISTS jobs, fleets, instances")


@pytest.fixture(params=["sqlite", "postgres"])
def stores(request, tmp_path, pg_url) -> Iterator[tuple[SqlJobStore, SqlJobStore]]:
    """Two stores on one database (two instances)."""
    if request.param == "sqlite":
        path = tmp_path / "jobs.sqlite"
        a, b = JobStore(path), JobStore(path)
    else:
        _drop(pg_url)
        a, b = open_store(pg_url), open_store(pg_url)
        assert isinstance(a, PostgresJobStore)
    yield a, b
    a.close()
    b.close()


def test_records_and_claims(stores) -> None:
    a, b = stores
    a.add("j1", {"axis": {"machine": "wb-001"}}, "runs/j1/job.mcap", owner="A")
    rec = b.get("j1")
    assert (rec.state, rec.owner, rec.spec["axis"]["machine"]) == ("queued", "A", "wb-001")
    with pytest.raises(ValueError, match="exists"):
        b.add("j1", {}, "x")
    a.update("j1", state="running", progress={"experiments": 3, "j": float("nan")})
    assert b.get("j1").progress == {"experiments": 3, "j": None}
    with pytest.raises(KeyError):
        a.update("nope", state="done")
    # compare and set: the first claimer wins, a stale expectation loses
    assert b.claim("j1", "B", expect_owner="A", expect_state="running")
    assert not a.claim("j1", "A", expect_owner="A", expect_state="running")
    assert a.get("j1").owner == "B"


def test_orphans_follow_heartbeats(stores) -> None:
    a, b = stores
    a.heartbeat("A")
    b.heartbeat("B")
    a.add("ja", {}, "x", owner="A", state="running")
    b.add("jb", {}, "x", owner="B", state="running")
    a.add("jz", {}, "x", owner="", state="queued")
    a.add("jf", {}, "x", owner="A", state="interrupted", fleet="f1")
    a.add("jd", {}, "x", owner="Z", state="done")
    assert [r.id for r in b.orphans(stale_s=60)] == ["jz"]  # both alive: only the unowned
    time.sleep(0.3)
    b.heartbeat("B")  # A stopped beating
    assert [r.id for r in b.orphans(stale_s=0.2)] == ["ja", "jf", "jz"]
    assert b.instances(0.2) == ["B"]


def test_claim_pending_bound_holds_across_instances(stores) -> None:
    a, b = stores
    a.add_fleet("f1", {"max_concurrent": 3})
    for i in range(8):
        a.add(f"f1-m{i}", {}, "x", state="pending", fleet="f1")
    got: list[str | None] = []
    lock = threading.Lock()

    def claimer(store: SqlJobStore, who: str) -> None:
        for _ in range(5):
            j = store.claim_pending("f1", who, max_live=3)
            with lock:
                got.append(j)

    ts = [threading.Thread(target=claimer, args=(s, n)) for s, n in ((a, "A"), (b, "B"))]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    taken = [j for j in got if j is not None]
    assert len(taken) == 3 and len(set(taken)) == 3  # never more than the bound, none twice
    a.update(taken[0], state="done")
    assert b.claim_pending("f1", "B", max_live=3) is not None  # room again
    assert [r.state for r in a.fleet_jobs("f1")].count("pending") == 4


def test_sqlite_marks_live_jobs_at_open_postgres_does_not(tmp_path, pg_url) -> None:
    path = tmp_path / "s.sqlite"
    s = JobStore(path)
    s.add("j", {}, "x", state="running", owner="A")
    s.close()
    again = JobStore(path)
    assert again.interrupted_at_open == ["j"] and again.get("j").state == "interrupted"
    again.close()
    _drop(pg_url)
    p = open_store(pg_url)
    p.add("j", {}, "x", state="running", owner="A")
    q = open_store(pg_url)  # a second instance starting: A's job stays A's
    assert q.interrupted_at_open == [] and q.get("j").state == "running"
    p.close()
    q.close()


def test_unreachable_postgres_is_one_line() -> None:
    from services.embedded import free_port

    with pytest.raises(ValueError, match=r"^store: cannot connect to postgresql://"):
        open_store(f"postgresql://postgres@127.0.0.1:{free_port()}/postgres")


def test_postgres_store_waits_out_a_database_restart(pg) -> None:
    """The server restarts (sessions terminated) while the store is open: a statement issued
    while it is down completes once it is back, on a new connection; one that finds it down for
    longer than ``reconnect_s`` raises (the caller's next call tries again)."""
    import psycopg

    _drop(pg.url)
    a = PostgresJobStore(pg.url)
    brief = PostgresJobStore(pg.url, reconnect_s=0.5)
    a.add("j1", {}, "x", owner="A")
    pg.stop()
    done: list[str] = []
    t = threading.Thread(target=lambda: (a.update("j1", state="running"), done.append("ok")))
    t.start()
    with pytest.raises(psycopg.OperationalError):
        brief.get("j1")
    time.sleep(1.0)
    assert t.is_alive() and not done  # still waiting for the database
    pg.start()
    t.join(30)
    assert done == ["ok"] and a.reconnects == 1
    assert a.get("j1").state == "running"
    assert brief.get("j1").state == "running"  # and the other one is back too
    a.close()
    brief.close()
