"""The ``sim`` backend: a :mod:`sim_backend` stage of a given machine id behind the Axis interface.

This is the only place where HAL messages are mapped to ``sim_backend`` types
(:class:`~sim_backend.controller.ControllerDescription`, :class:`~sim_backend.trajectory.Task`).

``pace`` makes the simulation behave like a real axis in time: the result is held back until
``pace`` x the experiment's machine time (1.0 = real time) after the request was taken, as a
real move ends its machine time after its start however long the simulation took to compute
(the ADS target's emulated PLC does the same), and :meth:`SimAxis.abort` ends that wait early
with a ``tripped`` result. With ``pace = 0`` (the default) it returns at once.
"""

from __future__ import annotations

import threading
import time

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
    TrajectoryMsg,
)
from hal.safety import Rejected
from sim_backend import experiment as sim_exp
from sim_backend.controller import (
    ControllerDescription,
    ControllerError,
    Higs,
    Reset,
    validate,
)
from sim_backend.stage_model import Stage, load_stage
from sim_backend.trajectory import TaskSignals

MAX_SOS_SECTIONS = 16
MAX_ABS_E_M = 5e-3
MAX_DURATION_S = 120.0


def to_description(ctrl: ControllerMsg) -> ControllerDescription:
    """Map the neutral controller message to the simulator's description."""
    nl = ctrl.nonlinear
    element: Higs | Reset | None
    if nl.kind == "higs":
        element = Higs(omega_h=nl.params.omega_h_rad_s, k_h=nl.params.k_h)
    elif nl.kind == "reset":
        p = nl.params
        element = Reset(p.a, p.b, p.c, p.d, p.a_rho, p.trigger_sos)
    else:
        element = None
    return ControllerDescription(
        fs=ctrl.fs_hz,
        c_pre=ctrl.c_pre,
        nonlinear=element,
        c_post=ctrl.c_post,
        c_par=ctrl.c_par,
        c_ff=ctrl.c_ff,
        ff_gains=ctrl.ff_gains,
    )


def from_description(desc: ControllerDescription) -> ControllerMsg:
    """Map a simulator description back to the neutral message (for tests and tools)."""
    from hal.messages import HigsParams, NonlinearElement, ResetParams

    nl = desc.nonlinear
    if isinstance(nl, Higs):
        element = NonlinearElement(
            kind="higs", params=HigsParams(omega_h_rad_s=nl.omega_h, k_h=nl.k_h)
        )
    elif isinstance(nl, Reset):
        params = ResetParams(
            a=nl.a, b=nl.b, c=nl.c, d=nl.d, a_rho=nl.a_rho, trigger_sos=nl.trigger_sos
        )
        element = NonlinearElement(kind="reset", params=params)
    else:
        element = NonlinearElement()
    return ControllerMsg(
        fs_hz=desc.fs,
        c_pre=desc.c_pre,
        nonlinear=element,
        c_post=desc.c_post,
        c_par=desc.c_par,
        c_ff=desc.c_ff,
        ff_gains=desc.ff_gains,
    )


def sim_limits(limits: SafetyLimits) -> sim_exp.SafetyLimits:
    return sim_exp.SafetyLimits(
        max_abs_error_m=limits.max_abs_e_m,
        max_abs_force_n=limits.max_abs_u_n,
        max_duration_s=limits.max_duration_s,
    )


def checked_description(ctrl: ControllerMsg, fs: float) -> ControllerDescription:
    """The description, or :class:`Rejected` naming ``controller.<field>``."""
    desc = to_description(ctrl)
    try:
        validate(desc, fs)
    except ControllerError as exc:
        raise Rejected(f"controller.{exc.field}", exc.reason) from None
    return desc


def sample_task(traj: TrajectoryMsg, stage: Stage) -> TaskSignals:
    """Sampled reference, or :class:`Rejected` naming ``trajectory.<field>``."""
    return setpoints.sample(traj, stage.fs, stage.stroke_m, stage.max_accel_m_s2)


def hard_limits(stage: Stage) -> HardLimits:
    return HardLimits(
        max_abs_u_n=stage.force_limit_n,
        max_abs_e_m=MAX_ABS_E_M,
        stroke_m=stage.stroke_m,
        max_duration_s=MAX_DURATION_S,
        max_accel_m_s2=stage.max_accel_m_s2,
    )


