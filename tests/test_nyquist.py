"""Nyquist test on FRF data vs closed-loop eigenvalues of analytic discrete loops."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer.families.pid import PidFamily, textbook_theta
from optimizer.feasibility.nyquist import Reason, nyquist_test
from optimizer.frf_data import Frd, FrdError
from tests.nyquist_models import (
    MASS,
    closed_loop_unstable_count,
    make_plant,
)

GRID = np.geomspace(1.0, 4990.0, 400)
WIDE = PidFamily(lower=[1.0, 1.0, 1e-3, 300.0], upper=[1e9, 1e12, 1e6, 4000.0])
PLANTS = {
    "nominal": make_plant(),
    "shifted": make_plant(
        modes=((600.0, 0.03, 0.5), (1200.0, 0.02, -0.2), (2800.0, 0.015, 0.3)),
        f_current_hz=2500.0,
        mass=1.7,
    ),
}


def _loop(plant, fam, theta, grid=GRID) -> Frd:
    return Frd(grid, plant.frf(grid)) * fam.frequency_response(theta, grid)


def _truth(plant, fam, theta) -> np.ndarray:
    return np.array([closed_loop_unstable_count(plant, fam.to_description(t).c_pre) for t in theta])


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_random_pids_never_unstable_judged_stable(name: str) -> None:
    plant = PLANTS[name]
    fam = PidFamily()
    theta = fam.from_unit(np.random.default_rng(7).random((200, 4)))
    res = nyquist_test(_loop(plant, fam, theta), n_integrators=3)
    z_true = _truth(plant, fam, theta)
    stable_true = z_true == 0
    assert not np.any(res.stable & ~stable_true), "an unstable loop was judged stable"
    # where the test decides, it counts the unstable closed-loop poles exactly
    np.testing.assert_array_equal(res.closed_loop_unstable[res.decided], z_true[res.decided])
    assert res.decided.mean() > 0.3, "test decides too rarely to be useful"
    assert stable_true.sum() > 20 and (~stable_true).sum() > 20, "sample lacks both classes"
    # robust loops (true |S| < 2 on a dense grid) must not be rejected by the Nyquist test
    dense = np.geomspace(0.5, 4999.0, 20000)
    s_true = np.abs(1.0 / (1.0 + plant.frf(dense) * fam.frequency_response(theta, dense)))
    robust = stable_true & (s_true.max(axis=1) < 2.0)
    false_reject_all = np.mean(~res.stable[stable_true])
    false_reject_robust = np.mean(~res.stable[robust])
    print(
        f"{name}: {stable_true.sum()} truly stable, false rejections {false_reject_all:.1%}; "
        f"{robust.sum()} robust, false rejections {false_reject_robust:.1%}"
    )
    assert robust.sum() > 10
    assert false_reject_robust <= 0.05


def test_known_stable_textbook_pid() -> None:
    plant, fam = PLANTS["nominal"], PidFamily()
    theta = textbook_theta(MASS, 150.0)[None, :]
    res = nyquist_test(_loop(plant, fam, theta), 3)
    assert _truth(plant, fam, theta)[0] == 0
    assert res.stable[0] and res.reason[0] == Reason.STABLE
    assert res.describe(0) == "stable"


def test_gain_too_high_encircles() -> None:
    plant = make_plant(modes=((800.0, 0.05, 0.3),))  # well damped: the grid resolves it
    theta = textbook_theta(MASS, 150.0) * np.array([10.0, 10.0, 10.0, 1.0])
    res = nyquist_test(_loop(plant, WIDE, theta[None, :]), 3)
    z = _truth(plant, WIDE, theta[None, :])[0]
    assert z >= 1
    assert not res.stable[0] and res.reason[0] == Reason.UNSTABLE
    assert res.closed_loop_unstable[0] == z and res.encirclements[0] == z
    assert res.describe(0).startswith(f"unstable: {z} encirclements")


def _seed_crossings(L: np.ndarray) -> tuple[int, int]:
    """Seed 000's count on the measured half: (downward, upward) crossings left of -1."""
    a, b = L[:-1], L[1:]
    cross = (np.sign(a.imag) != np.sign(b.imag)) & (a.imag != b.imag)
    t = a.imag / (a.imag - b.imag + 1e-300)
    x = a.real + t * (b.real - a.real)
    left = cross & (x < -1.0)
    down = int(np.sum(left & (a.imag > 0)))
    return down, int(np.sum(left)) - down


def test_conditionally_stable_pid_loop() -> None:
    """PID on a double integrator: low-frequency phase -270 deg, so the stable loop crosses the
    negative real axis left of -1; lowering the gain moves that crossing right of -1 -> unstable."""
    plant = PLANTS["nominal"]
    base = textbook_theta(MASS, 150.0)
    gains = np.array([1.0, 0.05, 0.01])
    theta = base * np.stack([np.array([g, g, g, 1.0]) for g in gains])
    res = nyquist_test(_loop(plant, WIDE, theta), 3)
    z = _truth(plant, WIDE, theta)
    assert z[0] == 0 and np.all(z[1:] > 0)
    assert res.stable[0]
    assert np.all(res.reason[1:] == Reason.UNSTABLE)
    np.testing.assert_array_equal(res.closed_loop_unstable, z)
    down, up = _seed_crossings(_loop(plant, WIDE, theta[:1]).response[0])
    assert down + up >= 1, "nominal loop should cross the negative real axis left of -1"


