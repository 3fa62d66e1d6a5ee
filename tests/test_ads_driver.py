"""The ADS driver against the emulated TwinCAT target, as real processes.

``settle target`` (an ADS server on a free port) <- ADS -> ``python -m hal.node ads`` <- Zenoh ->
HalClient / JobManager. Traces are compared with the ``sim`` backend in this process (same seed):
equal bit for bit, every contract signal being an LREAL (float64). Fault tests: a refused
controller, a trip, a dropped connection, a stalled and a killed target.
"""

from __future__ import annotations

import ctypes
import threading
import time
from pathlib import Path

import numpy as np
import pyads
import pytest

from hal.backends import ads_contract as ct
from hal.backends.ads import FALLBACK_POLL_S, AdsDriver, AdsTarget
from hal.backends.driver import DriverAxis
from hal.backends.sim import SimAxis
from hal.client import ExperimentRejected, HalClient, HalError
from hal.messages import FrfRequest
from optimizer.experiment_client import AxisClient
from optimizer.studies.headline import HeadlineConfig, measure_plant
from services.bench.ads import TargetProcess
from services.bench.hal_roundtrip import free_port, pid_lowpass, reference_request, spawn_node
from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.manager import JobManager
from services.mcap_log import read_log
from tests.job_results import comparable
from tests.process_helpers import until

REPO = Path(__file__).resolve().parents[1]
MACHINE = "wb-004"
CHANNELS = ("r", "y", "e", "u", "u_ff")
# a box around the feasible PID set of the wb stages (as tests/test_jobs_runner.py): no box estimate
LOWER = [5.7e3, 1e3, 34.7, 100.0]
UPPER = [2.0e6, 3.3e8, 2866.0, 4500.0]


class AdsNode:
    """A HAL node with the ADS backend on ``target`` and a client to it."""

    def __init__(self, target: TargetProcess, *extra: str) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc = spawn_node(MACHINE, self.port, "--target", f"127.0.0.1:{target.port}",
                               *extra, backend="ads")  # fmt: skip
        self.client = HalClient(self.endpoint)
        if not self.client.wait_for_axis(MACHINE, "x", timeout=30.0):
            self.stop()
            raise RuntimeError("the ads node did not come up")

    def stop(self) -> None:
        self.client.close()
        self.proc.terminate()
        assert self.proc.wait(timeout=10) == 0


@pytest.fixture(scope="module")
def local() -> SimAxis:
    axis = SimAxis(MACHINE)
    axis.configure()
    axis.activate()
    return axis


@pytest.fixture(scope="module")
def rig():
    """A real-time target and its node, shared by all tests; faults are set over ADS."""
    target = TargetProcess(MACHINE, pace=1.0)
    node = AdsNode(target)  # ADS timeout 1 s
    yield target, node
    node.stop()
    target.stop()


def set_faults(target: TargetProcess, **switches: int) -> None:
    """Write ``GVL_Settle.stFault`` of the emulated target over ADS (all others 0 / -1)."""
    rec = np.zeros((), ct.FAULTS.row_dtype)
    rec["nTripAtSample"] = -1
    for k, v in switches.items():
        rec[k] = v
    raw = rec.tobytes()
    typ = ctypes.c_ubyte * len(raw)
    with pyads.Connection("5.1.2.3.1.1", ct.ADS_PORT, f"127.0.0.1:{target.port}") as conn:
        conn.write_by_name(ct.FAULTS.path, typ.from_buffer_copy(raw), typ)


def _ref(local: SimAxis, eid: str, **kw):
    return reference_request(eid, local.stage.fs, local.stage.moving_mass_kg).model_copy(update=kw)


def test_readme_contract_table_is_the_contract_module():
    readme = (REPO / "README.md").read_text()
    table = readme.split("<!-- ads-contract:begin -->\n", 1)[1].split("<!-- ads-contract:end -->")[
        0
    ]
    assert table == ct.markdown()


def test_experiment_over_ads_equals_the_sim_backend(rig, local):
    _, node = rig
    info = node.client.info(MACHINE, "x")
    assert info.fs_hz == local.stage.fs and info.serial == MACHINE
    assert info.hard_limits.stroke_m == local.info().hard_limits.stroke_m
    for eid, kw in (("eq-1", {"repetitions": 2, "seed": 3}), ("eq-2", {"seed": 11})):
        req = _ref(local, eid, **kw)
        remote = node.client.run_experiment(MACHINE, "x", req, timeout=20.0)
        here = local.run_experiment(req)
        assert remote.status == here.status == "ok"
        for c in CHANNELS:
            np.testing.assert_array_equal(getattr(remote, c), getattr(here, c))
        np.testing.assert_array_equal(remote.segments, here.segments)
        assert remote.meta["backend"] == "driver"


