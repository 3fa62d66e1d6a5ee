"""The compiled loop against a plain per-sample reference in the stage model's own (physical)
coordinates, with numpy's sin/tanh: the modal plant, the inlined functions and the order of
operations together must reproduce it, nonlinear forces and saturation included."""

import numpy as np
from scipy.signal import sosfilt

from sim_backend.experiment import run_motion
from sim_backend.reference_controllers import pid_lowpass
from sim_backend.stage_model import load_stage
from sim_backend.trajectory import build_task, forward_back


def _reference(stage, desc, r: np.ndarray, u_ff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ideal encoder (no noise, no quantisation), one sample of computation delay."""
    ad, bd, c = stage.zoh
    (fc, vstr, kc, kc3, pitch, ripple, cog, kt0, kslope, fmax, _, _) = stage.nonlinear_vector()
    kp = 2 * np.pi / pitch
    x = np.zeros(11)
    x[0] = x[2] = r[0]
    z = np.zeros((desc.c_pre.shape[0], 2))
    u_prev = 0.0
    y_out, u_out = np.empty(r.size), np.empty(r.size)
    for k in range(r.size):
        y = c @ x
        v, z = sosfilt(desc.c_pre, [r[k] - y], zi=z)  # scipy's biquads, one sample at a time
        u = float(v[0]) + u_ff[k]
        ua = float(np.clip(u_prev, -fmax, fmax))
        u_prev = u
        xrel, vrel = x[0] - x[4], x[1] - x[5]
        ds = (
            -fc * np.tanh(vrel / vstr) - kc * xrel - kc3 * xrel**3
            + ripple * x[10] * np.sin(kp * xrel) + cog * np.sin(2 * kp * xrel)
        )  # fmt: skip
        dk = kt0 * ((1 + kslope * xrel) ** 2 - 1) * (x[0] - x[2])
        x = ad @ x + bd @ np.array([ua, ds, dk])
        y_out[k], u_out[k] = y, u
    return y_out, u_out


def test_compiled_loop_reproduces_the_physical_reference_with_nonlinear_forces():
    stage = load_stage("wb-013")
    desc = pid_lowpass(stage, bandwidth_hz=120.0)
    sig = build_task(forward_back(), stage.fs)
    res = run_motion(stage, desc, sig, repetitions=2, noise=False)
    assert res.ok
    y, u = _reference(stage, desc, res.r, res.u_ff)
    # the run exercises what the reference computes: friction saturated and not, ripple
    assert np.max(np.abs(np.diff(res.y))) * stage.fs > 0.1  # m/s: a real move
    np.testing.assert_allclose(res.y, y, rtol=0, atol=1e-12)  # m, on a 2 mm move
    np.testing.assert_allclose(res.u, u, rtol=0, atol=1e-6 * np.max(np.abs(u)))
