"""The ADS driver against the emulated TwinCAT target, as real processes.

``settle target`` (an ADS server on a free port) <- ADS -> ``python -m hal.node ads`` <- Zenoh ->
HalClient / JobManager. Traces are compared with the ``sim`` backend in this process (same seed):
equal bit for bit, every contract signal being an LREAL (float64). Fault tests: a refused
controller, a trip, a dropped connection, a stalled and a killed target.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hal.backends import ads_contract as ct
from hal.backends.ads import AdsDriver, AdsTarget
from hal.backends.sim import SimAxis
from hal.client import ExperimentRejected, HalClient, HalError
from hal.messages import FrfRequest
from services.bench.hal_roundtrip import free_port, pid_lowpass, reference_request, spawn_node

REPO = Path(__file__).resolve().parents[1]
MACHINE = "wb-004"
CHANNELS = ("r", "y", "e", "u", "u_ff")


class Target:
    """``settle target`` on a free port (or ``port``); ``stop`` kills it."""

    def __init__(self, *flags: str, pace: float = 0.0, port: int = 0) -> None:
        cmd = [sys.executable, "-m", "services.cli", "target", "--machine", MACHINE,
               "--port", str(port), "--pace", str(pace), *flags]  # fmt: skip
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        m = re.match(r"ads target ready [\d.]+:(\d+)", line)
        if not m:
            self.stop()
            raise RuntimeError(f"target did not start: {line!r}")
        self.port = int(m.group(1))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        self.proc.stdout.close()


class AdsNode:
    """A HAL node with the ADS backend on ``target`` and a client to it."""

    def __init__(self, target: Target, *extra: str) -> None:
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
def fast():
    """A flat-out target and its node, shared by the non-fault tests."""
    target = Target()
    node = AdsNode(target)
    yield target, node
    node.stop()
    target.stop()


def _ref(local: SimAxis, eid: str, **kw):
    return reference_request(eid, local.stage.fs, local.stage.moving_mass_kg).model_copy(update=kw)


def test_readme_contract_table_is_the_contract_module():
    readme = (REPO / "README.md").read_text()
    table = readme.split("<!-- ads-contract:begin -->\n", 1)[1].split("<!-- ads-contract:end -->")[
        0
    ]
    assert table == ct.markdown()


def test_experiment_over_ads_equals_the_sim_backend(fast, local):
    _, node = fast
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


def test_frf_over_ads_equals_the_sim_backend(fast, local):
    _, node = fast
    ctrl = pid_lowpass(local.stage.fs, local.stage.moving_mass_kg)
    req = FrfRequest(experiment_id="frf-ads", controller=ctrl, period_samples=2000, periods=3,
                     n_lines=40, rms_n=10.0)  # fmt: skip
    remote = node.client.measure_frf(MACHINE, "x", req, timeout=30.0)
    here = local.measure_frf(req)
    assert remote.status == "ok"
    np.testing.assert_array_equal(remote.response, here.response)


def test_driver_refuses_a_target_of_another_contract_version(fast):
    target, _ = fast
    drv = AdsDriver(AdsTarget(tcp_port=target.port, ams_net_id="5.1.2.3.1.1"))
    drv.connect()
    ident = drv.identity()
    assert ident.fs_hz == 1e4 and ident.nonlinear_supported == ("none", "higs", "reset")
    drv.close()
    old = ct.VERSION
    try:
        ct.VERSION = old + 1
        with pytest.raises(RuntimeError, match=r"nContractVersion.*contract 1, this driver 2"):
            AdsDriver(AdsTarget(tcp_port=target.port, ams_net_id="5.1.2.3.1.1")).connect()
    finally:
        ct.VERSION = old


def test_rejected_controller_is_a_rejected_result(local):
    target = Target("--reject-controller")
    node = AdsNode(target)
    try:
        with pytest.raises(ExperimentRejected) as err:
            node.client.run_experiment(MACHINE, "x", _ref(local, "rej-1"), timeout=20.0)
        assert err.value.field == "controller" and "nRejectController" in err.value.reason
        assert node.client.info(MACHINE, "x").state == "active"
    finally:
        node.stop()
        target.stop()


def test_trip_at_the_target_is_a_tripped_result_up_to_the_trip(local):
    target = Target("--trip-at-sample", "300")
    node = AdsNode(target)
    try:
        req = _ref(local, "trip-1", seed=2)
        res = node.client.run_experiment(MACHINE, "x", req, timeout=20.0, raise_on_trip=False)
        here = local.run_experiment(req)
        assert res.status == "tripped" and res.trip_sample == 300 and res.e.size == 301
        assert "trip at sample 300" in res.reason
        np.testing.assert_array_equal(res.e, here.e[:301])
    finally:
        node.stop()
        target.stop()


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


@pytest.mark.parametrize("fault", ["kill", "drop", "stall"])
def test_transport_fault_mid_experiment_fails_it_then_the_axis_recovers(local, fault):
    """A 1 s experiment at real time; the fault hits ~0.3 s in. The answer is an error (never
    ok); the next experiment, once the target answers again, runs and equals the sim."""
    flags = {"kill": (), "drop": ("--drop-after-start",), "stall": ("--stall-ms", "2500")}[fault]
    target = Target(*flags, pace=1.0)
    node = AdsNode(target, "--ads-timeout-ms", "500")
    try:
        long_req = _ref(local, f"{fault}-1", repetitions=19)  # 19 x 52 ms
        run = _run_in_thread(node.client, long_req)
        time.sleep(0.3)
        if fault == "kill":
            port = target.port
            target.stop()
        t0 = time.monotonic()
        run["thread"].join(15)
        assert "result" not in run, run.get("result")
        err = run["error"]
        assert err.result is not None and err.result.status == "error"
        assert "ADS GVL_Settle." in err.result.reason
        assert time.monotonic() - t0 < 5.0
        if fault == "kill":
            target = Target(pace=1.0, port=port)
        elif fault == "stall":
            time.sleep(2.5)
        req = _ref(local, f"{fault}-2", seed=5)
        res = node.client.run_experiment(MACHINE, "x", req, timeout=20.0)
        np.testing.assert_array_equal(res.e, local.run_experiment(req).e)
    finally:
        node.stop()
        target.stop()
