"""GFBI controllers (seed 002 §3): structure, what the simulated drive executes, HOSIDFs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal as sps

from hal.backends.sim import to_description
from optimizer.describing import hosidf as hs
from optimizer.describing.hosidf import gfore_hosidf
from optimizer.families.base import ControllerError
from optimizer.families.gfbi import GfbiFamily, gfore_discrete, gfore_discrete_frf
from optimizer.families.industrial import IndustrialFamily
from sim_backend.runtime import run_controller

FS = 10_000.0
# kp, fi, fd, ft, notch 1 (fz, zeta_z, fp, zeta_p), notch 2, gamma, fc
THETA = np.array(
    [3e5, 15.0, 50.0, 600.0, 900.0, 0.05, 1000.0, 0.3, 2500.0, 0.1, 2600.0, 0.4, 0.2, 60.0]
)


def _tustin_s(f_hz: np.ndarray) -> np.ndarray:
    """``s`` of the bilinear map at ``z = exp(j 2 pi f / fs)``."""
    return 2j * FS * np.tan(np.pi * f_hz / FS)


@pytest.mark.parametrize("sequence", ["serial", "parallel"])
def test_integrator_limit_is_the_reference_controller(sequence: str) -> None:
    """``C_PI R -> 1/s`` turns both sequences into the linear controller of Fig. 3-1 (the
    bilinear map is a ring homomorphism, so this holds exactly for the discrete parts)."""
    fam = GfbiFamily(FS, sequence, n_notches=2)
    f = np.geomspace(1.0, 4900.0, 300)
    p = fam.parts_response(THETA, f)
    wc = 2 * np.pi * THETA[-1]
    linear_limit = p["post"][0] * wc / (_tustin_s(f) + wc) + p["par"][0]
    ref = IndustrialFamily(FS, 2).frequency_response(THETA[:12], f)[0]
    np.testing.assert_allclose(linear_limit, ref, rtol=1e-9)


def test_gfore_discrete_is_scipy_bilinear() -> None:
    wr = 2 * np.pi * 80.0
    ad, bd, cd, dd, _ = sps.cont2discrete(
        tuple(np.array([[v]]) for v in (-wr, wr, 1.0, 0.0)), 1 / FS, "bilinear"
    )
    got = gfore_discrete(np.array([wr]), FS)
    np.testing.assert_allclose([g[0] for g in got], [ad[0, 0], bd[0, 0], cd[0, 0], dd[0, 0]])
    f = np.array([10.0, 300.0])
    _, h = sps.dfreqresp(sps.dlti(ad, bd, cd, dd, dt=1 / FS), 2 * np.pi * f / FS)
    np.testing.assert_allclose(gfore_discrete_frf(np.array([wr]), f, FS)[0], np.ravel(h))


def test_closed_form_gfore_hosidf_matches_the_general_formula() -> None:
    w = np.geomspace(5.0, 2e4, 40)
    for wr, g in ((300.0, 0.0), (50.0, 0.6), (900.0, -0.4)):
        ref = hs.hosidf(hs.gfore(wr, g), w, 9)
        got = gfore_hosidf(np.array([wr]), np.array([g]), w, 9)[0]
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-14)


def _reference_run(fam: GfbiFamily, theta: np.ndarray, e: np.ndarray) -> np.ndarray:
    """The generalised form written out independently: scipy ``sosfilt`` for the linear parts,
    the seed's discrete GFORE (eq. 4-1, reset when ``e_k e_{k-1} <= 0``) as a Python loop."""
    s = fam.gfbi_sections(fam.validate_theta(theta))
    a, b, c, d = (float(x[0]) for x in gfore_discrete(s.omega_r, FS))
    x, prev, w = 0.0, 0.0, np.empty_like(e)
    for k, ek in enumerate(e):
        if ek * prev <= 0.0:
            x *= s.gamma[0]
        w[k] = c * x + d * ek
        x = a * x + b * ek
        prev = ek
    return sps.sosfilt(s.post[0], w) + sps.sosfilt(s.par[0], e)


@pytest.mark.parametrize("sequence", ["serial", "parallel"])
def test_simulated_drive_executes_the_description_exactly(sequence: str) -> None:
    fam = GfbiFamily(FS, sequence, n_notches=2)
    rng = np.random.default_rng(1)
    k = np.arange(4000)
    e = 1e-6 * np.sin(2 * np.pi * 37.0 * k / FS) + 2e-7 * rng.standard_normal(k.size)
    u = run_controller(to_description(fam.to_description(THETA)), e, FS)
    ref = _reference_run(fam, THETA, e)
    np.testing.assert_allclose(u, ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))


def _harmonics(u: np.ndarray, per: int, n_max: int) -> np.ndarray:
    """Complex ``H`` with ``u ~ sum Im(H_n e^{j n phi})`` over whole periods of ``per`` samples."""
    phi = 2 * np.pi * np.arange(u.size) / per
    n = np.arange(1, n_max + 1)[:, None]
    return 1j * 2.0 * np.mean(u * np.exp(-1j * n * phi), axis=-1)


@pytest.mark.parametrize("sequence", ["serial", "parallel"])
def test_steady_state_output_matches_base_linear_and_hosidf(sequence: str) -> None:
    """gamma = 1 (no reset) gives exactly the base linear system's response; a resetting GFBI's
    harmonics follow ``C_post H_n + C_par`` (continuous HOSIDFs, discrete linear parts)."""
    fam = GfbiFamily(FS, sequence, n_notches=2)
    per = 200  # 50 Hz, whole periods
    f0 = FS / per
    k = np.arange(60 * per)
    e = np.sin(2 * np.pi * k / per)
    lin = THETA.copy()
    lin[fam.i_gamma] = 1.0
    fam1 = GfbiFamily(FS, sequence, n_notches=2, upper=np.r_[fam.upper[:-2], 1.0, fam.upper[-1]])
    u = run_controller(to_description(fam1.to_description(lin)), e, FS)[-20 * per :]
    h = _harmonics(u, per, 1)[0]
    assert h == pytest.approx(fam1.frequency_response(lin, np.array([f0]))[0, 0], rel=1e-6)

    u = run_controller(to_description(fam.to_description(THETA)), e, FS)[-20 * per :]
    got = _harmonics(u, per, 5)
    p = fam.parts_response(THETA, f0 * np.arange(1, 6))
    hn = gfore_hosidf(p["omega_r"], p["gamma"], np.array([2 * np.pi * f0]), 5)[0, :, 0]
    want = p["post"][0] * hn
    want[0] += p["par"][0, 0]
    assert abs(got[0] / want[0] - 1) < 0.02
    assert abs(got[2] - want[2]) < 0.05 * abs(want[2])
    assert abs(got[1]) < 1e-3 * abs(got[0])  # (almost) no even harmonics


def test_bad_settings_name_the_field() -> None:
    with pytest.raises(ControllerError, match="sequence"):
        GfbiFamily(FS, "ring")  # type: ignore[arg-type]
    fam = GfbiFamily(FS, "serial")
    bad = THETA.copy()
    bad[fam.i_gamma] = 0.95
    with pytest.raises(ControllerError, match="theta.gamma"):
        fam.to_description(bad)
    with pytest.raises(ControllerError, match="lower.gamma"):
        GfbiFamily(FS, lower=np.r_[fam.lower[:-2], -1.0, 1.0])
