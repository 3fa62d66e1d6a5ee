"""HAL node and client as real processes over tcp/127.0.0.1 (free ports).

One fast node serves most tests; paced nodes (``--pace 1``: simulated real time) are killed,
frozen and restarted on purpose.
"""

from __future__ import annotations

import asyncio
import signal
import threading
import time

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal import keys
from hal.backends.sim import SimAxis
from hal.client import (
    AxisLost,
    AxisNotFound,
    AxisTimeout,
    ExperimentRejected,
    ExperimentTripped,
    HalClient,
)
from hal.messages import (
    ErrorReply,
    FrfRequest,
    MoveMsg,
    TrajectoryMsg,
    decode,
    encode,
)
from services.bench.hal_roundtrip import free_port, pid_lowpass, reference_request, spawn_node

MACHINE = "wb-002"
CHANNELS = ("r", "y", "e", "u", "u_ff")


class Node:
    """A node subprocess on its own port, and a client connected to it."""

    def __init__(self, machine: str, *extra: str) -> None:
        self.machine = machine
        self.extra = extra
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc = spawn_node(machine, self.port, *extra)

    def restart(self) -> None:
        self.proc = spawn_node(self.machine, self.port, *self.extra)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def node():
    n = Node(MACHINE)
    yield n
    n.proc.terminate()
    assert n.proc.wait(timeout=10) == 0  # SIGTERM closes the session cleanly, exit code 0


@pytest.fixture(scope="module")
def client(node):
    with HalClient(node.endpoint) as c:
        assert c.wait_for_axis(MACHINE, "x", timeout=30.0)
        yield c


@pytest.fixture(scope="module")
def local() -> SimAxis:
    axis = SimAxis(MACHINE)
    axis.configure()
    axis.activate()
    return axis


def _ref(local: SimAxis, eid: str, **kw):
    return reference_request(eid, local.stage.fs, local.stage.moving_mass_kg).model_copy(update=kw)


def test_experiment_round_trip_equals_in_process(client, local):
    req = _ref(local, "rt-1", repetitions=2, seed=3)
    remote = client.run_experiment(MACHINE, "x", req, timeout=10.0)
    here = local.run_experiment(req)
    assert remote.status == here.status == "ok" and remote.experiment_id == "rt-1"
    for c in CHANNELS:
        np.testing.assert_array_equal(getattr(remote, c), getattr(here, c))
    np.testing.assert_array_equal(remote.segments, here.segments)
    assert remote.meta["execution"] >= 1 and remote.meta["backend"] == "sim"


def test_frf_round_trip_equals_in_process(client, local):
    ctrl = pid_lowpass(local.stage.fs, local.stage.moving_mass_kg)
    req = FrfRequest(experiment_id="frf-1", controller=ctrl, period_samples=2000, periods=3,
                     n_lines=40, rms_n=10.0)  # fmt: skip
    remote = client.measure_frf(MACHINE, "x", req, timeout=20.0)
    here = local.measure_frf(req)
    assert remote.status == "ok"
    np.testing.assert_array_equal(remote.frequencies_hz, here.frequencies_hz)
    np.testing.assert_array_equal(remote.response, here.response)
    np.testing.assert_array_equal(remote.variance, here.variance)


def test_same_experiment_id_is_executed_once(client, local):
    before = client.info(MACHINE, "x").executions
    req = _ref(local, "dup-1")
    first = client.run_experiment(MACHINE, "x", req)
    second = client.run_experiment(MACHINE, "x", req)
    assert client.info(MACHINE, "x").executions == before + 1
    assert first.meta["execution"] == second.meta["execution"] == before + 1
    np.testing.assert_array_equal(first.y, second.y)


def test_rejections_and_trips_are_answers_and_the_node_keeps_serving(client, local):
    bad = _ref(local, "rej-1", controller=pid_lowpass(8000.0, 1.5))
    with pytest.raises(ExperimentRejected) as exc:
        client.run_experiment(MACHINE, "x", bad)
    assert exc.value.field == "controller.fs_hz"
    out = TrajectoryMsg(moves=[MoveMsg(distance_m=0.05)])
    with pytest.raises(ExperimentRejected, match="stroke"):
        client.run_experiment(MACHINE, "x", _ref(local, "rej-2", trajectory=out))
    tight = _ref(local, "trip-1")
    tight = tight.model_copy(
        update={"limits": tight.limits.model_copy(update={"max_abs_e_m": 1e-6})}
    )
    with pytest.raises(ExperimentTripped) as trip:
        client.run_experiment(MACHINE, "x", tight)
    assert trip.value.result.trip_sample is not None and "|e|" in trip.value.result.reason
    res = client.run_experiment(MACHINE, "x", tight, raise_on_trip=False)
    assert res.status == "tripped"
    # recovered to the safe state, active again, and a normal experiment runs
    assert client.info(MACHINE, "x").state == "active"
    assert client.run_experiment(MACHINE, "x", _ref(local, "after-trip")).status == "ok"


