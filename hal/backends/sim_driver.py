"""A drive implementing :class:`~hal.backends.driver.AxisDriver` with the simulated stage.

It behaves like a drive as far as the protocol shows: uploads are validated when they arrive,
``run`` returns at once and the loop runs on the drive's own thread, ``wait`` polls, ``abort``
stops it. The loop itself is :mod:`sim_backend.experiment` on the machine's stage; ``pace`` holds
the run until ``pace`` x its machine time after its start (1.0 = real time; the computing inside it,
as a real move) so that aborts and timeouts can be
exercised. Used to test :class:`~hal.backends.driver.DriverAxis` for real.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from hal.backends.driver import Capture, DriverIdentity, Setpoints
from hal.backends.sim import checked_description, hard_limits, sim_limits
from hal.messages import ControllerMsg, HardLimits, SafetyLimits
from hal.safety import Rejected
from sim_backend import experiment as sim_exp
from sim_backend.controller import ControllerDescription
from sim_backend.stage_model import load_stage
from sim_backend.trajectory import TaskSignals


class SimDriver:
    """Drive protocol over ``sim_backend`` stage ``machine_id``."""

    def __init__(self, machine_id: str = "wb-ref", pace: float = 0.0, noise: bool = True) -> None:
        self.stage = load_stage(machine_id)
        self.machine_id = machine_id
        self.pace = float(pace)
        self.noise = noise
        self._safe = ControllerDescription(fs=self.stage.fs)
        self._desc: ControllerDescription | None = None
        self._sp: Setpoints | None = None
        self._limits: SafetyLimits | None = None
        self._seed = 0
        self._capture: Capture | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.safe_loads = 0
        # compile the sample loop now, not inside the first run's time budget
        sim_exp.run_injection(self.stage, self._safe, np.zeros(16), noise=False)

    def identity(self) -> DriverIdentity:
        return DriverIdentity(
            model="sim-driver wb_ref",
            serial=self.machine_id,
            fs_hz=self.stage.fs,
            nonlinear_supported=("none", "higs", "reset"),
            max_sos_sections=16,
        )

    def hard_limits(self) -> HardLimits:
        return hard_limits(self.stage)

    def upload_controller(self, ctrl: ControllerMsg) -> None:
        self._desc = checked_description(ctrl, self.stage.fs)

    def upload_trajectory(self, sp: Setpoints) -> None:
        n = sp.r.size
        for name in ("r", "v", "a", "j", "s", "injection_n"):
            x = getattr(sp, name)
            if x.shape != (n,) or not np.all(np.isfinite(x)):
                raise Rejected(f"setpoints.{name}", f"expected {n} finite samples")
        peak = float(np.max(np.abs(sp.a), initial=0.0))
        if peak > self.stage.max_accel_m_s2:
            raise Rejected(
                "setpoints.a", f"{peak:.1f} m/s^2 beyond {self.stage.max_accel_m_s2:.1f} m/s^2"
            )
        moving = np.any(sp.v != 0) or np.any(sp.r != sp.r[0])
        if moving and np.any(sp.injection_n != 0):
            raise Rejected("setpoints.injection_n", "this drive injects only at standstill")
        self._sp = sp

    def arm(self, limits: SafetyLimits, seed: int = 0) -> None:
        if self._desc is None or self._sp is None:
            raise Rejected("arm", "upload a controller and a trajectory first")
        self._limits, self._seed = limits, seed

    def run(self) -> None:
        if self._limits is None:
            raise Rejected("run", "arm first")
        self._stop.clear()
        self._capture = None
        self._thread = threading.Thread(target=self._loop, name="sim-driver", daemon=True)
        self._thread.start()

    def compute(self) -> Capture:
        """The armed run, computed in the calling thread without the pace (a caller that
        emulates a real-time target holds the pace itself); one run per arm, as ``run``."""
        if self._limits is None:
            raise Rejected("run", "arm first")
        cap = self._simulate()
        self._limits = None
        return cap

    def _loop(self) -> None:
        started = time.monotonic()
        cap = self._simulate()
        if self.pace > 0:
            # the machine time counts from the start, the computing inside it (a real move)
            due = started + self.pace * cap.channels["r"].size / self.stage.fs
            self._stop.wait(max(due - time.monotonic(), 0.0))
        self._capture = cap
        self._limits = None  # one run per arm

    def _simulate(self) -> Capture:
        sp, desc, limits = self._sp, self._desc, sim_limits(self._limits)
        if np.any(sp.injection_n != 0):
            res = sim_exp.run_injection(
                self.stage, desc, sp.injection_n, self._seed, limits, self.noise, position_m=sp.r[0]
            )
        else:
            sig = TaskSignals(self.stage.fs, sp.r, sp.v, sp.a, sp.j, sp.s, segments=sp.segments)
            res = sim_exp.run_motion(self.stage, desc, sig, 1, self._seed, limits, self.noise)
        channels = {c: getattr(res, c) for c in ("r", "y", "e", "u", "u_ff")}
        status = "ok" if res.status == "ok" else "tripped"
        return Capture(status, channels, res.reason or "", res.trip_sample)

    def wait(self, timeout_s: float) -> bool:
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def read_capture(self) -> Capture:
        if self._capture is None:
            raise RuntimeError("read_capture: no finished run")
        return self._capture

    def abort(self) -> None:
        self._stop.set()

    def load_safe_controller(self) -> None:
        self._desc = self._safe
        self.safe_loads += 1
