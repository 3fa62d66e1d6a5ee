"""The f1 design (seed 004 §3) on wb-ref's exact FRF with the linear family: the reported f1
re-derived from the description the drive runs, simultaneous >= sequential, f1 fixed."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer.families.cglp import CglpFamily
from optimizer.fbff.design import FbffProblem, FfSpace, design_sequential, design_simultaneous
from optimizer.fbff.feedforward import gain_polynomial
from optimizer.fbff.ff_fit import first_resonance_hz, fit_rigid
from optimizer.fbff.pipeline import controller_msg
from optimizer.frf_data import Frd, sos_frequency_response
from sim_backend.stage_model import load_stage

FS = 10_000.0


@pytest.fixture(scope="module")
def problem() -> FbffProblem:
    st = load_stage("wb-ref")
    f = np.geomspace(10.0, 4000.0, 250)
    plant = Frd(f, st.true_frf(f))
    res, _ = first_resonance_hz(plant, 1.5)
    rigid = fit_rigid(plant, FS, (10.0, res / 2))
    return FbffProblem(CglpFamily(FS, rigid.a3, reset=False), FfSpace(rigid, False, FS), plant)


def test_f1_is_what_the_drive_runs_meets(problem) -> None:
    seq = design_sequential(problem, maxiter=12, popsize=5)
    sim = design_simultaneous(problem, np.r_[seq.theta, seq.x_ff], maxiter=12, popsize=5)
    assert sim.feasible and sim.f1_hz >= seq.f1_hz and sim.f1_hz > 100.0
    # |S_fb&ff| from the description itself: C = its sections, C_ff = gains through c_ff
    msg = controller_msg(problem, sim)
    f, p = problem.plant.frequencies_hz, problem.plant.response
    c = sos_frequency_response(msg.c_pre, f, FS)
    c_ff = gain_polynomial(msg.ff_gains, f) * sos_frequency_response(msg.c_ff, f, FS)
    s_ff = np.abs((1 - p * c_ff) / (1 + p * c))
    assert 20 * np.log10(np.max(np.abs(1 / (1 + p * c)))) <= 6.0
    w = problem.bound.w(f, sim.f1_hz)
    assert np.all(s_ff <= w * (1 + 1e-9))
    assert np.any(s_ff > problem.bound.w(f, 1.01 * sim.f1_hz))  # and no higher f1 is met
    problem.f1_fixed_hz = 0.9 * sim.f1_hz
    try:
        fixed = design_simultaneous(problem, np.r_[sim.theta, sim.x_ff], maxiter=3, popsize=5)
        assert fixed.feasible and fixed.ratio <= 1.0
        problem.f1_fixed_hz = 3.0 * sim.f1_hz
        assert not design_simultaneous(problem, None, maxiter=3, popsize=5).feasible
    finally:
        problem.f1_fixed_hz = None