def motion_to_result(
    experiment_id: str, res: sim_exp.MotionResult, channels: list[str], meta: dict
) -> ExperimentResult:
    """Map a simulator capture to the HAL result, keeping only the requested channels."""
    arrays = {c: getattr(res, c) for c in ("r", "y", "e", "u", "u_ff") if c in channels}
    n = res.r.size
    return ExperimentResult(
        experiment_id=experiment_id,
        status="ok" if res.status == "ok" else "tripped",
        reason=res.reason or "",
        trip_sample=res.trip_sample,
        fs_hz=res.fs,
        segments=res.segments,
        duration_s=n / res.fs,
        meta=meta,
        **arrays,
    )


class SimAxis(Axis):
    """A simulated axis of machine ``machine_id`` (``wb-ref``, ``wb-001`` ...)."""

    def __init__(self, machine_id: str = "wb-ref", axis: str = "x", pace: float = 0.0) -> None:
        super().__init__()
        if not (np.isfinite(pace) and pace >= 0):
            raise ValueError("pace: must be >= 0 (1.0 = real time)")
        self.machine_id = machine_id
        self.axis_name = axis
        self.pace = float(pace)
        self._stage: Stage | None = None
        self._abort = threading.Event()

    @property
    def stage(self) -> Stage:
        if self._stage is None:
            raise RuntimeError("stage: configure() first")
        return self._stage

    def _on_configure(self) -> None:
        self._stage = load_stage(self.machine_id)

    def _on_activate(self) -> None:
        # compile the sample loop now, not in the first experiment's time budget
        desc = ControllerDescription(fs=self.stage.fs)
        sim_exp.run_injection(self.stage, desc, np.zeros(16), noise=False)

    def info(self) -> AxisInfo:
        stage = self.stage
        return AxisInfo(
            machine_id=self.machine_id,
            axis=self.axis_name,
            backend="sim",
            fs_hz=stage.fs,
            nonlinear_supported=["none", "higs", "reset"],
            max_sos_sections=MAX_SOS_SECTIONS,
            hard_limits=hard_limits(stage),
            model="sim_backend wb_ref",
            serial=self.machine_id,
            state=self.state.value,
            meta={"pace": self.pace},
        )

    def _meta(self, t0: float) -> dict:
        return {
            "backend": "sim",
            "machine_id": self.machine_id,
            "compute_s": time.perf_counter() - t0,
        }

    def _hold(self, machine_time_s: float, started: float) -> bool:
        """Wait until the paced duration from ``started`` (``time.perf_counter``, s) is over;
        False if aborted meanwhile."""
        if self.pace > 0:
            left = started + self.pace * machine_time_s - time.perf_counter()
            return not self._abort.wait(max(left, 0.0))
        return not self._abort.is_set()

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        self.require_active()
        self._abort.clear()
        t0 = time.perf_counter()
        try:
            desc = checked_description(req.controller, self.stage.fs)
            signals = sample_task(req.trajectory, self.stage)
        except Rejected as exc:
            return exc.as_result(ExperimentResult, req.experiment_id, self._meta(t0))
        res = sim_exp.run_motion(
            self.stage, desc, signals, req.repetitions, req.seed, sim_limits(req.limits), req.noise
        )
        result = motion_to_result(req.experiment_id, res, req.channels, self._meta(t0))
        if not self._hold(result.duration_s, t0):
            return _aborted(result)
        return result

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        self.require_active()
        self._abort.clear()
        t0 = time.perf_counter()
        stage = self.stage
        try:
            desc = checked_description(req.controller, stage.fs)
            ms = identification.design_excitation(req, stage.fs)
        except Rejected as exc:
            return exc.as_result(FrfResult, req.experiment_id, self._meta(t0))
        w = ms.signal(req.periods)
        res = sim_exp.run_injection(stage, desc, w, req.seed, sim_limits(req.limits), req.noise)
        meta = self._meta(t0)
        if res.status != "ok":
            return FrfResult(
                experiment_id=req.experiment_id, status="tripped", reason=res.reason or "",
                meta=meta,
            )  # fmt: skip
        result = identification.estimate_to_result(req, ms, res.u, res.y, w, meta)
        if not self._hold(w.size / stage.fs, t0):
            return result.model_copy(update={"status": "tripped", "reason": "aborted by request"})
        return result

    def abort(self) -> None:
        self._abort.set()


def _aborted(result: ExperimentResult) -> ExperimentResult:
    return result.model_copy(
        update={"status": "tripped", "reason": "aborted by request", "trip_sample": None}
    )
