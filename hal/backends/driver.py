"""The ``driver`` backend: an :class:`~hal.axis.Axis` on top of a small real-axis driver protocol.

:class:`AxisDriver` is the seam a vendor SDK plugs into. A drive is expected to do what drives do:
take a controller description and sampled setpoints, enforce trip limits in its own servo loop,
capture signals, stop on ``abort``. Call order for one experiment::

    upload_controller -> upload_trajectory -> arm -> run -> wait ... -> read_capture

and ``load_safe_controller`` at activation and after any trip or fault (the identification
controller, or zero force if the drive has none). :class:`DriverAxis` adapts it: it samples the
trajectory, designs the FRF excitation, polls ``wait`` so that ``abort`` acts within ~20 ms, and
maps the capture back to HAL results. ``hal.backends.sim_driver`` implements the protocol with the
simulated stage, so this adapter is tested against a real loop.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from hal.axis import Axis
from hal.backends import identification, setpoints
from hal.messages import (
    AxisInfo,
    ControllerMsg,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    HardLimits,
    SafetyLimits,
)
from hal.safety import Rejected

_POLL_S = 0.02


@dataclass(frozen=True)
class DriverIdentity:
    """What the drive says about itself. ``fs_hz`` is its servo rate (Hz)."""

    model: str
    serial: str
    fs_hz: float
    nonlinear_supported: tuple[Literal["none", "higs", "reset"], ...] = ("none",)
    max_sos_sections: int = 8


@dataclass
class Setpoints:
    """Sampled reference at the servo rate: r (m), v (m/s), a (m/s^2), j (m/s^3), s (m/s^4),
    an additive plant-input injection (N), and per-move segment indices."""

    r: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray
    s: np.ndarray
    injection_n: np.ndarray
    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))


@dataclass
class Capture:
    """What the drive recorded: ``channels`` r, y, e (m) and u, u_ff (N), truncated at a trip."""

    status: Literal["ok", "tripped"]
    channels: dict[str, np.ndarray]
    reason: str = ""
    trip_sample: int | None = None


@runtime_checkable
class AxisDriver(Protocol):
    """A real-axis driver. Every method may be called from the node's worker thread; ``abort``
    also from any other thread while ``wait`` is polled."""

    def identity(self) -> DriverIdentity:
        """Model, serial, servo rate and controller capabilities."""

    def hard_limits(self) -> HardLimits:
        """Limits the drive itself never exceeds."""

    def upload_controller(self, ctrl: ControllerMsg) -> None:
        """Load a controller to run next; :class:`Rejected` if it cannot execute it."""

    def upload_trajectory(self, sp: Setpoints) -> None:
        """Load the setpoints to run next; :class:`Rejected` if it cannot make them."""

    def arm(self, limits: SafetyLimits, seed: int = 0) -> None:
        """Set the trip limits of the next run (``seed`` only matters to simulated drives)."""

    def run(self) -> None:
        """Start the armed run; returns at once."""

    def wait(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` s; True once the run has ended (done, tripped or aborted)."""

    def read_capture(self) -> Capture:
        """The captured signals of the last run."""

    def abort(self) -> None:
        """Stop the run now (ramp to standstill); idempotent."""

    def load_safe_controller(self) -> None:
        """Put the identification controller in the loop and stand still."""


