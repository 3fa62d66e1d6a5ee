"""FBA and LS baselines on the measured wb-ref FRF: feasible by construction, finite settling."""

from __future__ import annotations

import numpy as np
import pytest

from hal.backends.sim import SimAxis
from optimizer.baselines.fba import fba_tune
from optimizer.baselines.loop_shaping import (
    LoopShapePidFamily,
    loop_shaping_tune,
    phase_margin_deg,
)
from optimizer.experiment_client import AxisClient
from optimizer.families.base import ControllerError
from optimizer.families.pid import WIDE_LOWER, WIDE_UPPER, PidFamily, pid_continuous, textbook_theta
from optimizer.feasibility.robustness import check_lti
from optimizer.frf_data import Frd
from optimizer.settling_tuner import SettlingTuner, TunerConfig, estimate_search_box
from optimizer.studies.headline import (
    HeadlineConfig,
    forward_back,
    measure_plant,
)


@pytest.fixture(scope="module")
def setup():
    axis = SimAxis("wb-ref")
    axis.configure()
    axis.activate()
    client = AxisClient(axis)
    cfg = HeadlineConfig()
    plant = measure_plant(client, cfg, "b")
    fs = client.info().fs_hz
    lo, hi = estimate_search_box(
        lambda a, b: PidFamily(fs, lower=a, upper=b), WIDE_LOWER, WIDE_UPPER, plant, cfg.spec,
        n_samples=4096,
    )  # fmt: skip
    return client, plant, PidFamily(fs, lower=lo, upper=hi), cfg


def _feasible(plant, family, theta, spec) -> bool:
    f = plant.frequencies_hz
    c = family.frequency_response(theta[None], f)
    return bool(check_lti(plant, Frd(f, c), spec, family.integrators).feasible[0])


def test_phase_margin_known_answer():
    f = np.geomspace(10.0, 1000.0, 200)
    # |L| = (100/f)^2, phase -135 deg everywhere: one crossing at 100 Hz with 45 deg margin
    loop = (100.0 / f) ** 2 * np.exp(-1j * np.radians(135.0))
    assert phase_margin_deg(loop[None])[0] == pytest.approx(45.0, abs=1e-9)
    assert np.isnan(phase_margin_deg((0.5 * np.ones(5))[None])[0])


def test_baselines_are_feasible_and_settle(setup):
    client, plant, family, cfg = setup
    fba = fba_tune(family, plant, cfg.spec, n_random=2048, rounds=3, n_local=256)
    ls = loop_shaping_tune(family, plant, cfg.spec)
    assert _feasible(plant, family, fba.theta, cfg.spec)
    assert _feasible(plant, family, ls.theta, cfg.spec)
    assert ls.phase_margin_deg >= 35.0 and 20.0 <= ls.crossover_hz <= 1000.0
    # LS's controller lies in the same box and is feasible, so FBA's maximum is at least as high
    c_ls = family.frequency_response(ls.theta[None], plant.frequencies_hz[:1])
    assert fba.low_freq_gain >= np.abs(c_ls[0, 0])
    np.testing.assert_allclose(
        fba.low_freq_gain,
        np.abs(family.frequency_response(fba.theta[None], plant.frequencies_hz[:1])[0, 0]),
    )
    tuner = SettlingTuner(
        client, family, plant, forward_back(cfg),
        cfg.spec, TunerConfig(max_experiments=2, ff_gains=(0, 0, 1.44, 0, 0)),
    )  # fmt: skip
    for theta in (fba.theta, ls.theta):
        m = tuner.measure(theta)  # raises unless the tuner's certificate accepts it too
        assert m.status == "ok" and np.isfinite(m.settling_time_s)
        # both settle: inside the bound by the end of the window, or within 1.5x of it (the
        # robust |S| bound of issue 15 moves LS to a lower crossover, which settles in
        # ~80 ms, README; its error is still ~1.3 e_b at 100 ms)
        assert m.j_profile[-1] <= 1.5 * cfg.e_b_m


def test_ls_is_the_highest_accepted_crossover(setup):
    _, plant, family, cfg = setup
    ls = loop_shaping_tune(family, plant, cfg.spec)
    lower = loop_shaping_tune(family, plant, cfg.spec, f_max_hz=ls.crossover_hz * 0.8)
    assert lower.crossover_hz < ls.crossover_hz
    with pytest.raises(ValueError, match="^f_min_hz/f_max_hz"):
        loop_shaping_tune(family, plant, cfg.spec, f_min_hz=1e5, f_max_hz=2e5)


def test_loop_shape_family_is_the_pid_in_other_coordinates():
    fs, m = 10_000.0, 1.44
    fam = LoopShapePidFamily(fs, m)
    # the textbook placement (zeros at fc/10 and fc/3, low-pass at 5 fc) is one point of it
    theta = np.array([[150.0, 0.1, 1.0 / 3.0, 5.0], [80.0, 0.02, 0.7, 9.0]])
    pid = fam.pid_theta(theta)
    np.testing.assert_allclose(pid[0], textbook_theta(m, 150.0), rtol=1e-12)
    # the continuous design sits on the mass line at fc: |C(j w_c)| = m w_c^2
    num, den = pid_continuous(pid)
    s = 2j * np.pi * theta[:, 0]
    c = (num[:, 0] * s**2 + num[:, 1] * s + num[:, 2]) / (den[:, 0] * s**2 + den[:, 1] * s)
    np.testing.assert_allclose(np.abs(c), m * (2 * np.pi * theta[:, 0]) ** 2, rtol=1e-12)
    # and the drive gets exactly the PidFamily sections of those gains
    wide = PidFamily(fs, lower=pid.min(0) / 2, upper=pid.max(0) * 2)
    np.testing.assert_array_equal(fam.to_description(theta[1]).c_pre,
                                  wide.to_description(pid[1]).c_pre)  # fmt: skip
    f = np.geomspace(5.0, 4000.0, 50)
    np.testing.assert_allclose(fam.frequency_response(theta, f), wide.frequency_response(pid, f))
    with pytest.raises(ControllerError, match="^mass_kg"):
        LoopShapePidFamily(fs, 0.0)
    with pytest.raises(ControllerError, match="^upper"):
        LoopShapePidFamily(fs, m, upper=np.array([400.0, 1.0, 2.0, 16.0]))


def test_loop_shape_box_holds_more_feasible_controllers(setup):
    """Same stable, robust PIDs, better conditioned: a larger feasible share of the box."""
    _, plant, pid_family, cfg = setup
    f = plant.frequencies_hz

    def share(fam) -> float:
        u = np.random.default_rng(0).random((2048, 4))
        c = fam.frequency_response(fam.from_unit(u), f)
        return float(check_lti(plant, Frd(f, c), cfg.spec, fam.integrators).feasible.mean())

    shape_family = LoopShapePidFamily(pid_family.fs, 1.44)
    assert share(shape_family) > 2.0 * share(pid_family)
