"""CgLp feedback (seed 004 §3): its HOSIDFs against the general matrix formula and against the
drive's reset runtime, its loop predictions on known answers, and the certificate against the
true closed-loop eigenvalues of the simulated stage."""

from __future__ import annotations

import numpy as np
import pytest

from hal.backends.sim import to_description
from hal.messages import ControllerMsg
from optimizer.describing.cglp_loop import CglpLoop
from optimizer.describing.hosidf import ResetElement, hosidf
from optimizer.families.cglp import CglpFamily
from optimizer.feasibility.cglp_certificate import certify_cglp
from optimizer.frf_data import Frd
from sim_backend.runtime import run_controller
from sim_backend.stage_model import load_stage

FS = 10_000.0


def _theta(fam: CglpFamily, gamma: float = 0.3) -> np.ndarray:
    th = np.array([150.0, 0.1, 0.33, 3.0, 10.0, gamma, 0.6, 5.0, 30.0, 2.0, 0.3])
    return th[: fam.dim]


def test_hosidfs_equal_the_matrix_formula() -> None:
    fam = CglpFamily(FS, 1.5, reset=True, shape_boxes_hz=((20.0, 40.0),))
    th = _theta(fam)[None, :]
    rp = fam.reset_params(th)
    wr, g, c, d = (float(rp[k][0]) for k in ("omega_r", "gamma", "c_r", "d_r"))
    w = 2 * np.pi * np.geomspace(5.0, 2000.0, 40)
    ref = hosidf(ResetElement.of([[-wr]], [[wr]], [[c]], [[d]], [[g]]), w, 7)
    np.testing.assert_allclose(fam.hosidf(th, w, 7)[0], ref, rtol=1e-10, atol=1e-12)


def test_sidf_and_third_harmonic_match_the_drive_runtime() -> None:
    """A sine through the reset lag-lead the drive executes (Tustin at 10 kHz): its steady
    first and third harmonics are the continuous H_1, H_3 to within the discretisation."""
    fam = CglpFamily(FS, 1.5, reset=True)
    th = _theta(fam, gamma=-0.2)
    msg = fam.to_description(th)
    reset_only = ControllerMsg(fs_hz=FS, nonlinear=msg.nonlinear)
    f0 = 50.0
    n_per = int(FS / f0)
    t = np.arange(40 * n_per) / FS
    u = run_controller(to_description(reset_only), np.sin(2 * np.pi * f0 * t), FS)
    last = u[-10 * n_per :]
    ph = np.exp(-2j * np.pi * f0 * t[-10 * n_per :])
    h = fam.hosidf(th[None, :], np.array([2 * np.pi * f0]), 3)[0, :, 0]
    got1 = 2j * np.mean(last * ph)  # sin input: u = Im(H e^{j w t}) -> 2j <u e^{-jwt}> = H
    got3 = 2j * np.mean(last * ph**3)
    assert abs(got1 / h[0] - 1) < 0.01
    assert abs(h[2]) > 0.02 and abs(got3 - h[2]) < 0.05 * abs(h[2])


@pytest.fixture(scope="module")
def wb_ref() -> tuple[object, Frd]:
    st = load_stage("wb-ref")
    f = np.geomspace(1.0, 4900.0, 600)
    return st, Frd(f, st.true_frf(f))


def test_loop_predictions_known_answers(wb_ref) -> None:
    _, plant = wb_ref
    lin = CglpFamily(FS, 1.5, reset=False)
    th = _theta(lin)[None, :]
    loop = CglpLoop(lin, plant)
    exact = 1 / (1 + loop.p * lin.frequency_response(th, loop.f_hz))
    np.testing.assert_allclose(loop.s_pseudo(th), np.abs(exact), rtol=1e-12)
    # gamma = 1: the state never jumps, so both predictions are the base loop, which is the
    # linear loop times the CgLp's lead-lag over its lag-lead: the linear loop, up to the
    # Tustin warping of the discrete lead-lag against the continuous element (1 % at 2 kHz)
    cg = CglpFamily(FS, 1.5, reset=True)
    cg.upper[cg.i_gamma] = 1.0
    th1 = _theta(cg, gamma=1.0)[None, :]
    cl = CglpLoop(cg, plant)
    np.testing.assert_allclose(np.abs(cl.s_sidf(th1)), np.abs(exact), rtol=0.02)
    np.testing.assert_allclose(cl.s_pseudo(th1), np.abs(cl.s_sidf(th1)), rtol=1e-9)
    # a real reset: the harmonics change the predicted error where the loop is active
    th0 = _theta(cg, gamma=0.0)[None, :]
    rel = cl.s_pseudo(th0) / np.abs(cl.s_sidf(th0)) - 1
    assert np.max(np.abs(rel)) > 0.05


def test_certificate_never_accepts_an_unstable_linear_loop(wb_ref) -> None:
    st, plant = wb_ref
    fam = CglpFamily(FS, 1.5, reset=False)
    rng = np.random.default_rng(3)
    th = fam.from_unit(rng.random((60, fam.dim)))
    th = th[fam.corner_problems(th) == 0]
    cert = certify_cglp(fam, th, plant)
    from hal.backends.sim import to_description as desc_of

    truth = np.array([st.is_closed_loop_stable(desc_of(fam.to_description(t))) for t in th])
    assert truth.any() and (~truth).any()  # the sample holds both kinds
    assert not np.any(cert.certified & ~truth)
    assert np.mean(cert.certified[truth]) > 0.8  # and it is not a blanket refusal
