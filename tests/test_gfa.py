"""The GFA's cost (seed 002 §4) and a short run of its hybrid search."""

from __future__ import annotations

import numpy as np
import pytest

from hal.backends.sim import SimAxis
from optimizer.families.gfbi import GfbiFamily
from optimizer.families.industrial import IndustrialFamily
from optimizer.feasibility.reset_angle import certify_gfbi
from optimizer.frf_data import Frd
from optimizer.gfa import VIOLATION, GfaProblem, GfaSpec, reference_linear, run_gfa


@pytest.fixture(scope="module")
def plant() -> Frd:
    axis = SimAxis("wb-ref")
    axis.configure()
    f = np.geomspace(0.5, 4900.0, 1500)
    return Frd(f, axis.stage.true_frf(f))


def test_cost_of_the_reference_and_of_violations(plant: Frd) -> None:
    ref = reference_linear(1.5, 150.0, 0.1)
    prob = GfaProblem(IndustrialFamily(10_000.0, 2), plant, ref)
    cost, ev = prob.cost(ref[None, :])
    assert ev["target"][0] == pytest.approx(1.0, rel=1e-12)  # the reference is the unit
    # its |S| peak exceeds 6 dB by ~0.9 dB: one weak violation, cost 1e6 (1 + 0.9)
    assert ev["excess_pseudo_sensitivity"][0] == pytest.approx(0.91, abs=0.05)
    assert cost[0] == pytest.approx(VIOLATION * (1 + ev["excess_pseudo_sensitivity"][0]) + 1.0)
    bad = ref.copy()
    bad[2], bad[3] = 10.0, 4000.0  # lead far too low: unstable
    c_bad, ev_bad = prob.cost(bad[None, :])
    assert ev_bad["excess_stability"][0] == 10.0 and c_bad[0] > 11 * VIOLATION


def test_short_gfa_finds_a_certified_gfbi_meeting_every_constraint(plant: Frd) -> None:
    ref = reference_linear(1.5, 150.0, 0.1)
    fam = GfbiFamily(10_000.0, "serial")
    # the reference's own |S| peak is ~6.9 dB: under the seed's 6 dB and the tracking
    # constraint (no worse than the reference on [f_skip, f_track]) the feasible set is too
    # small for two generations of 32; with a peak limit the reference meets it is not
    prob = GfaProblem(fam, plant, ref, GfaSpec(pseudo_sensitivity_max_db=7.5))
    res = run_gfa(prob, maxiter=2, popsize=4, local_evals=6, seed=1)
    assert res.feasible and res.cost < 1.0  # target only, below the reference's 1
    assert res.evaluation["excess_tracking"] == 0.0 and np.count_nonzero(prob.in_tracking) > 10
    assert res.cost <= res.global_cost + 1e-12  # the local step never loses
    assert certify_gfbi(fam, res.theta[None, :], plant).certified[0]
    assert res.evaluations >= 2 * 4 * prob.dim


def test_the_linear_twin_gets_the_gfbi_population(plant: Frd) -> None:
    """The same budget for both families (issue 11's "equally well tuned"): one DE generation
    has ``popsize * 5`` members rounded to a power of two whatever the family's dimension;
    sized per family, the linear one (4 parameters) had 32 members against the GFBI's 64 at
    popsize 8."""
    from optimizer.gfa import _global_stage, population

    ref = reference_linear(1.5, 150.0, 0.1)
    gfbi = GfaProblem(GfbiFamily(10_000.0, "parallel"), plant, ref)
    _global_stage(gfbi, "de", 0, 8, 0)  # maxiter 0: the initial generation only
    assert gfbi.evaluations == 64 == population(8, gfbi.dim)[0]
    for popsize, members in ((8, 64), (12, 64), (20, 128)):
        lin = GfaProblem(IndustrialFamily(10_000.0, 2), plant, ref)
        assert lin.dim == 4
        _global_stage(lin, "de", 0, popsize, 0)
        assert lin.evaluations == members == population(popsize, gfbi.dim)[0]


def test_tracking_runs_from_f_skip_to_the_reference_0db_crossing(plant: Frd) -> None:
    """Seed eq. 4-21: ``S_inf <= |S_lin|`` on ``[f_skip, f_track]``, ``f_track`` the reference's
    first 0 dB crossing. A fixed low band below ``f_skip`` (the former default 2-10 Hz) is cut
    away whole: it never constrained anything."""
    fam = IndustrialFamily(10_000.0, 2)
    ref = reference_linear(1.5, 150.0, 0.1)
    prob = GfaProblem(fam, plant, ref)
    f = prob.f_hz
    s = np.abs(1.0 / (1.0 + np.interp(f, plant.frequencies_hz, plant.response)
                       * fam.frequency_response(ref, f)[0]))  # fmt: skip
    skip = f[np.flatnonzero(20 * np.log10(s) > -26.0)[0]]
    track = f[np.flatnonzero((f >= skip) & (s >= 1.0))[0]]
    assert prob.tracking_band == (pytest.approx(skip), pytest.approx(track))
    assert 15.0 < skip < 30.0 and 80.0 < track < 150.0  # wb-ref at the 150 Hz reference
    soft = ref.copy()
    soft[0] /= 1.5  # less gain: |S| above the reference's in the whole tracking band
    _, ev = prob.cost(np.stack([ref, soft]))
    s_soft = np.abs(1.0 / (1.0 + np.interp(f, plant.frequencies_hz, plant.response)
                            * fam.frequency_response(soft, f)[0]))  # fmt: skip
    band = (f >= skip) & (f <= track)
    want = np.max(20 * np.log10(s_soft[band] / s[band]))
    assert ev["excess_tracking"][0] == 0.0
    assert ev["excess_tracking"][1] == pytest.approx(want, rel=0.02) and want > 1.0
    old = GfaProblem(fam, plant, ref, GfaSpec(tracking_band_hz=(2.0, 10.0)))
    assert not np.any(old.in_tracking) and old.cost(soft[None, :])[1]["excess_tracking"][0] == 0