def test_coarse_grid_is_infeasible_never_stable() -> None:
    # a lightly damped mode that the coarse grid steps over entirely
    plant = make_plant(modes=((800.0, 0.005, 0.5),))
    theta = textbook_theta(MASS, 100.0)[None, :]
    assert _truth(plant, WIDE, theta)[0] > 0
    coarse = np.geomspace(1.0, 4990.0, 60)
    res = nyquist_test(_loop(plant, WIDE, theta, coarse), 3)
    assert not res.stable[0]
    assert res.reason[0] == Reason.COARSE_SPACING
    # and with spacing checks disabled the same data would wrongly look stable: the check matters
    from optimizer.feasibility.nyquist import NyquistOptions

    lax = NyquistOptions(max_relative_step=10.0)
    assert nyquist_test(_loop(plant, WIDE, theta, coarse), 3, options=lax).stable[0]


def test_coarse_phase_step_near_unity_is_undecidable() -> None:
    plant = make_plant(modes=((800.0, 0.002, 0.5),))
    theta = textbook_theta(MASS, 200.0)[None, :]
    res = nyquist_test(_loop(plant, WIDE, theta), 3)
    assert res.reason[0] in (Reason.COARSE_PHASE_STEP, Reason.NEAR_CRITICAL_POINT)
    assert not res.stable[0]


def test_high_end_gain_is_infeasible() -> None:
    plant = PLANTS["nominal"]
    theta = textbook_theta(MASS, 150.0)[None, :]
    top = GRID[GRID <= 1000.0]  # grid stops where |L| is still ~1 or more
    res = nyquist_test(_loop(plant, PidFamily(), theta, top) * 20.0, 3)
    assert res.reason[0] == Reason.HIGH_END_GAIN and not res.stable[0]


def test_low_end_above_crossover_is_infeasible() -> None:
    plant = PLANTS["nominal"]
    theta = textbook_theta(MASS, 150.0)[None, :]
    grid = np.geomspace(400.0, 4990.0, 200)
    res = nyquist_test(_loop(plant, PidFamily(), theta, grid), 3)
    assert res.reason[0] == Reason.LOW_END_NOT_ASYMPTOTIC and not res.stable[0]


def test_integrator_zero_below_grid_is_handled() -> None:
    """ki tiny: at 1 Hz the loop phase is ~-180 deg, 90 deg off the -270 deg asymptote."""
    plant = PLANTS["nominal"]
    theta = textbook_theta(MASS, 150.0) * np.array([1.0, 1e-6, 1.0, 1.0])
    loop = _loop(plant, WIDE, theta[None, :])
    assert abs(np.degrees(np.angle(loop.response[0, 0])) + 180.0) < 10.0
    res = nyquist_test(loop, 3)
    assert res.stable[0] == (_truth(plant, WIDE, theta[None, :])[0] == 0)
    assert res.decided[0]


def test_vectorised_equals_per_candidate() -> None:
    plant, fam = PLANTS["nominal"], PidFamily()
    theta = fam.from_unit(np.random.default_rng(3).random((30, 4)))
    loop = _loop(plant, fam, theta)
    res = nyquist_test(loop, 3)
    for i in range(theta.shape[0]):
        one = nyquist_test(loop[i], 3)
        assert one.reason[0] == res.reason[i]
        assert one.closed_loop_unstable[0] == res.closed_loop_unstable[i]


def test_unstable_open_loop_pole_count_shifts_verdict() -> None:
    plant = PLANTS["nominal"]
    theta = textbook_theta(MASS, 150.0)[None, :]
    loop = _loop(plant, PidFamily(), theta)
    res = nyquist_test(loop, 3, n_unstable_poles=1)
    # same curve, but one open-loop unstable pole would need one CCW encirclement
    assert not res.stable[0] and res.closed_loop_unstable[0] == 1


def test_bad_input_names_field() -> None:
    loop = Frd(GRID, np.ones(GRID.size) * 0.1)
    with pytest.raises(FrdError, match="n_integrators"):
        nyquist_test(loop, -1)
    with pytest.raises(FrdError, match="n_unstable_poles"):
        nyquist_test(loop, 0, n_unstable_poles=-2)
    with pytest.raises(FrdError, match="frequencies_hz"):
        nyquist_test(Frd(np.array([0.0, 1.0]), np.ones(2)), 0)
    with pytest.raises(FrdError, match="dc_gain_sign"):
        nyquist_test(loop, 0, dc_gain_sign=0)


def test_arc_model_decides_coarse_modes_as_the_eigenvalues_do() -> None:
    """A 1 % damped mode on the 400-line grid steps the phase by > 60 deg between lines where
    |L| ~ 1: the chord refuses (legacy call); with a plant disk (here of radius 0) the arcs
    through neighbouring lines decide, and every decided verdict is the closed loop's."""
    theta = np.stack([textbook_theta(MASS, fc) for fc in (100.0, 150.0, 200.0, 250.0, 300.0)])
    decided = {0: 0, 1: 0}
    for f_mode in (500.0, 800.0, 1200.0):
        plant = make_plant(modes=((f_mode, 0.01, 0.5),))
        loop = _loop(plant, WIDE, theta)
        assert np.all(nyquist_test(loop, 3).reason == Reason.COARSE_PHASE_STEP)
        res = nyquist_test(loop, 3, radius=np.zeros(1))
        truth = _truth(plant, WIDE, theta)
        for i in np.flatnonzero(res.decided):
            assert res.stable[i] == (truth[i] == 0), (f_mode, i)
            decided[int(truth[i] == 0)] += 1
    assert decided[0] >= 2 and decided[1] >= 3  # both verdicts occur
    # a 0.2 % mode spans more than half its circle between two lines: still undecidable
    plant = make_plant(modes=((800.0, 0.002, 0.5),))
    assert not np.any(nyquist_test(_loop(plant, WIDE, theta), 3, radius=np.zeros(1)).decided)
