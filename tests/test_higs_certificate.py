"""HIGS family (seed 001) and its FRF circle certificate, validated against time-domain runs."""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.signal import sosfreqz

from hal.backends.sim import to_description
from optimizer.describing.higs_df import higs_df
from optimizer.families.base import ControllerError
from optimizer.families.higs import HigsFamily, HigsParts, HigsShapeFamily, LeadLagPiFamily
from optimizer.feasibility.circle import (
    CircleOptions,
    certify_family,
    higs_certificate,
)
from optimizer.feasibility.nyquist import Reason
from optimizer.frf_data import Frd
from optimizer.studies.higs_validation import (
    decays,
    sample_until_certified,
    validate_certificate,
)
from sim_backend.controller import validate
from sim_backend.experiment import SafetyLimits, run_injection, run_motion
from sim_backend.stage_model import load_stage
from sim_backend.trajectory import Move, Task, build_task

FS = 10_000.0
THETA = np.array([3e5, 40.0, 600.0, 30.0, 40.0, 300.0])
THETA_P = np.append(THETA, 20.0)  # with the parallel lag f_p = 20 Hz
GRID = np.geomspace(0.5, 4900.0, 1500)


# ---------------------------------------------------------------------------- family


@pytest.mark.parametrize("parallel_lag", [False, True])
def test_family_parts_match_sosfreqz_of_the_description(parallel_lag: bool) -> None:
    fam = HigsFamily(FS, parallel_lag=parallel_lag)
    th = THETA_P if parallel_lag else THETA
    f = np.geomspace(1.0, 4000.0, 50)
    parts = fam.linear_parts(th, f)
    msg = fam.to_description(th)
    assert msg.nonlinear.kind == "higs"
    assert msg.nonlinear.params.k_h == 1.0
    assert msg.nonlinear.params.omega_h_rad_s == pytest.approx(2 * np.pi * th[3])
    for name in ("pre", "post", "par"):
        _, h = sosfreqz(getattr(msg, f"c_{name}"), worN=f, fs=FS)
        np.testing.assert_allclose(getattr(parts, name)[0], h, rtol=1e-10)
    # the description is executable by the simulator and the runtime accepts it
    validate(to_description(msg), FS)


def test_family_continuous_shape_at_low_frequency() -> None:
    # below every corner: C_pre, F -> 1, C_par -> k, C_post -> k omega_i / (j omega)
    fam = HigsFamily(FS)
    f = np.array([0.05])
    p = fam.linear_parts(THETA, f)
    w = 2 * np.pi * f
    np.testing.assert_allclose(p.pre[0], 1.0, rtol=1e-2)
    np.testing.assert_allclose(p.par[0], THETA[0], rtol=1e-2)
    np.testing.assert_allclose(p.post[0], THETA[0] * 2 * np.pi * THETA[4] / (1j * w), rtol=1e-2)


def test_parallel_lag_is_an_integrator_above_its_leak_and_finite_at_dc() -> None:
    # C_par = C_ll (s + eps + w_p) / (s + eps), eps = 2 pi 0.5 Hz: ~ k (1 + w_p/s) between eps
    # and the lead, k (1 + w_p/eps) at DC; C_pre, C_post as without it
    fam, base = HigsFamily(FS, parallel_lag=True), HigsFamily(FS)
    f = np.array([0.001, 5.0])
    p, q = fam.linear_parts(THETA_P, f), base.linear_parts(THETA, f)
    np.testing.assert_allclose(p.pre, q.pre, rtol=1e-12)
    np.testing.assert_allclose(p.post, q.post, rtol=1e-12)
    w, wp, eps = 2 * np.pi * f[1], 2 * np.pi * 20.0, 2 * np.pi * 0.5
    np.testing.assert_allclose(p.par[0, 0], THETA[0] * (1 + wp / eps), rtol=1e-2)
    np.testing.assert_allclose(p.par[0, 1], q.par[0, 1] * (1 + wp / (1j * w + eps)), rtol=1e-3)


