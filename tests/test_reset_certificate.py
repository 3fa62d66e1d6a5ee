"""The reset stability-angle certificate: known answers and a small simulated validation."""

from __future__ import annotations

import numpy as np
import pytest

from hal.backends.sim import SimAxis
from hal.messages import ExperimentRequest, MoveMsg, SafetyLimits, TrajectoryMsg
from optimizer.families.gfbi import GfbiFamily
from optimizer.feasibility.reset_angle import (
    CERTIFIED,
    REJECTED,
    UNCERTIFIED,
    angle_margin,
    certify_gfbi,
    reset_checker,
    stability_angles,
)
from optimizer.frf_data import Frd
from optimizer.studies.reset_validation import (
    decays,
    sample_until_certified,
    validate_certificate,
)

F = np.geomspace(0.5, 4900.0, 1500)


def test_angle_margin_needs_one_half_plane_with_rho_positive() -> None:
    assert angle_margin(np.array([10.0, 100.0])) == pytest.approx(90.0)
    # inside (-90, 180) but no common half-plane: the wording of DESIGN.md 5.2 would pass it
    assert angle_margin(np.array([-80.0, 170.0])) < 0
    # one half-plane (around 265 deg), but its normal points down (rho < 0)
    assert angle_margin(np.array([250.0, -80.0])) < 0
    assert angle_margin(np.array([-60.0, 80.0])) == pytest.approx(30.0)


def test_stability_angles_of_a_passive_loop() -> None:
    """No plant (P = 0): M1 = 1, M2 = 0, M3 = R_bl - d -> theta_N = 90 deg where
    Re(R_bl) > 0 (a first-order low-pass), so every normal with beta = 0 works."""
    w = 2 * np.pi * np.geomspace(1, 1e3, 50)
    r_bl = (100.0 / (1j * w + 100.0))[None, :]
    ang = stability_angles(np.zeros((1, 50)), 1.0, 0.0, r_bl, np.zeros(1), np.ones(1))
    np.testing.assert_allclose(ang, 90.0)


@pytest.fixture(scope="module")
def axis() -> SimAxis:
    ax = SimAxis("wb-001")
    ax.configure()
    ax.activate()
    return ax


def test_labels_on_hand_designed_loops(axis: SimAxis) -> None:
    fam = GfbiFamily(axis.info().fs_hz, "parallel")
    plant = Frd(F, axis.stage.true_frf(F))
    m, fb = axis.stage.moving_mass_kg, 150.0
    lin = [m * (2 * np.pi * fb) ** 2 / 3, fb / 10, fb / 3, 3 * fb] + [2000, 0.3, 2000, 0.3] * 2
    th = np.array(
        [
            lin + [0.5, 200.0],  # mild reset, wide margin
            lin[:1] + [50.0, 10.0, 4000.0] + lin[4:] + [0.0, 1.0],  # lead far too low: unstable
            lin + [0.0, 1.0],  # strongest reset of the box: angle test fails
        ]
    )
    cert = certify_gfbi(fam, th, plant)
    assert list(cert.status) == [CERTIFIED, REJECTED, UNCERTIFIED]
    assert cert.margin_deg[0] > 30.0
    v = reset_checker()(plant, fam, th)
    assert list(v.feasible) == [True, False, False]
    assert v.reasons[1][0].startswith("rejected: base linear loop")