def test_unknown_axis_is_axis_not_found(client):
    t0 = time.monotonic()
    with pytest.raises(AxisNotFound):
        client.info("wb-999", "x", timeout=0.5)
    assert time.monotonic() - t0 < 1.5


def test_async_variants_do_not_block_the_loop(client, local):
    async def main():
        ticks = 0

        async def ticker():
            nonlocal ticks
            while True:
                await asyncio.sleep(0.001)
                ticks += 1

        results = await asyncio.gather(
            *(client.arun_experiment(MACHINE, "x", _ref(local, f"async-{i}")) for i in range(4))
        )
        task = asyncio.create_task(ticker())
        # a call that waits 0.5 s (for an axis that never appears): the loop keeps running
        with pytest.raises(AxisNotFound):
            await client.ainfo("wb-999", "x", timeout=0.5)
        during = ticks
        task.cancel()
        return results, during

    results, during = asyncio.run(main())
    assert [r.experiment_id for r in results] == [f"async-{i}" for i in range(4)]
    assert all(r.status == "ok" for r in results)
    assert during >= 50  # a blocking call would leave the ticker at 0


_frames = st.one_of(
    st.binary(max_size=400),
    st.builds(lambda b: b"STL1" + b, st.binary(max_size=200)),
    st.builds(
        lambda d: encode(ErrorReply(code="internal", field="x", reason="y"))[:8] + d,
        st.binary(max_size=200),
    ),
    st.builds(
        lambda text: b"STL1" + len(text.encode()).to_bytes(4, "little") + text.encode(),
        st.text(max_size=200),
    ),
)


def test_malformed_payloads_get_structured_errors(node, client, local):
    key = keys.axis_key(MACHINE, "x", "experiment")
    session = client.session
    replies: list[bytes] = []

    @settings(max_examples=1000, deadline=None, suppress_health_check=list(HealthCheck))
    @given(_frames)
    def fuzz(payload):
        got = list(session.get(key, payload=payload, timeout=5.0))
        assert len(got) == 1 and got[0].err is not None
        err = decode(got[0].err.payload.to_bytes(), ErrorReply)
        assert err.code == "bad_request" and err.field
        replies.append(err.field)

    fuzz()
    assert len(replies) >= 1000
    # a frame of the right type with a bad field names it
    frame = encode(_ref(local, "ok-id")).replace(b'"repetitions":1', b'"repetitions":0')
    (got,) = list(session.get(key, payload=frame, timeout=5.0))
    assert decode(got.err.payload.to_bytes(), ErrorReply).field == "repetitions"
    # and the node still serves experiments
    assert client.run_experiment(MACHINE, "x", _ref(local, "after-fuzz")).status == "ok"


# ------------------------------------------------------------------------- paced nodes


def _long(local: SimAxis, eid: str, dwell_s: float = 3.0):
    return _ref(
        local, eid, trajectory=TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, dwell_s=dwell_s)])
    )


def _run_in_thread(fn, *args, **kwargs) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def target():
        t = time.monotonic()
        try:
            out["result"] = fn(*args, **kwargs)
        except Exception as exc:
            out["error"] = exc
        out["t"] = time.monotonic() - t

    th = threading.Thread(target=target, daemon=True)
    th.start()
    return th, out


def test_kill_mid_experiment_raises_axis_lost_then_restart_is_found(local):
    n = Node("wb-004", "--pace", "1.0")
    try:
        with HalClient(n.endpoint) as c:
            assert c.wait_for_axis("wb-004", "x", timeout=30.0)
            events: list[tuple[str, bool]] = []
            c.add_listener(lambda m, a, alive: events.append((m, alive)))
            th, out = _run_in_thread(
                c.run_experiment, "wb-004", "x", _long(local, "k1"), timeout=20
            )
            time.sleep(0.5)
            n.proc.kill()
            t_kill = time.monotonic()
            th.join(5.0)
            assert isinstance(out.get("error"), AxisLost)
            assert time.monotonic() - t_kill < 3.0
            assert ("wb-004", False) in events and ("wb-004", "x") not in c.axes()

            n.restart()
            assert c.wait_for_axis("wb-004", "x", timeout=30.0)
            assert ("wb-004", True) in events
            # the same experiment id again: the new node runs it (the old one never finished)
            th, out = _run_in_thread(c.run_experiment, "wb-004", "x", _long(local, "k1", 0.3))
            th.join(10.0)
            assert out["result"].status == "ok"
    finally:
        n.kill()


