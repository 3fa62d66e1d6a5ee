"""The low-frequency box of a measured FRF: contains the true plant, and its |S| bound is the
worst case over the box (issue 15)."""

from __future__ import annotations

import numpy as np

from optimizer.families.pid import PidFamily
from optimizer.feasibility.checkers import check_family
from optimizer.feasibility.low_frequency import (
    fit_low_frequency,
    low_end_sensitivity,
    low_grid,
)
from optimizer.feasibility.nyquist import nyquist_test
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.feasibility.uncertainty import plant_set
from optimizer.frf_data import Frd
from sim_backend.stage_model import load_stage


def _msd(f: np.ndarray, m: float, c: float, k: float) -> np.ndarray:
    w = 2 * np.pi * f
    return 1.0 / (k + 1j * c * w - m * w**2)


def test_box_contains_the_true_rigid_body_and_reports_its_type() -> None:
    f = np.geomspace(10.0, 1000.0, 120)
    rng = np.random.default_rng(3)
    for m, c, k, kind in ((1.5, 4.4, 0.0, "1 integrator"), (1.5, 0.0, 0.0, "2 integrators"),
                          (1.5, 30.0, 3000.0, "no integrator")):  # fmt: skip
        p = _msd(f, m, c, k)
        # a 1 % disk, the measurement off-centre inside it
        noise = (
            0.01 * np.abs(p) * rng.uniform(0, 0.9, f.size) * np.exp(2j * np.pi * rng.random(f.size))
        )
        model = fit_low_frequency(Frd(f, p + noise), 0.01 * np.abs(p))
        assert model.consistent
        assert model.mass_kg[0] <= m <= model.mass_kg[1]
        assert model.damping_n_s_per_m[0] <= c <= model.damping_n_s_per_m[1]
        assert model.stiffness_n_per_m[0] <= k <= model.stiffness_n_per_m[1]
        # the model error allowed grows like (f / f_1)^2 over the fit band (the frame's
        # compliance), so the mass is pinned mostly by the lowest lines: within 30 %
        assert model.mass_kg[1] - model.mass_kg[0] < 0.3 * m
        assert model.plant_type().startswith(kind), model.plant_type()


def test_low_end_sensitivity_is_the_worst_case_over_the_box() -> None:
    f = np.geomspace(10.0, 1000.0, 120)
    p = _msd(f, 1.5, 4.4, 0.0)
    model = fit_low_frequency(Frd(f, p), 0.05 * np.abs(p))
    fam = PidFamily(lower=np.array([1e3, 1e3, 10.0, 100.0]), upper=np.array([1e7, 1e9, 2e4, 4e3]))
    theta = np.array([[3e3, 2e4, 150.0, 500.0], [2e4, 1e5, 100.0, 300.0], [1e5, 3e6, 500, 1e3]])
    fl = low_grid(10.0)[-60:]
    bound = low_end_sensitivity(model, fl, fam.frequency_response(theta, fl))
    # sample the box (grown by the model error) densely: no member exceeds the bound
    (m0, m1), (c0, c1), (k0, k1) = model.mass_kg, model.damping_n_s_per_m, model.stiffness_n_per_m
    worst = np.zeros_like(bound)
    for m in np.linspace(m0, m1, 7):
        for c in np.linspace(c0, c1, 7):
            for k in np.linspace(k0, k1, 7):
                s = 1 / np.abs(1 + fam.frequency_response(theta, fl) * _msd(fl, m, c, k))
                worst = np.maximum(worst, s)
    assert np.all(worst <= bound * (1 + 1e-9))
    finite = np.isfinite(bound)
    assert np.all(bound[finite] <= 1.5 * worst[finite] + 0.5)  # tight, not just safe


def test_low_gain_loops_that_the_ray_rule_accepts_unstable_are_rejected() -> None:
    """Issue 15's finding on the exact FRF from 10 Hz: loops crossing over below the lowest line
    (kp ~ 1e3 N/m) that the former ray closure judged stable are unstable; the certificate
    rejects every unstable one."""
    from hal.backends.sim import to_description

    stage = load_stage("wb-ref")
    f = np.geomspace(10.0, 4000.0, 400)
    plant = Frd(f, stage.true_frf(f))
    fam = PidFamily(lower=np.array([500.0, 1e3, 80.0, 300.0]),
                    upper=np.array([5e3, 3e5, 300.0, 3000.0]))  # fmt: skip
    theta = fam.from_unit(np.random.default_rng(0).random((300, 4)))
    truth = np.array([stage.is_closed_loop_stable(to_description(fam.to_description(t)))
                      for t in theta])  # fmt: skip
    ray = nyquist_test(plant * fam.frequency_response(theta, f), 1 + 1)
    assert np.sum(ray.stable & ~truth) >= 3  # the unsound closure the issue reports
    rep = check_family(plant, fam, theta, FeasibilitySpec(modulus_margin_db=None),
                       plant_set(plant))  # fmt: skip
    assert not np.any(rep.feasible & ~truth)
    assert np.sum(rep.feasible & truth) >= 0.3 * np.sum(truth)
    lows = [r for r, t in zip(rep.reasons, truth, strict=True) if not t and r]
    assert any("below 10 Hz" in r[0] or "unstable" in r[0] for r in lows)


def test_low_end_min_real_is_the_least_over_the_box() -> None:
    """``min Re(a / (1/P + C))`` over the box (the HIGS low-end bound, with a real gain error)
    is never above a dense sample of the box's plants and close to it."""
    from optimizer.feasibility.low_frequency import low_end_min_real

    f = np.geomspace(10.0, 1000.0, 120)
    p = _msd(f, 1.5, 4.4, 0.0)
    model = fit_low_frequency(Frd(f, p), 0.05 * np.abs(p))
    fam = PidFamily(lower=np.array([1e3, 1e3, 10.0, 100.0]), upper=np.array([1e7, 1e9, 2e4, 4e3]))
    theta = np.array([[3e4, 2e5, 150.0, 500.0], [2e5, 1e6, 300.0, 800.0]])
    fl = low_grid(10.0)[-80:]
    c = fam.frequency_response(theta, fl)
    a = c * (2e3 / (1j * 2 * np.pi * fl))  # an integrator in front, as the HIGS's R C_par
    for gain_error in (0.0, 1.0 / 3.0):
        bound = low_end_min_real(model, fl, c, a, gain_error=gain_error)
        (m0, m1), (c0, c1), (k0, k1) = (model.mass_kg, model.damping_n_s_per_m,
                                        model.stiffness_n_per_m)  # fmt: skip
        least = np.full(bound.shape, np.inf)
        for m in np.linspace(m0, m1, 6):
            for cc in np.linspace(c0, c1, 6):
                for k in np.linspace(k0, k1, 6):
                    for g in (1 - gain_error, 1.0, 1 + gain_error):
                        x = 1.0 / (g * _msd(fl, m, cc, k))
                        least = np.minimum(least, np.real(a / (x + c)))
        assert np.all(bound <= least + 1e-9 * np.abs(least))
        # tight: the box grown by the model error (2 % + w tau) is only a little larger than
        # the sample (median gap 10 % of the value)
        assert np.median((least - bound) / np.abs(least)) < 0.1
