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