def test_no_certified_candidate_diverges_on_the_nonlinear_plant(axis: SimAxis) -> None:
    """Small subset of ``python -m optimizer.studies.reset_validation`` (README figures)."""
    fam = GfbiFamily(axis.info().fs_hz, "serial")
    plant = Frd(F, axis.stage.true_frf(F))
    theta, status = sample_until_certified(fam, plant, 12, seed=3, batch=100)
    traj = TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, move_time_s=0.010, dwell_s=3.0)])
    limits = SafetyLimits(max_abs_u_n=1e5, max_abs_e_m=1e-2)
    count = iter(range(10**6))

    def truth(ctrl) -> bool:
        req = ExperimentRequest(
            experiment_id=f"t-{next(count)}", controller=ctrl, trajectory=traj, channels=["e"],
            noise=False, limits=limits,
        )  # fmt: skip
        res = axis.run_experiment(req)
        _, end_motion, end_dwell = res.segments[0]
        return res.status == "ok" and decays(res.e, int(end_motion), int(end_dwell), floor_m=1e-9)

    keep = np.r_[np.flatnonzero(status == CERTIFIED), np.flatnonzero(status == REJECTED)[:12]]
    val = validate_certificate(fam, theta[keep], status[keep], truth, label="wb-001")
    assert val.count(CERTIFIED) == 12
    assert val.certified_unstable == 0
    assert val.count(REJECTED, False) >= 0.8 * val.count(REJECTED)  # rejected: mostly unstable


def _damped_stage(f_hz: np.ndarray, pole_hz: float = 3.0) -> np.ndarray:
    """1.5 kg with one integrator and a viscous pole at ``pole_hz`` (as the wb stages' guide
    friction, 0.46 Hz there, here higher so that it shows at 10 Hz), a 330/350 Hz stack
    anti-resonance/resonance pair and 150 us delay (m/N)."""
    s = 2j * np.pi * f_hz
    wz, wp, m = 2 * np.pi * 330.0, 2 * np.pi * 350.0, 1.5
    mode = (s**2 / wz**2 + 0.04 * s / wz + 1) / (s**2 / wp**2 + 0.06 * s / wp + 1)
    return np.exp(-s * 150e-6) * mode / (m * s**2 + 2 * np.pi * pole_hz * m * s)


def test_low_end_uses_the_estimated_integrator_count_and_pole() -> None:
    """An FRF from 10 Hz of a one-integrator plant with a 3 Hz pole: the certificate continues
    it below 10 Hz through the estimated low end, and then agrees with the certificate on the
    true plant known down to 1e-5 Hz (where no continuation matters) far better than the former
    double-integrator continuation; nothing it certifies or rejects is judged otherwise there,
    and the plant-set certificate certifies nothing the truth does not."""
    from dataclasses import replace

    from optimizer.feasibility.reset_angle import low_end
    from optimizer.feasibility.reset_plant_set import certify_gfbi_set
    from optimizer.feasibility.uncertainty import plant_set

    f = np.geomspace(10.0, 4000.0, 300)
    meas = Frd(f, _damped_stage(f))
    fd = np.geomspace(1e-5, 4000.0, 3000)
    dense = Frd(fd, _damped_stage(fd))
    low = low_end(meas)
    assert low.integrators == 1 and low.plant_type().startswith("1 integrator + pole at 2.")
    fam = GfbiFamily(10_000.0, "parallel")
    th = fam.from_unit(np.random.default_rng(1).random((400, fam.dim)))
    truth = certify_gfbi(fam, th, dense, low=low_end(dense))
    new = certify_gfbi(fam, th, meas, low=low)
    old = certify_gfbi(fam, th, meas, low=replace(low, consistent=False))  # 2 integrators
    assert np.sum(truth.status == CERTIFIED) > 80 and np.sum(truth.status == REJECTED) > 80
    # certified: the H_beta condition holds on the true plant (margin > 0) and its base loop
    # is stable; rejected: unstable on the true plant too
    cert = new.status == CERTIFIED
    assert np.all(truth.margin_deg[cert] > 0) and not np.any(truth.status[cert] == REJECTED)
    assert np.all(truth.status[new.status == REJECTED] == REJECTED)
    wrong_new = np.sum(new.status != truth.status)
    wrong_old = np.sum(old.status != truth.status)
    assert wrong_new <= 0.1 * th.shape[0] and wrong_new < 0.7 * wrong_old, (wrong_new, wrong_old)
    robust = certify_gfbi_set(fam, th, plant_set(meas))
    assert np.all(truth.status[robust.status == CERTIFIED] == CERTIFIED)
