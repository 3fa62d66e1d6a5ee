"""Cost of the Zenoh path: the reference experiment through a node subprocess vs in-process.

Reference experiment: 2 mm forward and back (7th-order moves of 10 ms, 15 ms dwell) on the sim
stage under a PID + low-pass at 100 Hz crossover. ``measure()`` spawns ``python -m hal.node sim`` on
a free loopback port, runs ``n`` experiments (distinct ids) through :class:`hal.client.HalClient`,
and the same ``n`` on a :class:`~hal.backends.sim.SimAxis` in this process.

``python -m services.bench.hal_roundtrip`` prints the result as JSON.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time

import numpy as np
from scipy import signal

from hal.messages import ControllerMsg, ExperimentRequest, MoveMsg, TrajectoryMsg
from services import embedded
from services.embedded import free_port


def pid_lowpass(fs_hz: float, mass_kg: float, crossover_hz: float = 100.0) -> ControllerMsg:
    """PID (lead-lag form) + 2nd-order low-pass for a mass ``mass_kg`` (kg), Tustin at ``fs_hz``.

    ``C(s) = kp (s + w_i)/s (1 + s/w_d)/(1 + s/w_t) w_l^2/(s^2 + 1.4 w_l s + w_l^2)`` with
    ``w_d = w_c/3``, ``w_t = 3 w_c``, ``w_i = w_c/5``, ``w_l = 6 w_c`` (rad/s), and
    ``kp = m w_c^2 / 3`` so that ``|C P| ~ 1`` at ``w_c``; the feedforward is ``m a``.
    """
    wc = 2 * np.pi * crossover_hz
    kp, wi, wd, wt, wl = mass_kg * wc**2 / 3, wc / 5, wc / 3, 3 * wc, 6 * wc
    num = kp * np.polymul(np.polymul([1.0, wi], [1 / wd, 1.0]), [wl**2])
    den = np.polymul(np.polymul([1.0, 0.0], [1 / wt, 1.0]), [1.0, 1.4 * wl, wl**2])
    b, a, _ = signal.cont2discrete((num, den), 1.0 / fs_hz, method="bilinear")
    sos = signal.tf2sos(np.ravel(b), a)
    return ControllerMsg(fs_hz=fs_hz, c_pre=sos, ff_gains=np.array([0.0, 0.0, mass_kg, 0.0, 0.0]))


def reference_request(experiment_id: str, fs_hz: float, mass_kg: float) -> ExperimentRequest:
    """The reference experiment: forward and back 2 mm under :func:`pid_lowpass`."""
    traj = TrajectoryMsg(moves=[MoveMsg(distance_m=2e-3), MoveMsg(distance_m=-2e-3)])
    return ExperimentRequest(
        experiment_id=experiment_id, controller=pid_lowpass(fs_hz, mass_kg), trajectory=traj
    )


def spawn_node(machine: str, port: int, *extra: str, backend: str = "sim") -> subprocess.Popen:
    """Start ``python -m hal.node <backend>`` on ``tcp/127.0.0.1:<port>``, tied to this process
    (:func:`services.embedded.spawn_node`: it stops when this process is gone; its parent pipe
    stays open until then)."""
    proc, _parent_pipe = embedded.spawn_node(
        embedded.node_command(backend, machine, port, "x", *extra)
    )
    return proc


def measure(
    n: int = 100, machine: str = "wb-ref", warmup: int = 5, shm: bool = False
) -> dict[str, float]:
    """Median round trip (ms) and experiments/s via Zenoh and in-process, ``n`` experiments each.

    In-process and Zenoh runs alternate, so both see the same machine load. ``shm`` turns Zenoh
    shared memory on in both processes (off is the HAL default).
    """
    from hal.backends.sim import SimAxis
    from hal.client import HalClient

    local = SimAxis(machine)
    local.configure()
    local.activate()
    fs, mass = local.stage.fs, local.stage.moving_mass_kg
    reqs = [reference_request(f"bench-{i}", fs, mass) for i in range(n + warmup)]
    port = free_port()
    node = spawn_node(machine, port, *(["--shm"] if shm else []))
    remote_s, local_s = [], []
    try:
        with HalClient(f"tcp/127.0.0.1:{port}", shm=shm) as client:
            if not client.wait_for_axis(machine, "x", timeout=20.0):
                raise RuntimeError("bench: the node did not come up within 20 s")
            for i, req in enumerate(reqs):
                t0 = time.perf_counter()
                local.run_experiment(req)
                t1 = time.perf_counter()
                client.run_experiment(machine, "x", req, timeout=10.0)
                t2 = time.perf_counter()
                if i >= warmup:
                    local_s.append(t1 - t0)
                    remote_s.append(t2 - t1)
    finally:
        node.terminate()
        node.wait(timeout=10)
    median_remote, median_local = statistics.median(remote_s), statistics.median(local_s)
    return {
        "roundtrip_ms_median": 1e3 * median_remote,
        "experiments_per_s_via_zenoh": len(remote_s) / sum(remote_s),
        "experiments_per_s_in_process": len(local_s) / sum(local_s),
        "in_process_ms_median": 1e3 * median_local,
        "overhead_ms_median": 1e3 * (median_remote - median_local),
    }


if __name__ == "__main__":
    print(json.dumps(measure(shm="--shm" in sys.argv[1:]), indent=2))
