"""Pseudo-sensitivity of GFBI loops vs the simulated stage (subset of the prediction study)."""

from __future__ import annotations

import numpy as np

from hal.backends.sim import SimAxis, to_description
from hal.messages import ControllerMsg
from optimizer.describing.gfbi_loop import GfbiLoop, max_resets, tune_fc
from optimizer.families.gfbi import GfbiFamily
from optimizer.frf_data import Frd
from optimizer.gfa import reference_linear
from optimizer.studies.gfbi_prediction import compare
from sim_backend.experiment import run_motion
from sim_backend.trajectory import TaskSignals


def _setup(sequence: str, f_val: np.ndarray):
    axis = SimAxis("wb-ref")
    axis.configure()
    stage = axis.stage
    f = np.geomspace(0.5, 4900.0, 1500)
    loop = GfbiLoop(GfbiFamily(stage.fs, sequence), Frd(f, stage.true_frf(f)), f_val)

    def simulate(ctrl: ControllerMsg, r: np.ndarray) -> np.ndarray:
        z = np.zeros_like(r)
        sig = TaskSignals(stage.fs, r, z, z, z, z)
        return run_motion(stage, to_description(ctrl), sig, noise=False, nonlinear=False).e

    return loop, simulate, reference_linear(stage.moving_mass_kg)


def test_prediction_holds_where_two_resets_per_period() -> None:
    loop, simulate, lin = _setup("parallel", np.geomspace(5.0, 600.0, 8))
    cmp = compare(loop, np.r_[lin, 0.0, 3.0][None, :], simulate, settle_s=0.6, periods=4)
    holds = cmp.resets_predicted == 2
    assert 2 <= np.sum(~holds) <= 6  # a strongly nonlinear fc: both regimes on the grid
    err = np.abs(cmp.error_db)
    assert np.max(err[holds]) < 0.6
    assert np.median(err[~holds]) > 1.0  # where the seed's assumption 2 fails, so does S_inf
    # the predicted resets are what the simulated error does where the prediction holds
    np.testing.assert_array_equal(cmp.resets_measured[holds], 2)


def test_fc_bisection_finds_the_smallest_fc_with_two_resets_above_f_skip() -> None:
    loop, _, lin = _setup("serial", np.geomspace(5.0, 2000.0, 60))
    th = np.array([np.r_[lin, 0.0, 50.0], np.r_[lin, 0.5, 50.0]])
    tuned, ok = tune_fc(loop, th, 30.0)
    assert np.all(ok)
    fam = loop.family
    assert np.all(max_resets(loop, tuned, 30.0) == 2)
    below = fam.with_fc(tuned, tuned[:, -1] / 1.05)  # just below: more than two resets
    assert np.all(tuned[:, -1] > fam.lower[fam.i_fc])  # not stopped by the box
    assert np.all(max_resets(loop, below, 30.0) > 2)