def test_frozen_node_is_seen_through_the_lease_and_abort_and_dedupe_work(local):
    n = Node("wb-005", "--pace", "1.0")
    try:
        with HalClient(n.endpoint) as c:
            assert c.wait_for_axis("wb-005", "x", timeout=30.0)
            # a retry of a running experiment attaches to it: one execution, two answers
            req = _long(local, "d1", dwell_s=0.6)
            th1, out1 = _run_in_thread(c.run_experiment, "wb-005", "x", req)
            time.sleep(0.2)
            th2, out2 = _run_in_thread(c.run_experiment, "wb-005", "x", req)
            th1.join(5.0)
            th2.join(5.0)
            assert out1["result"].meta["execution"] == out2["result"].meta["execution"] == 1
            assert c.info("wb-005", "x").executions == 1

            # abort through the abort key ends a running experiment early
            th, out = _run_in_thread(c.run_experiment, "wb-005", "x", _long(local, "a1"))
            time.sleep(0.3)
            assert c.abort("wb-005", "x", "a1")
            th.join(3.0)
            assert isinstance(out["error"], ExperimentTripped) and out["t"] < 1.5

            # a query timeout is a typed error; the client aborts the experiment it gave up on
            with pytest.raises(AxisTimeout):
                c.run_experiment("wb-005", "x", _long(local, "t1"), timeout=0.3, retries=0)
            assert c.info("wb-005", "x").meta["queued"] == 0

            # frozen (SIGSTOP): no DELETE is sent; the lease expiry gives AxisLost
            th, out = _run_in_thread(
                c.run_experiment, "wb-005", "x", _long(local, "s1"), timeout=20
            )
            time.sleep(0.3)
            n.proc.send_signal(signal.SIGSTOP)
            t_stop = time.monotonic()
            th.join(5.0)
            assert isinstance(out.get("error"), AxisLost)
            assert time.monotonic() - t_stop < 2.5
            n.kill()  # before the client closes: closing towards a frozen peer waits
    finally:
        n.kill()


def test_driver_backend_node_serves_the_same_results(local):
    port = free_port()
    proc = spawn_node(MACHINE, port, backend="sim-driver")
    try:
        with HalClient(f"tcp/127.0.0.1:{port}") as c:
            assert c.wait_for_axis(MACHINE, "x", timeout=30.0)
            assert c.info(MACHINE, "x").backend == "driver"
            req = _ref(local, "drv-1", seed=9)
            remote, here = c.run_experiment(MACHINE, "x", req), local.run_experiment(req)
            for ch in CHANNELS:
                np.testing.assert_array_equal(getattr(remote, ch), getattr(here, ch))
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0


def test_zero_replies_without_a_node_is_not_a_hang():
    port = free_port()
    with HalClient(f"tcp/127.0.0.1:{port}") as c:
        t0 = time.monotonic()
        with pytest.raises(AxisNotFound):
            c.run_experiment(MACHINE, "x", reference_request("z", 1e4, 1.5), timeout=0.5)
        assert time.monotonic() - t0 < 1.5


def test_watchdog_trips_a_backend_that_overruns_and_the_axis_recovers(local):
    from hal.node import AxisNode
    from hal.zenoh_config import session_config

    with zenoh.open(session_config()) as session:
        # pace 5: the backend holds a 0.3 s experiment for 1.5 s, past 0.5 s + 0.2 s margin
        node = AxisNode(SimAxis(MACHINE, pace=5.0), MACHINE, "x", session, watchdog_margin_s=0.2)
        node.start()
        try:
            req = _long(local, "wd-1", dwell_s=0.28)
            req = req.model_copy(
                update={"limits": req.limits.model_copy(update={"max_duration_s": 0.5})}
            )
            t0 = time.monotonic()
            res = node.execute("experiment", req)
            assert time.monotonic() - t0 < 1.2
            assert res.status == "tripped" and res.reason.startswith("watchdog")
            assert node.axis.state.value == "active"
        finally:
            node.stop()
            session.close()
