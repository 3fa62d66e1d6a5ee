"""Cost of the ADS path: an experiment through node -> ADS -> emulated target vs the sim node.

Experiment: 0.2 s, two moves (2 mm forward and back, 7th-order moves of 10 ms, 89 ms dwell,
2 ms lead-in: 2000 samples) under the PID + low-pass of :mod:`services.bench.hal_roundtrip`.
``measure()`` spawns ``settle target --pace 0`` and ``python -m hal.node ads`` on it, and
``python -m hal.node sim`` for the same machine, all on free loopback ports; runs ``n`` experiments
(distinct ids) through :class:`hal.client.HalClient` on each, alternating, and reports the
medians and their difference: what ADS adds per experiment (ADS transfers of the controller,
the setpoints and the capture, the handshake and status polls, and the target's own Python).
``backend_*`` are the same medians of the time inside the node's backend call
(``meta.compute_s``: the ADS driver's whole exchange vs the sim's computation), which leave out
the Zenoh leg and most of the scheduling noise of a loaded machine.
It also times one ``stStatus`` read (one ADS round trip) from this process.

``python -m services.bench.ads`` prints the result as JSON.
"""

from __future__ import annotations

import json
import re
import statistics
import subprocess
import sys
import time

from hal.messages import MoveMsg, TrajectoryMsg
from services.bench.hal_roundtrip import free_port, reference_request, spawn_node
from services.embedded import PACKAGE_ROOT


class TargetProcess:
    """``settle target`` for ``machine`` on a free port (``port=0``) or ``port``; ``stop`` kills
    it. ``port`` is the bound one, read from its ready line."""

    def __init__(self, machine: str, *flags: str, pace: float = 0.0, port: int = 0) -> None:
        cmd = [sys.executable, "-m", "services.cli", "target", "--machine", machine,
               "--port", str(port), "--pace", str(pace), *flags]  # fmt: skip
        self.proc = subprocess.Popen(cmd, cwd=PACKAGE_ROOT, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        m = re.match(r"ads target ready [\d.]+:(\d+)", line)
        if not m:
            self.stop()
            raise RuntimeError(f"settle target did not start: {line!r}")
        self.port = int(m.group(1))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)
        self.proc.stdout.close()


def bench_request(experiment_id: str, fs_hz: float, mass_kg: float):
    """The 0.2 s, 2-move experiment."""
    traj = TrajectoryMsg(moves=[MoveMsg(distance_m=2e-3, dwell_s=0.089),
                                MoveMsg(distance_m=-2e-3, dwell_s=0.089)])  # fmt: skip
    req = reference_request(experiment_id, fs_hz, mass_kg)
    return req.model_copy(update={"trajectory": traj})


def _status_roundtrip_ms(port: int, n: int = 200) -> float:
    from hal.backends.ads import AdsDriver, AdsTarget

    drv = AdsDriver(AdsTarget(tcp_port=port, ams_net_id="5.9.9.9.1.1"))
    try:
        drv.connect()
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            drv.status()
            times.append(time.perf_counter() - t0)
    finally:
        drv.close()
    return 1e3 * statistics.median(times)


def measure(n: int = 60, machine: str = "wb-ref", warmup: int = 5) -> dict[str, float]:
    """Median experiment time (ms) via the ADS node and via the sim node, and the overhead."""
    from hal.backends.sim import SimAxis
    from hal.client import HalClient

    local = SimAxis(machine)
    local.configure()
    fs, mass = local.stage.fs, local.stage.moving_mass_kg
    target = TargetProcess(machine)
    ads_port, sim_port = free_port(), free_port()
    procs = [
        spawn_node(machine, ads_port, "--target", f"127.0.0.1:{target.port}", backend="ads"),
        spawn_node(machine, sim_port, backend="sim"),
    ]
    ads_s, sim_s, ads_node_s, sim_node_s = [], [], [], []
    try:
        with HalClient(f"tcp/127.0.0.1:{ads_port}") as ads, \
                HalClient(f"tcp/127.0.0.1:{sim_port}") as sim:  # fmt: skip
            for c in (ads, sim):
                if not c.wait_for_axis(machine, "x", timeout=30.0):
                    raise RuntimeError("bench ads: a node did not come up within 30 s")
            for i in range(n + warmup):
                req = bench_request(f"bench-ads-{i}", fs, mass)
                t0 = time.perf_counter()
                res_sim = sim.run_experiment(machine, "x", req, timeout=10.0)
                t1 = time.perf_counter()
                res_ads = ads.run_experiment(machine, "x", req, timeout=10.0)
                t2 = time.perf_counter()
                if i >= warmup:
                    sim_s.append(t1 - t0)
                    ads_s.append(t2 - t1)
                    sim_node_s.append(res_sim.meta["compute_s"])
                    ads_node_s.append(res_ads.meta["compute_s"])
        status_ms = _status_roundtrip_ms(target.port)
    finally:
        for p in procs:
            p.terminate()
            p.wait(timeout=10)
        target.stop()
    med_ads, med_sim = statistics.median(ads_s), statistics.median(sim_s)
    node_ads, node_sim = statistics.median(ads_node_s), statistics.median(sim_node_s)
    return {
        "experiment_samples": int(round(bench_request("x", fs, mass).trajectory.duration_s() * fs)),
        "via_ads_ms_median": 1e3 * med_ads,
        "via_sim_ms_median": 1e3 * med_sim,
        "overhead_ms_median": 1e3 * (med_ads - med_sim),
        "backend_ads_ms_median": 1e3 * node_ads,
        "backend_sim_ms_median": 1e3 * node_sim,
        "backend_overhead_ms_median": 1e3 * (node_ads - node_sim),
        # the same run, as ratios: what a loaded machine scales alike on both paths
        "via_ads_over_sim": med_ads / med_sim,
        "backend_ads_over_sim": node_ads / node_sim,
        "status_roundtrip_ms_median": status_ms,
    }


if __name__ == "__main__":
    print(json.dumps(measure(), indent=2))