def test_shape_family_is_the_raw_family_on_the_mass_line() -> None:
    m = 1.5
    fam = HigsShapeFamily(FS, m)
    th = np.array([200.0, 0.3, 7.0, 0.9, 0.1, 0.2, 0.4])
    raw = fam.raw_theta(th)[0]
    np.testing.assert_allclose(raw[1:], th[1:] * 200.0)
    wc = 2 * np.pi * 200.0
    c_ll = raw[0] * (1 + 1j * wc / (2 * np.pi * raw[1])) / (1 + 1j * wc / (2 * np.pi * raw[2]))
    assert abs(c_ll) == pytest.approx(m * wc**2, rel=1e-12)
    a = fam.to_description(th)
    b = HigsFamily(FS, parallel_lag=True, upper=raw * 2).to_description(raw)
    for name in ("c_pre", "c_post", "c_par"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.nonlinear.params == b.nonlinear.params


def test_describing_response_is_parts_times_higs_df() -> None:
    fam = HigsFamily(FS)
    th = np.vstack([THETA, THETA * [2, 1, 1, 0.5, 1, 2]])
    f = np.geomspace(1.0, 3000.0, 40)
    p = fam.linear_parts(th, f)
    got = fam.describing_response(th, f)
    for i in range(2):
        d = higs_df(2 * np.pi * f, p.omega_h[i], 1.0)
        np.testing.assert_allclose(got[i], p.par[i] + p.pre[i] * d * p.post[i], rtol=1e-12)
    # the FBA sees the DF response through the ControllerFamily interface
    np.testing.assert_allclose(fam.frequency_response(th, f), got)


def test_integrator_element_has_38_deg_lag_and_integrator_magnitude() -> None:
    # seed 001 §2.1: C_m · HIGS · omega_i/s ~ omega_i/s in magnitude, -38 deg above omega_h
    fam = HigsFamily(FS, lifting=False, lift_zero_hz=4900.0)
    th = np.array([1e5, 40.0, 600.0, 5.0, 40.0])
    f = np.array([100.0])
    p = fam.linear_parts(th, f)
    d = higs_df(2 * np.pi * f, p.omega_h[0], 1.0)
    element = p.pre[0] * d * p.post[0] / p.par[0]
    assert abs(element[0]) == pytest.approx(40.0 / 100.0, rel=0.05)
    # continuous reference: D(w) (1 + j w/omega_z) / (1 + j w/W) / (j w), omega_z = 1.9 omega_h
    w = 2 * np.pi * f[0]
    wz = np.sqrt(1 + 16 / np.pi**2) * p.omega_h[0]
    ref = d[0] * (1 + 1j * w / wz) / (1 + 1j * w / (2 * np.pi * 4900.0)) / (1j * w)
    assert np.degrees(np.angle(element[0])) == pytest.approx(np.degrees(np.angle(ref)), abs=0.5)
    assert -45.0 < np.degrees(np.angle(element[0])) < -38.0  # far from the integrator's -90


def test_linear_family_matches_seed_formula_and_sosfreqz() -> None:
    lin = LeadLagPiFamily(FS)
    th = THETA[[0, 1, 2, 4]]
    f = np.geomspace(1.0, 200.0, 20)
    s = 2j * np.pi * f
    wl, wg, wi = 2 * np.pi * th[1:4]
    cont = th[0] * (1 + s / wl) / (1 + s / wg) * (1 + wi / s)
    got = lin.frequency_response(th, f)[0]
    np.testing.assert_allclose(got, cont, rtol=0.02)  # Tustin is close far below fs
    _, h = sosfreqz(lin.to_description(th).c_pre, worN=f, fs=FS)
    np.testing.assert_allclose(got, h, rtol=1e-10)


@pytest.mark.parametrize(
    ("kwargs", "theta", "field"),
    [
        ({}, THETA * [1, 1, 1, 1, 1, 100], "theta.f_lift"),
        ({}, THETA[:5], "theta"),
        ({}, THETA * [1, np.nan, 1, 1, 1, 1], "theta.f_lead"),
        ({"lift_zero_hz": 6000.0}, THETA, "lift_zero_hz"),
        ({"k_h": 0.0}, THETA, "k_h"),
    ],
)
def test_errors_name_the_field(kwargs: dict, theta: np.ndarray, field: str) -> None:
    with pytest.raises(ControllerError) as exc:
        HigsFamily(FS, **kwargs).to_description(theta)
    assert exc.value.field == field


# ---------------------------------------------------------------------------- certificate


def _lag_case(a: float, tau: float, f: np.ndarray) -> tuple[Frd, HigsParts]:
    """``G = a / (1 + j w tau)`` written as parts with ``P = 1``, ``C_par = 0``."""
    w = 2 * np.pi * f
    g = a / (1 + 1j * w * tau)
    one = np.ones((1, f.size), complex)
    return Frd(f, np.ones(f.size)), HigsParts(
        pre=one, post=g[None, :], par=0 * one, omega_h=np.array([10.0]), k_h=1.0
    )


def test_circle_on_first_order_lag_with_known_answer() -> None:
    # Re G = a / (1 + (w tau)^2) >= 0 for a > 0: 1/k_h + Re G > 0 everywhere.
    # For a < 0: 1 + Re G = 0 at w tau = sqrt(-a - 1); the minimum 1 + a sits at w = 0.
    f = np.geomspace(0.1, 1000.0, 4000)
    tau = 1.0 / (2 * np.pi * 10.0)
    plant, parts = _lag_case(-3.0, tau, f)
    cert = higs_certificate(plant, parts, FS, plant_integrators=0, post_integrators=0)
    re = 1.0 + np.real(parts.post[0])
    f_cross = np.sqrt(2.0) / (2 * np.pi * tau)  # = 14.1 Hz
    i = np.searchsorted(f, f_cross)
    assert re[i - 1] < 0 < re[i + 1]
    assert cert.circle_min[0] == pytest.approx(1.0 - 3.0, abs=1e-3)
    assert cert.f_worst_hz[0] == f[0]
    assert any(r.startswith("circle: 1/k_h + Re G = -2") for r in cert.reasons[0])
    assert not cert.certified[0]
    # a > 0 passes the circle test (the low-end -90 deg rule is only for integrating G)
    plant, parts = _lag_case(3.0, tau, f)
    cert = higs_certificate(plant, parts, FS, plant_integrators=0, post_integrators=0)
    assert cert.circle_min[0] == pytest.approx(1.0, abs=1e-3)
    assert not any(r.startswith("circle: 1/k_h") for r in cert.reasons[0])


def test_robust_circle_on_lag_known_answer() -> None:
    # P = 1, C_par = 0: T_par = 0, so the robust value is 1 + Re G - rho |G|;
    # G = a / (1 + j w tau) with a = 3: minimum 1 at high frequency; with a = -0.5 the minimum
    # sits at DC: 1 - 0.5 - rho 0.5
    f = np.geomspace(0.1, 1000.0, 4000)
    tau = 1.0 / (2 * np.pi * 10.0)
    for a, rho, want in ((-0.5, 0.0, 0.5), (-0.5, 0.5, 0.25), (-0.5, 0.9, 0.05)):
        plant, parts = _lag_case(a, tau, f)
        opt = CircleOptions(plant_uncertainty=rho)
        cert = higs_certificate(plant, parts, FS, plant_integrators=0, post_integrators=0,
                                options=opt)  # fmt: skip
        assert cert.circle_min[0] == pytest.approx(want, abs=2e-3)
    with pytest.raises(ValueError, match="plant_uncertainty"):
        CircleOptions(plant_uncertainty=1.0)


@pytest.mark.parametrize("parallel_lag", [False, True])
def test_robust_certificate_certifies_every_plant_in_the_disk(parallel_lag: bool) -> None:
    # certified with rho on P  =>  certified (rho = 0) on P (1 + Delta) for |Delta| <= rho:
    # constant Delta on the disk's rim, and one that turns with frequency
    st = load_stage("wb-ref")
    f = np.geomspace(1.0, 4900.0, 1200)
    plant = Frd(f, st.true_frf(f))
    fam = HigsFamily(FS, parallel_lag=parallel_lag)
    rho = 1.0 / 3.0
    th = sample_until_certified(fam, plant, 40, seed=5, batch=400,
                                options=CircleOptions(plant_uncertainty=rho))  # fmt: skip
    robust = certify_family(fam, th, plant, CircleOptions(plant_uncertainty=rho)).certified
    assert robust.sum() == 40
    nominal = certify_family(fam, th, plant).certified
    assert np.all(nominal[robust])
    assert np.sum(nominal & ~robust) > 0  # the robust certificate is stricter
    deltas = [rho * np.exp(1j * phi) for phi in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    s = 1j * f / 300.0
    deltas.append(rho * (1 - s) / (1 + s))  # stable all-pass: the phase turns with frequency
    for d in deltas:
        pert = Frd(f, plant.response * (1 + 0.999 * d * np.ones_like(f)))
        c = certify_family(fam, th[robust], pert)
        # the sufficient conditions hold on every such plant (the 'necessary' LTI-mode loops
        # are not part of the guarantee: they only label candidates known to fail)
        assert np.all(c.circle_min > 0), c.circle_min
        # P~ C_par: small gain on rho |T_par| < 1; the Nyquist test may find the perturbed
        # curve too close to -1 to decide on this grid, never unstable
        assert not np.any(c.parallel_loop.reason == Reason.UNSTABLE)
        assert np.mean(c.parallel_loop.stable) > 0.9


def test_low_end_extrapolation_accepts_the_lag_and_keeps_the_old_rule_otherwise() -> None:
    # without the parallel lag G -> K/(j w) at f_1 and the low-end rule keeps every candidate
    # the -90 deg asymptote rule certifies; the extra ones are those the old rule's assumed 2
    # plant integrators made undecidable (the stage has one, and a 0.46 Hz viscous pole: the
    # plant set's estimate, issue 15), and they are stable in simulation; with the lag, G at
    # f_1 = 10 Hz has a phase far from -90 deg (the lag path dominates), which the old rule
    # would refuse, but the extrapolated bound is > 0
    st = load_stage("wb-ref")
    f = np.geomspace(10.0, 4000.0, 400)
    plant = Frd(f, st.true_frf(f))
    base = HigsFamily(FS)
    th = base.from_unit(np.random.default_rng(4).random((300, 6)))
    p = base.linear_parts(th, f)
    # the low-end rule alone: the saturation screen (issue 15) looks below f_1 only with sections
    opt = CircleOptions(saturation_sector=0.0)
    old = higs_certificate(plant, p, FS, options=opt)
    new = higs_certificate(plant, p, FS, sections=base.higs_sections(th), options=opt)
    assert np.sum(old.certified) > 5
    assert np.all(new.certified[old.certified])
    extra = np.flatnonzero(new.certified & ~old.certified)
    assert extra.size > 5
    for i in extra:
        assert all("not on the integrator asymptote" in r or "not on the K/(jw)" in r
                   for r in old.reasons[i]), old.reasons[i]  # fmt: skip
    truth = _truth(st)
    assert all(truth(base.to_description(th[i])) for i in extra[:8])
    fam = HigsFamily(FS, parallel_lag=True)
    th_p = np.array([[8.7e5, 71.0, 1400.0, 100.0, 22.4, 46.6, 92.8]])
    cert = certify_family(fam, th_p, plant, opt)
    pp = fam.linear_parts(th_p, f)
    g0 = pp.pre[0, 0] * plant.response[0] * pp.post[0, 0] / (1 + plant.response[0] * pp.par[0, 0])
    assert abs(np.degrees(np.angle(g0)) + 90.0) > 45.0
    assert cert.certified[0], cert.reasons[0]


def test_circle_value_equals_direct_formula_on_stage() -> None:
    st = load_stage("wb-ref")
    plant = Frd(GRID, st.true_frf(GRID))
    fam = HigsFamily(FS)
    th = fam.from_unit(np.random.default_rng(3).random((20, 6)))
    p = fam.linear_parts(th, GRID)
    g = p.pre * plant.response * p.post / (1 + plant.response * p.par)
    direct = np.min(1.0 + np.real(g), axis=1)
    # without the uncertainty allowances the certificate's minimum is the formula itself
    exact = certify_family(fam, th, plant, CircleOptions(uncertainty_factor=0, variance_sigmas=0))
    np.testing.assert_allclose(exact.circle_min, direct, rtol=1e-12, atol=1e-12)
    # with them (the default) it subtracts the interpolation uncertainty
    cert = certify_family(fam, th, plant)
    assert np.all(cert.circle_min <= direct + 1e-12)
    assert np.any(cert.circle_min < direct - 1e-9)


# ---------------------------------------------------------------------------- validation


LIMITS = SafetyLimits(max_abs_error_m=1e-2)


def _truth(stage, window_s: float = 1.5, floor_m: float = 1e-10) -> callable:
    """Stable iff the error dies out after a move and after a 1 N force step (linear plant)."""
    # 1.5 s windows: the slowest certified loops (integrator near 3 Hz) need > 0.5 s to decay.
    # With the parallel lag the HIGS integrator's DC gain is omega_i / (1 + omega_p / eps): the
    # last nanometres creep off with time constants up to ~10 s (measured: monotone decay over
    # 30 s from ~2e-9 m for k = 1.3e4 N/m, f_i = 2.1 Hz, f_p = 60 Hz), so those loops get 30 s
    # windows and a 2 nm rest floor (below the 5 nm
    # encoder quantisation); divergence and limit cycles still fail.
    sig = build_task(Task((Move(1e-3, 0.010, window_s),)), stage.fs)
    n = int(window_s * stage.fs)
    w = np.zeros(n)
    w[100:] = 1.0

    def truth(msg) -> bool:
        desc = to_description(msg)
        # |e| trip at 1 cm, not the 1 mm default: a soft stable loop (k ~ 2e4 N/m) lags the
        # 1 mm move by more than 1 mm and would count as unstable (seen once in 500)
        r = run_motion(stage, desc, sig, noise=False, nonlinear=False, limits=LIMITS)
        end = int(r.segments[0, 1]), int(r.segments[0, 2])
        if not r.ok or not decays(r.e, *end, floor_m=floor_m):
            return False
        d = run_injection(stage, desc, w, noise=False, nonlinear=False)
        return d.ok and decays(d.e, 100, n, floor_m=floor_m)

    return truth


def test_decays_tells_decay_from_limit_cycle_and_divergence() -> None:
    t = np.arange(2000) / FS
    assert decays(np.exp(-t / 0.02) * np.sin(2 * np.pi * 50 * t), 0, t.size)
    assert not decays(1e-6 * np.sin(2 * np.pi * 50 * t), 0, t.size)
    assert not decays(np.exp(t / 0.1) * np.sin(2 * np.pi * 50 * t), 0, t.size)
    assert not decays(np.full(100, np.nan), 0, 100)
    assert not decays(t, 0, t.size)  # drifting away
    assert decays(2e-6 + 1e-6 * np.exp(-t / 0.02), 0, t.size)  # stuck at an offset is at rest


#: certified candidates per machine; the full validation of issue 6 sets HIGS_VALIDATION_N=500
N_CERTIFIED = int(os.environ.get("HIGS_VALIDATION_N", "60"))


@pytest.mark.parametrize(
    ("machine", "parallel_lag"), [("wb-001", False), ("wb-002", False), ("wb-001", True),
                                  ("wb-002", True)],
)  # fmt: skip
def test_no_certified_candidate_is_unstable_in_simulation(machine: str, parallel_lag: bool) -> None:
    st = load_stage(machine)
    # the claim is for the linear plant: no 300 N saturation either (with it, 1 of 500 certified
    # parallel-lag candidates per machine winds up into a limit cycle after the 1 mm move; the
    # certificate does not cover saturation, see README)
    st.params["axis"]["force_limit_n"] = 1e9
    plant = Frd(GRID, st.true_frf(GRID))
    fam = HigsFamily(st.fs, parallel_lag=parallel_lag)
    theta = sample_until_certified(fam, plant, N_CERTIFIED, seed=11, batch=100)
    truth = _truth(st, 30.0, 2e-9) if parallel_lag else _truth(st)
    val = validate_certificate(fam, plant, theta, truth, label=f"{machine} {parallel_lag}")
    s = val.summary()
    print(s)
    assert s["certified"] == N_CERTIFIED
    assert val.certified_unstable == 0, s
    # the check is not vacuous: the sample holds candidates the simulation finds unstable
    assert np.sum(~val.sim_stable) > 0, s
