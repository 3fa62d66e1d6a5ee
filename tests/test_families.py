"""Controller families: discrete response = what the description executes; formulas of the seeds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from hal.backends.sim import to_description
from optimizer.families.base import ControllerError
from optimizer.families.industrial import IndustrialFamily
from optimizer.families.pid import PidFamily, textbook_theta
from sim_backend.controller import validate

FS = 10_000.0
F = np.geomspace(1.0, 4990.0, 300)


def _random(fam, n: int, seed: int) -> np.ndarray:
    return fam.from_unit(np.random.default_rng(seed).random((n, fam.dim)))


@pytest.mark.parametrize(
    "fam", [PidFamily(FS), IndustrialFamily(FS, n_notches=0), IndustrialFamily(FS, n_notches=2)]
)
def test_frequency_response_equals_freqz_of_description(fam) -> None:
    theta = _random(fam, 20, 1)
    resp = fam.frequency_response(theta, F)
    assert resp.shape == (20, F.size)
    for i, t in enumerate(theta):
        desc = to_description(fam.to_description(t, FS))
        validate(desc, FS)
        _, h_pre = signal.sosfreqz(desc.c_pre, worN=F, fs=FS)
        _, h_post = signal.sosfreqz(desc.c_post, worN=F, fs=FS)
        _, h_par = signal.sosfreqz(desc.c_par, worN=F, fs=FS)
        ref = h_pre * h_post + h_par
        np.testing.assert_allclose(resp[i], ref, rtol=1e-9, atol=0)


def test_pid_matches_seed_formula_at_low_frequency_and_has_integrator_at_z1() -> None:
    fam = PidFamily(FS)
    theta = _random(fam, 10, 2)
    f_low = np.geomspace(1.0, 50.0, 20)  # Tustin warping negligible well below fs
    resp = fam.frequency_response(theta, f_low)
    for i, (kp, ki, kd, f) in enumerate(theta):
        wf = 2 * np.pi * f
        _, h = signal.freqs([wf * kd, wf * kp, wf * ki], [1.0, wf, 0.0], worN=2 * np.pi * f_low)
        np.testing.assert_allclose(resp[i], h, rtol=2e-3)
        den = fam.to_description(theta[i]).c_pre[0, 3:]
        assert np.min(np.abs(np.roots(den) - 1.0)) < 1e-12


def test_tustin_maps_frequencies_by_the_bilinear_warp() -> None:
    """Plain Tustin: the continuous response at w_a appears at w_d = 2 fs atan(w_a / (2 fs))."""
    fam = PidFamily(FS)
    t = textbook_theta(1.5, 150.0)
    wa = 2 * np.pi * np.array([500.0, 2000.0, 4000.0])
    fd = 2 * FS * np.arctan(wa / (2 * FS)) / (2 * np.pi)
    kp, ki, kd, f = t
    wf = 2 * np.pi * f
    _, h = signal.freqs([wf * kd, wf * kp, wf * ki], [1.0, wf, 0.0], worN=wa)
    np.testing.assert_allclose(fam.frequency_response(t, fd)[0], h, rtol=1e-9)


def test_industrial_equals_seed_002_serial_form() -> None:
    fam = IndustrialFamily(FS, n_notches=2)
    theta = _random(fam, 8, 3)
    f_low = np.geomspace(1.0, 40.0, 15)
    w = 2 * np.pi * f_low
    resp = fam.frequency_response(theta, f_low)
    for i, t in enumerate(theta):
        kp, wi, wd, wt = t[0], 2 * np.pi * t[1], 2 * np.pi * t[2], 2 * np.pi * t[3]
        # seed 002 eqs. 3-1..3-4: k_P,s (s + w_i)/s (s + k_D)/(s + k_T) prod notch
        k_ps = kp * wt / wd
        num = np.polymul([1.0, wi], [1.0, wd]) * k_ps
        den = np.polymul([1.0, 0.0], [1.0, wt])
        for m in range(2):
            wz, zz, wp, zp = (
                2 * np.pi * t[4 + 4 * m],
                t[5 + 4 * m],
                2 * np.pi * t[6 + 4 * m],
                t[7 + 4 * m],
            )
            km1, bm1, km2, bm2 = wz**2, 2 * zz / wz, wp**2, 2 * zp / wp
            num = np.polymul(num, np.array([1.0, km1 * bm1, km1]) * km2 / km1)
            den = np.polymul(den, [1.0, km2 * bm2, km2])
        _, h = signal.freqs(num, den, worN=w)
        np.testing.assert_allclose(resp[i], h, rtol=2e-3)


def test_textbook_pid_sits_on_the_mass_line() -> None:
    m, fc = 1.5, 200.0
    t = textbook_theta(m, fc)
    kp, ki, kd, f = t
    wc, wf = 2 * np.pi * fc, 2 * np.pi * f
    _, h = signal.freqs([wf * kd, wf * kp, wf * ki], [1.0, wf, 0.0], worN=[wc])
    assert abs(abs(h[0]) - m * wc**2) < 1e-9 * m * wc**2
    fam = PidFamily(FS)
    assert np.all(fam.lower <= t) and np.all(t <= fam.upper)


def test_unit_cube_roundtrip_and_log_scaling() -> None:
    fam = IndustrialFamily(FS, n_notches=1)
    theta = _random(fam, 5, 4)
    np.testing.assert_allclose(fam.from_unit(fam.to_unit(theta)), theta, rtol=1e-12)
    mid = fam.from_unit(np.full(fam.dim, 0.5))
    np.testing.assert_allclose(mid, np.sqrt(fam.lower * fam.upper), rtol=1e-12)


def test_validate_theta_names_the_parameter() -> None:
    fam = PidFamily(FS)
    good = textbook_theta(1.5, 150.0)
    with pytest.raises(ControllerError, match=r"theta\.kd"):
        fam.validate_theta(good * np.array([1, 1, 1e6, 1]))
    with pytest.raises(ControllerError, match=r"theta\.ki"):
        fam.validate_theta(good * np.array([1, np.nan, 1, 1]))
    with pytest.raises(ControllerError, match="theta"):
        fam.validate_theta(np.ones(3))
    with pytest.raises(ControllerError, match="fs"):
        fam.to_description(good, fs=8000.0)
    with pytest.raises(ControllerError, match="upper.f"):
        PidFamily(FS, upper=[1e6, 1e8, 1e3, 6000.0])
    ind = IndustrialFamily(FS, n_notches=1, upper=[3e6, 100, 300, 4000, 6000, 0.5, 4000, 1])
    t = np.array([1e5, 10, 50, 1000, 5500, 0.1, 1000, 0.3])
    with pytest.raises(ControllerError, match=r"theta\.fz1"):
        ind.validate_theta(t)
    with pytest.raises(ControllerError, match="n_notches"):
        IndustrialFamily(FS, n_notches=-1)


def test_every_family_names_the_si_unit_of_each_parameter() -> None:
    from optimizer.baselines.loop_shaping import LoopShapePidFamily
    from optimizer.families.higs import HigsFamily, HigsShapeFamily

    assert PidFamily(1e4).units == ("N/m", "N/(m s)", "N s/m", "Hz")
    assert LoopShapePidFamily(1e4, 1.5).units == ("Hz", "1", "1", "1")
    assert HigsFamily(1e4, parallel_lag=True).units == ("N/m",) + ("Hz",) * 6
    assert HigsShapeFamily(1e4, 1.5).units == ("Hz",) + ("1",) * 6
    notch = IndustrialFamily(1e4, n_notches=1)
    assert dict(zip(notch.names, notch.units, strict=True))["kp"] == "N/m"
    assert all(u for u in notch.units), notch.names  # no parameter without a unit
