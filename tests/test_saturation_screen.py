"""The saturation screen of the HIGS certificate (issue 15): its geometry has known answers and
it is what separates the wind-up candidates."""

from __future__ import annotations

import numpy as np

from optimizer.feasibility.circle import distance_to_interval
from optimizer.feasibility.low_frequency import fit_low_frequency, segment_meets_box
from optimizer.feasibility.uncertainty import centred_disk, plant_radius
from optimizer.frf_data import Frd


def test_distance_to_interval_known_answers() -> None:
    pts = np.array([[-3 + 1j, -3 - 1j], [-0.5 + 1j, -0.5 - 1j], [-12 + 0j, -11 + 0j],
                    [-2 + 2j, -1 + 2j]])  # fmt: skip
    d = distance_to_interval(pts, -10.0, -1.0)[:, 0]
    np.testing.assert_allclose(d, [0.0, 0.5, 1.0, 2.0])


def test_segment_meets_box_known_answers() -> None:
    f = np.geomspace(10.0, 40.0, 30)
    w = 2 * np.pi * f
    p = 1.0 / (-1.5 * w**2)
    model = fit_low_frequency(Frd(f, p), 0.01 * np.abs(p))
    w0 = 2 * np.pi * np.array([1.0])
    x = -1.5 * w0**2  # a point of the rectangle at 1 Hz (1/P of the mass)
    inside = segment_meets_box(model, [1.0], np.array([[x - 1j]]), np.array([[x + 1j]]))
    # the box allows springs up to ~1.4 kN/m (1 % disks, 10-40 Hz): 10 kN/m is well outside
    assert model.stiffness_n_per_m[1] < 2e3
    away = segment_meets_box(model, [1.0], np.array([[x + 1e4]]), np.array([[x + 1e4 + 5j]]))
    assert inside[0, 0] and not away[0, 0]


def test_plant_radius_terms() -> None:
    """Known answers of the disk (uncertainty module docstring), 3 sigma, q_max = 2."""
    f = np.array([10.0, 20.0])
    p = Frd(f, np.array([1.0 + 0j, 2.0]), np.array([0.01, 0.04]))
    q = Frd(f, np.array([1.1 + 0j, 2.0]))
    sig3 = 3 * np.array([0.1, 0.2])
    # one FRF: 10 % of the largest |P| within two lines (2 for both) + 3 sigma
    np.testing.assert_allclose(plant_radius(p), 0.1 * 2.0 + sig3)
    # two: centre P + (P - P2) = [0.9, 2], radius |P - P2| + (1 + 2) 3 sigma + 0.5 % of 2
    c, rc = centred_disk(p, q)
    np.testing.assert_allclose(c, [0.9, 2.0])
    np.testing.assert_allclose(rc, [0.1, 0.0] + 3 * sig3 + 0.005 * 2.0)
    # around the measured P: grown by the centre's offset (twice |P - P2| in all)
    np.testing.assert_allclose(plant_radius(p, q), [0.2, 0.0] + 3 * sig3 + 0.005 * 2.0)


def test_the_wind_up_candidate_is_rejected_and_does_wind_up() -> None:
    """The parallel-lag candidate that the nominal certificate accepts on wb-001 and wb-002
    (found by 500 certified samples per machine, raw box) winds up under the 300 N clip after
    a 1 mm move; the saturation screen rejects it, and keeps the jobs'-box controllers."""
    from hal.backends.sim import SimAxis
    from hal.messages import ExperimentRequest, MoveMsg, SafetyLimits, TrajectoryMsg
    from optimizer.families.higs import HigsFamily
    from optimizer.feasibility.circle import CircleOptions, certify_family

    fam = HigsFamily(10_000.0, parallel_lag=True)
    theta = np.array([[1.45067e5, 31.5, 751.5, 13.7, 45.2, 50.4, 71.8]])
    axis = SimAxis("wb-001")
    axis.configure()
    axis.activate()
    try:
        f = np.geomspace(0.5, 4900.0, 1500)
        plant = Frd(f, axis.stage.true_frf(f))
        assert certify_family(fam, theta, plant, CircleOptions(saturation_sector=0.0)).certified[0]
        cert = certify_family(fam, theta, plant)
        assert not cert.certified[0]
        assert any(r.startswith("saturation") for r in cert.reasons[0])
        traj = TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, move_time_s=0.010, dwell_s=2.0)])
        res = axis.run_experiment(ExperimentRequest(
            experiment_id="windup", controller=fam.to_description(theta[0]), trajectory=traj,
            channels=["e"], noise=False, limits=SafetyLimits(max_abs_u_n=1e5, max_abs_e_m=5e-2),
        ))  # fmt: skip
    finally:
        axis.shutdown()
    assert res.status == "ok"
    # still oscillating by millimetres 2 s after the move (a stable loop rests at nanometres)
    assert np.max(np.abs(res.e[-5000:])) > 1e-3