class DriverAxis(Axis):
    """The HAL axis for ``driver``. ``req.noise`` is ignored: a drive has the noise it has."""

    def __init__(self, driver: AxisDriver, machine_id: str, axis: str = "x") -> None:
        super().__init__()
        if not isinstance(driver, AxisDriver):
            raise TypeError(f"driver: {type(driver).__name__} does not implement AxisDriver")
        self.driver = driver
        self.machine_id = machine_id
        self.axis_name = axis
        self._ident: DriverIdentity | None = None
        self._limits: HardLimits | None = None
        self._abort = threading.Event()

    def _on_configure(self) -> None:
        self._ident = self.driver.identity()
        self._limits = self.driver.hard_limits()

    def _on_activate(self) -> None:
        self.driver.load_safe_controller()

    def _on_deactivate(self) -> None:
        self.driver.abort()
        self.driver.load_safe_controller()

    def _on_error(self) -> bool:
        self.driver.abort()
        self.driver.load_safe_controller()
        return True

    def _on_shutdown(self) -> None:
        close = getattr(self.driver, "close", None)  # a connection to let go, if it has one
        if close is not None:
            close()

    def info(self) -> AxisInfo:
        ident, limits = self._ident, self._limits
        if ident is None or limits is None:
            raise RuntimeError("info: configure() first")
        return AxisInfo(
            machine_id=self.machine_id,
            axis=self.axis_name,
            backend="driver",
            fs_hz=ident.fs_hz,
            nonlinear_supported=list(ident.nonlinear_supported),
            max_sos_sections=ident.max_sos_sections,
            hard_limits=limits,
            model=ident.model,
            serial=ident.serial,
            state=self.state.value,
        )

    def abort(self) -> None:
        self._abort.set()
        self.driver.abort()

    def _execute(self, sp: Setpoints, limits: SafetyLimits, seed: int) -> Capture | None:
        """Upload, arm, run and wait; None if aborted (the drive has been told to stop)."""
        self.driver.upload_trajectory(sp)
        self.driver.arm(limits, seed)
        self.driver.run()
        while not self.driver.wait(_POLL_S):
            if self._abort.is_set():
                self.driver.abort()
                self.driver.wait(1.0)
                return None
        return None if self._abort.is_set() else self.driver.read_capture()

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        self.require_active()
        self._abort.clear()
        t0 = time.perf_counter()
        ident, hard = self._ident, self._limits
        try:
            self.driver.upload_controller(req.controller)
            one = setpoints.sample(req.trajectory, ident.fs_hz, hard.stroke_m, hard.max_accel_m_s2)
            sig = setpoints.repeat(one, req.repetitions)
            sp = Setpoints(sig.r, sig.v, sig.a, sig.j, sig.s, np.zeros(sig.n), sig.segments)
            cap = self._execute(sp, req.limits, req.seed)
        except Rejected as exc:
            return exc.as_result(ExperimentResult, req.experiment_id, self._meta(t0))
        if cap is None:
            return ExperimentResult(
                experiment_id=req.experiment_id, status="tripped", reason="aborted by request",
                fs_hz=ident.fs_hz, segments=sp.segments, meta=self._meta(t0),
            )  # fmt: skip
        chans = {c: cap.channels[c] for c in req.channels if c in cap.channels}
        n = max((x.size for x in cap.channels.values()), default=0)
        return ExperimentResult(
            experiment_id=req.experiment_id,
            status=cap.status,
            reason=cap.reason,
            trip_sample=cap.trip_sample,
            fs_hz=ident.fs_hz,
            segments=sp.segments,
            duration_s=n / ident.fs_hz,
            meta=self._meta(t0),
            **chans,
        )

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        self.require_active()
        self._abort.clear()
        t0 = time.perf_counter()
        fs = self._ident.fs_hz
        try:
            self.driver.upload_controller(req.controller)
            ms = identification.design_excitation(req, fs)
            w = ms.signal(req.periods)
            zero = np.zeros(w.size)
            sp = Setpoints(zero, zero, zero, zero, zero, w)
            cap = self._execute(sp, req.limits, req.seed)
        except Rejected as exc:
            return exc.as_result(FrfResult, req.experiment_id, self._meta(t0))
        if cap is None or cap.status != "ok":
            reason = "aborted by request" if cap is None else cap.reason
            return FrfResult(
                experiment_id=req.experiment_id, status="tripped", reason=reason,
                meta=self._meta(t0),
            )  # fmt: skip
        u, y = cap.channels["u"], cap.channels["y"]
        return identification.estimate_to_result(req, ms, u, y, w, self._meta(t0))

    def _meta(self, t0: float) -> dict:
        ident = self._ident
        return {
            "backend": "driver",
            "machine_id": self.machine_id,
            "model": ident.model if ident else "",
            "compute_s": time.perf_counter() - t0,
        }