def test_frf_over_ads_equals_the_sim_backend(rig, local):
    _, node = rig
    ctrl = pid_lowpass(local.stage.fs, local.stage.moving_mass_kg)
    req = FrfRequest(experiment_id="frf-ads", controller=ctrl, period_samples=2000, periods=3,
                     n_lines=40, rms_n=10.0)  # fmt: skip
    remote = node.client.measure_frf(MACHINE, "x", req, timeout=30.0)
    here = local.measure_frf(req)
    assert remote.status == "ok"
    np.testing.assert_array_equal(remote.response, here.response)


def test_driver_refuses_a_target_of_another_contract_version(rig):
    target, _ = rig
    drv = AdsDriver(AdsTarget(tcp_port=target.port, ams_net_id="5.1.2.3.1.1"))
    drv.connect()
    ident = drv.identity()
    assert ident.fs_hz == 1e4 and ident.nonlinear_supported == ("none", "higs", "reset")
    drv.close()
    old = ct.VERSION
    try:
        ct.VERSION = old + 1
        with pytest.raises(
            RuntimeError, match=rf"nContractVersion.*contract {old}, this driver {old + 1}"
        ):
            AdsDriver(AdsTarget(tcp_port=target.port, ams_net_id="5.1.2.3.1.1")).connect()
    finally:
        ct.VERSION = old


def test_rejected_controller_is_a_rejected_result(rig, local):
    target, node = rig
    set_faults(target, nRejectController=1)
    try:
        with pytest.raises(ExperimentRejected) as err:
            node.client.run_experiment(MACHINE, "x", _ref(local, "rej-1"), timeout=20.0)
    finally:
        set_faults(target)
    assert err.value.field == "controller" and "nRejectController" in err.value.reason
    assert node.client.info(MACHINE, "x").state == "active"


def test_trip_at_the_target_is_a_tripped_result_up_to_the_trip(rig, local):
    target, node = rig
    set_faults(target, nTripAtSample=300)
    try:
        req = _ref(local, "trip-1", seed=2)
        res = node.client.run_experiment(MACHINE, "x", req, timeout=20.0, raise_on_trip=False)
    finally:
        set_faults(target)
    here = local.run_experiment(req)
    assert res.status == "tripped" and res.trip_sample == 300 and res.e.size == 301
    assert "trip at sample 300" in res.reason
    np.testing.assert_array_equal(res.e, here.e[:301])


def _run_in_thread(client: HalClient, req) -> dict:
    out: dict = {}

    def go():
        try:
            out["result"] = client.run_experiment(MACHINE, "x", req, timeout=20.0)
        except HalError as exc:
            out["error"] = exc

    t = threading.Thread(target=go)
    t.start()
    out["thread"] = t
    return out


def test_the_driver_waits_on_status_notifications_not_polls(rig, local):
    """The emulated target pushes stStatus as ADS device notifications: a 1 s run at real
    time ends on a notification, with the fallback status reads (one per 0.1 s without a
    notification) the only polls, and equals the sim."""
    target, _ = rig
    drv = AdsDriver(AdsTarget(tcp_port=target.port, ams_net_id="5.1.2.3.1.1"))
    axis = DriverAxis(drv, MACHINE)
    axis.configure()
    axis.activate()
    reads = []
    status = drv.status
    drv.status = lambda: reads.append(1) or status()
    try:
        before = drv.notifications
        req = _ref(local, "note-1", repetitions=19, seed=4)  # 19 x 52 ms at real time
        t0 = time.monotonic()
        res = axis.run_experiment(req)
        took = time.monotonic() - t0
    finally:
        axis.shutdown()  # closes the driver's connection: its route is this process's too
    assert res.status == "ok"
    np.testing.assert_array_equal(res.e, local.run_experiment(req).e)
    assert drv.notifications - before >= 2  # RUNNING, DONE
    # the notification's ctypes thunk outlives its deletion (a dispatch in flight at close)
    assert drv._thunks and all(callable(f) for f in drv._thunks)
    # polling at 0.5 ms (no notifications) would read ~2000 times in that second
    assert len(reads) <= took / FALLBACK_POLL_S + 1, (len(reads), took)


