"""Node-side interlocks: limit clipping, request rejection, trace trips at the right sample."""

from __future__ import annotations

import numpy as np
import pytest

from hal import safety
from hal.messages import (
    AxisInfo,
    ControllerMsg,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    HardLimits,
    MoveMsg,
    NonlinearElement,
    SafetyLimits,
    TrajectoryMsg,
)
from hal.safety import Rejected

HARD = HardLimits(max_abs_u_n=300.0, max_abs_e_m=5e-3, stroke_m=(-0.04, 0.04), max_duration_s=10.0)
INFO = AxisInfo(
    machine_id="m", axis="x", backend="test", fs_hz=1e4, nonlinear_supported=["none", "higs"],
    max_sos_sections=4, hard_limits=HARD,
)  # fmt: skip
LIMITS = SafetyLimits(max_abs_e_m=1e-3, max_abs_u_n=100.0, max_duration_s=5.0)


def _req(moves=(2e-3, -2e-3), **kw) -> ExperimentRequest:
    traj = TrajectoryMsg(moves=[MoveMsg(distance_m=d) for d in moves])
    ctrl = kw.pop("controller", ControllerMsg(fs_hz=1e4))
    return ExperimentRequest(experiment_id="e", controller=ctrl, trajectory=traj, **kw)


def test_clip_limits_takes_the_smaller_of_requested_and_hard():
    big = SafetyLimits(max_abs_e_m=1.0, max_abs_u_n=1e6, max_duration_s=1e4)
    out = safety.clip_limits(big, HARD)
    assert (out.max_abs_e_m, out.max_abs_u_n, out.max_duration_s) == (5e-3, 300.0, 10.0)
    small = SafetyLimits(max_abs_e_m=1e-6, max_abs_u_n=1.0, max_duration_s=0.5)
    assert safety.clip_limits(small, HARD) == small


@pytest.mark.parametrize(
    ("req", "field"),
    [
        (_req(controller=ControllerMsg(fs_hz=8e3)), "controller.fs_hz"),
        (_req(controller=ControllerMsg(fs_hz=1e4, c_pre=np.tile(np.eye(1, 6), (5, 1)))),
         "controller.c_pre"),
        (_req(controller=ControllerMsg(
            fs_hz=1e4, nonlinear=NonlinearElement.model_validate(
                {"kind": "reset", "params": {"a": [[0.5]], "b": [[1.0]], "c": [[1.0]],
                                             "d": [[0.0]], "a_rho": [[0.0]]}}))),
         "controller.nonlinear.kind"),
        (_req(moves=(0.03, 0.02)), "trajectory.moves[1].distance_m"),
        (_req(repetitions=100), "trajectory"),
    ],
)  # fmt: skip
def test_unexecutable_requests_are_rejected_naming_the_field(req, field):
    with pytest.raises(Rejected) as exc:
        safety.check_experiment(req, INFO, LIMITS)
    assert exc.value.field == field


def test_executable_request_passes():
    safety.check_experiment(_req(repetitions=5), INFO, LIMITS)


def test_frf_checks():
    ctrl = ControllerMsg(fs_hz=1e4)
    safety.check_frf(FrfRequest(experiment_id="f", controller=ctrl), INFO, LIMITS)
    with pytest.raises(Rejected) as exc:
        safety.check_frf(FrfRequest(experiment_id="f", controller=ctrl, rms_n=50), INFO, LIMITS)
    assert exc.value.field == "rms_n"
    with pytest.raises(Rejected) as exc:
        req = FrfRequest(experiment_id="f", controller=ctrl, periods=6)  # 6 s > 5 s
        safety.check_frf(req, INFO, LIMITS)
    assert exc.value.field == "periods"


def _trace(n=1000, **over) -> ExperimentResult:
    rng = np.random.default_rng(0)
    arrays = dict(r=np.zeros(n), y=np.zeros(n), e=1e-4 * rng.standard_normal(n),
                  u=10 * rng.standard_normal(n), u_ff=np.zeros(n))  # fmt: skip
    for name, (k, value) in over.items():
        arrays[name][k] = value
    return ExperimentResult(experiment_id="e", status="ok", fs_hz=1e4, **arrays)


@pytest.mark.parametrize(
    ("over", "sample", "word"),
    [
        ({"e": (417, 2e-3)}, 417, "|e|"),
        ({"u": (99, -150.0)}, 99, "|u|"),
        ({"y": (500, np.nan)}, 500, "non-finite y"),
        ({"e": (800, 2e-3), "u": (300, np.inf)}, 300, "non-finite"),
    ],
)
def test_check_trace_trips_at_the_first_offending_sample(over, sample, word):
    out = safety.check_trace(_trace(**over), LIMITS)
    assert out.status == "tripped" and out.trip_sample == sample
    assert word in out.reason and out.meta["tripped_by"] == "node"


def test_check_trace_duration_and_clean_trace():
    assert safety.check_trace(_trace(), LIMITS).status == "ok"
    long = safety.check_trace(_trace(n=60_000), LIMITS)
    assert long.status == "tripped" and long.trip_sample == 50_000 and "duration" in long.reason
