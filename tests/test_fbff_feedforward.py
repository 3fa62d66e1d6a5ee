"""Seed-004 feedforward: eq. 7 against what the drive executes, the two FRF fits against the
simulated stage's ground truth, and the bound's f1 on known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import sosfilt

from hal.backends.sim import SimAxis
from hal.messages import ControllerMsg, ExperimentRequest, MoveMsg, TrajectoryMsg
from optimizer.fbff.bound import Bound
from optimizer.fbff.feedforward import ff_response, filter_sos, gain_polynomial, rigid_gains
from optimizer.fbff.ff_fit import first_resonance_hz, fit_rigid, fit_rigid_filter
from optimizer.frf_data import Frd
from sim_backend.stage_model import load_stage
from sim_backend.trajectory import Move, Task, build_task

FS = 10_000.0


@pytest.fixture(scope="module")
def wb_ref() -> tuple[object, Frd]:
    st = load_stage("wb-ref")
    f = np.geomspace(10.0, 4000.0, 300)
    return st, Frd(f, st.true_frf(f))


def test_rigid_gains_are_the_delay_series() -> None:
    # (a2 s + a3 s^2) e^{s tau} vs its 4th-order truncation: equal to O((w tau)^3) at 20 Hz
    f = np.array([20.0])
    s = 2j * np.pi * f
    a2, a3, tau = 5.0, 1.5, 2e-4
    exact = (a2 * s + a3 * s**2) * np.exp(s * tau)
    approx = gain_polynomial(rigid_gains(a2, a3, tau), f)
    assert abs(approx[0] / exact[0] - 1) < 1e-5
    sos = filter_sos(350.0, 0.03, 313.0, 0.03, FS)
    dc = ff_response(np.array([1.0, 0, 0, 0, 0]), sos, np.array([1e-6]), FS)[0]
    assert abs(dc - 1.0) < 1e-9  # the filter has unit DC gain


def test_feedforward_model_is_what_the_drive_runs() -> None:
    """The sim drive's u_ff (no feedback) equals sosfilt(C_ff*, a . [r v a j s]) of the same
    reference: eq. 6, i.e. the model's C_ff is the executed one."""
    gains = rigid_gains(4.0, 1.5, 2e-4)
    sos = filter_sos(350.0, 0.03, 313.0, 0.03, FS)
    ctrl = ControllerMsg(fs_hz=FS, c_pre=np.array([[0.0, 0, 0, 1, 0, 0]]), c_ff=sos,
                         ff_gains=gains)  # fmt: skip
    mv = MoveMsg(distance_m=1e-3, move_time_s=0.008, dwell_s=0.01, profile="jerk_snap")
    axis = SimAxis("wb-ref")
    axis.configure()
    axis.activate()
    try:
        res = axis.run_experiment(ExperimentRequest(
            experiment_id="ff-model", controller=ctrl, trajectory=TrajectoryMsg(moves=[mv]),
            channels=["u_ff"], noise=False,
        ))  # fmt: skip
    finally:
        axis.shutdown()
    assert res.status == "ok", res.reason
    sig = build_task(Task((Move(1e-3, 0.008, 0.01, "jerk_snap"),)), FS)
    want = sosfilt(sos, gains @ sig.derivatives())
    assert np.max(np.abs(want)) > 10.0  # a real force, N
    np.testing.assert_allclose(res.u_ff, want, rtol=1e-9, atol=1e-9 * np.max(np.abs(want)))


def test_fits_recover_the_stage(wb_ref) -> None:
    st, plant = wb_ref
    m_true = st.moving_mass_kg
    p = st.params
    ms, mt = p["stage"]["mass_kg"], p["stack"]["mass_kg"]
    f_res = p["stack"]["frequency_hz"]
    f_anti = f_res * np.sqrt(ms / (ms + mt))  # stack alone on its spring: sqrt(kt/mt)
    res, anti = first_resonance_hz(plant, m_true)
    assert abs(res / f_res - 1) < 0.03 and abs(anti / f_anti - 1) < 0.03
    rigid = fit_rigid(plant, FS, (10.0, res / 2))
    assert abs(rigid.a3 / m_true - 1) < 0.05
    # one sample of computation, half a sample of ZOH, the 3 kHz current loop: ~203 us
    tau_true = 1.5 / FS + 1 / (2 * np.pi * p["axis"]["current_loop_bandwidth_hz"])
    assert 0.7 * tau_true < rigid.tau_s < 1.2 * tau_true
    filt = fit_rigid_filter(plant, FS, rigid, (res, anti), (10.0, 1.5 * res))
    fz, zz, fp, zp = filt.filter_params
    # the filter's zeros sit on the stack mode, its poles on the anti-resonance (over-fit)
    assert abs(fz / f_res - 1) < 0.02 and abs(fp / f_anti - 1) < 0.02
    assert abs(zz / p["stack"]["damping_ratio"] - 1) < 0.3
    f = plant.frequencies_hz
    near = (f > 0.8 * anti) & (f < 1.2 * res)
    r_rigid = np.abs(1 - plant.response * rigid.response(f, FS))[near]
    r_filt = np.abs(1 - plant.response * filt.response(f, FS))[near]
    assert np.max(r_filt) < 0.1 < 1.0 < np.max(r_rigid)


def test_bound_f1_known_answers() -> None:
    b = Bound()
    f = np.geomspace(1.0, 4000.0, 400)
    # |S| = (f/100)^2 up to -12 dB, then flat: on the bound's 40 dB/dec part for f1 = 100 Hz
    s = np.minimum((f / 100.0) ** 2, 0.25)
    assert b.max_f1(f, s) == pytest.approx(100.0, rel=1e-9)
    # twice the error at every frequency: f1 drops by sqrt(2) on that slope
    assert b.max_f1(f, 2 * s) == pytest.approx(100.0 / np.sqrt(2), rel=1e-9)
    assert b.max_f1(f, np.full(f.size, 10.0 ** (21 / 20))) == 0.0  # above the 20 dB ceiling
    assert np.all(b.w(f, 50.0) <= b.w(f, 40.0) + 1e-15)  # W does not grow with f1
    for bad, why in (([(1.0, 0.0)], "at least two"), ([(1.0, 0.0), (0.5, 6.0)], "increasing"),
                     ([(0.1, -20.0), (1.0, -3.0)], "pass 0 dB")):  # fmt: skip
        with pytest.raises(ValueError, match=why):
            Bound(tuple(bad))