def test_the_run_answer_counts_as_a_status_read_for_the_fallback(rig, local):
    """The RUN answer carries stStatus: the fallback read (no notification for
    FALLBACK_POLL_S) counts from it, not from the last notification, which after an idle
    spell (a tuner thinking between experiments) is older than that: a wait that began at
    once with a read would cost a round trip and a notification per experiment. Here the
    driver hears no notification at all, so its reads show when the fallback fires."""
    target, _ = rig
    drv = AdsDriver(AdsTarget(tcp_port=target.port, ams_net_id="5.1.2.3.1.1"))
    drv._on_status = lambda *_: None  # subscribed, but every notification is lost
    axis = DriverAxis(drv, MACHINE)
    axis.configure()
    axis.activate()
    reads, sent = [], []
    status, transact = drv.status, drv.transact
    drv.status = lambda: reads.append(time.monotonic()) or status()
    drv.transact = lambda *a: sent.append(time.monotonic()) or transact(*a)
    try:
        time.sleep(2 * FALLBACK_POLL_S)
        req = _ref(local, "idle-1", seed=7)  # 52 ms at real time
        res = axis.run_experiment(req)
    finally:
        axis.shutdown()
    assert res.status == "ok"  # sent[0]: the RUN (the capture is a plain read)
    np.testing.assert_array_equal(res.e, local.run_experiment(req).e)
    assert reads and reads[0] - sent[0] >= FALLBACK_POLL_S, (reads[0] - sent[0], len(reads))


def test_a_target_without_notifications_is_polled(rig, local):
    """A target that refuses AddDeviceNotification: the driver polls stStatus (fallback)."""
    target, _ = rig
    drv = AdsDriver(AdsTarget(tcp_port=target.port, ams_net_id="5.1.2.3.1.1"))
    refuse = pyads.Connection.add_device_notification

    def refused(*_a, **_k):
        raise pyads.ADSError(err_code=0x701)

    pyads.Connection.add_device_notification = refused
    try:
        axis = DriverAxis(drv, MACHINE)
        axis.configure()
        axis.activate()
    finally:
        pyads.Connection.add_device_notification = refuse
    try:
        assert drv._notes is None
        req = _ref(local, "poll-1", seed=6)
        res = axis.run_experiment(req)
    finally:
        axis.shutdown()
    assert res.status == "ok" and drv.notifications == 0
    np.testing.assert_array_equal(res.e, local.run_experiment(req).e)


@pytest.mark.parametrize("fault", ["drop", "stall"])
def test_transport_fault_mid_experiment_fails_it_then_the_axis_recovers(rig, local, fault):
    """A 1 s experiment at real time; the fault hits at START. The target is still there
    (dropped connection; a stall shorter than the reconnect): the answer is an error naming
    the ADS symbol (never ok); the next experiment runs and equals the sim."""
    target, node = rig
    if fault == "drop":
        set_faults(target, nDropAfterStart=1)
    else:
        set_faults(target, nStallMs=2500)
    run = _run_in_thread(node.client, _ref(local, f"{fault}-1", repetitions=19))  # 19 x 52 ms
    t0 = time.monotonic()
    run["thread"].join(15)
    assert "result" not in run, run.get("result")
    err = run["error"]
    assert err.result is not None and err.result.status == "error"
    assert "ADS GVL_Settle." in err.result.reason
    assert time.monotonic() - t0 < 5.0
    if fault == "stall":
        time.sleep(1.5)
    req = _ref(local, f"{fault}-2", seed=5)
    res = node.client.run_experiment(MACHINE, "x", req, timeout=20.0)
    np.testing.assert_array_equal(res.e, local.run_experiment(req).e)


def _job_spec(n: int, frf_file: str) -> dict:
    return {
        "axis": {"machine": MACHINE, "endpoint": "embedded"},  # the connector's endpoint wins
        "controller": {"search": "pid", "lower": LOWER, "upper": UPPER},
        "task": {"dwell_s": 0.015, "validation_dwell_s": 0.03},
        "baselines": ["ls"],
        "budget": {"max_experiments": n, "max_experiments_per_tau": n},
        "frf": {"file": frf_file},
    }


@pytest.fixture(scope="module")
def frf_file(local, tmp_path_factory) -> str:
    """The plant FRF measured on the sim backend in this process, for the jobs."""
    plant = measure_plant(AxisClient(local), HeadlineConfig(), "frf")
    path = tmp_path_factory.mktemp("frf") / "frf.npz"
    np.savez(path, frequencies_hz=plant.frequencies_hz, response=plant.response)
    return str(path)


@pytest.fixture(scope="module")
def sim_job(frf_file, tmp_path_factory):
    """The short job (FRF from a file, 4 tuning experiments + validation) over a sim node:
    its comparable result and logged experiments."""
    with EmbeddedAxis(MACHINE) as sim:
        mgr = JobManager(tmp_path_factory.mktemp("sim-job"), HalConnector(endpoint=sim.endpoint))
        try:
            job_id = mgr.create(_job_spec(4, frf_file))
            assert mgr.wait(job_id, 120) == "done", mgr.get(job_id)["error"]
            rec = mgr.get(job_id)
            result = comparable(rec["result"], ignore=("state",))
            return result, read_log(mgr.log_path(job_id)), job_id
        finally:
            mgr.close()


def _same_experiments(ads_log, ads_job: str, sim_job) -> None:
    """The same experiments, once each, in the same order (ids without the job id), all
    finished, with equal traces."""
    a, b = ads_log.experiments, sim_job[1].experiments
    ids = [x.request.experiment_id.removeprefix(ads_job) for x in a]
    assert ids == [x.request.experiment_id.removeprefix(sim_job[2]) for x in b]
    assert len(set(ids)) == len(ids)
    assert len(a) >= 5
    for x, y in zip(a, b, strict=True):
        assert x.result.status == y.result.status == "ok"
        np.testing.assert_array_equal(x.result.e, y.result.e)
        np.testing.assert_array_equal(x.result.u, y.result.u)


def test_a_job_over_ads_equals_the_job_over_the_sim_backend(rig, frf_file, sim_job, tmp_path):
    """The same short job against the ADS node and against a sim node: the same result and
    the same logged traces."""
    _, node = rig
    mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
    try:
        job_id = mgr.create(_job_spec(4, frf_file))
        assert mgr.wait(job_id, 120) == "done", mgr.get(job_id)["error"]
        assert comparable(mgr.get(job_id)["result"], ignore=("state",)) == sim_job[0]
        _same_experiments(read_log(mgr.log_path(job_id)), job_id, sim_job)
    finally:
        mgr.close()


def test_target_killed_and_restarted_mid_job_loses_and_repeats_nothing(
    rig, frf_file, sim_job, tmp_path
):
    """The target is SIGKILLed after two logged experiments and restarted 1.5 s later on the
    same port: the node withdraws the axis until its driver reconnects, the job waits for it
    (``waiting_for_axis``, an ``axis_lost`` event),
    runs the interrupted experiment again and ends ``done`` with the sim job's result; its
    log holds every experiment once, all finished (none ``error``), equal to the sim's."""
    target, node = rig
    mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
    try:
        job_id = mgr.create(_job_spec(4, frf_file))
        until(lambda: mgr.get(job_id)["progress"]["executed"] >= 2, 60, "two experiments")
        target.stop()
        # the node withdraws the axis (liveliness token) and reconnects with a backoff
        until(lambda: (MACHINE, "x") not in node.client.axes(), 10, "the axis withdrawn")
        until(lambda: mgr.get(job_id)["state"] == "waiting_for_axis", 15, "the job to wait")
        time.sleep(1.5)
        target.__init__(MACHINE, pace=1.0, port=target.port)
        assert mgr.wait(job_id, 120) == "done", mgr.get(job_id)["error"]
        rec = mgr.get(job_id)
        assert comparable(rec["result"], ignore=("state",)) == sim_job[0]
        log = read_log(mgr.log_path(job_id))
    finally:
        mgr.close()
    _same_experiments(log, job_id, sim_job)
    assert any(e.kind == "axis_lost" for e in log.events), [e.kind for e in log.events]


def test_a_stall_mid_job_is_logged_as_an_error_and_the_job_goes_on(rig, frf_file, tmp_path):
    """The target stalls (longer than the ADS timeout) at one START of a running job: that
    experiment is logged as ``error`` (not ok, J = inf for the tuner), the job goes on and
    finishes; every other logged experiment finished at the target."""
    target, node = rig
    mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
    try:  # an open manager's Zenoh session would keep the interpreter from exiting
        job_id = mgr.create(_job_spec(6, frf_file))
        until(lambda: mgr.get(job_id)["progress"]["executed"] >= 2, 60, "two experiments")
        set_faults(target, nStallMs=1500)
        assert mgr.wait(job_id, 120) == "done", mgr.get(job_id)["error"]
        log = read_log(mgr.log_path(job_id)).experiments
    finally:
        mgr.close()
    status = [x.result.status for x in log]
    assert status.count("error") == 1 and set(status) == {"ok", "error"}, status
    failed = next(x for x in log if x.result.status == "error")
    assert "ADS GVL_Settle." in failed.result.reason and failed.result.e.size == 0
    assert all(x.result.e.size > 0 for x in log if x.result.status == "ok")
