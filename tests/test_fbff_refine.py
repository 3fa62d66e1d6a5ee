"""Machine-in-the-loop refinement of the feedforward (issue 12, step 6) on a simulated axis:
its first experiment is the FRF design, it never returns worse than it, keeps to its budget,
and every experiment ran the candidate's feedforward with the feedback left alone."""

from __future__ import annotations

import dataclasses

import numpy as np

from hal.backends.sim import SimAxis
from hal.messages import ExperimentRequest, ExperimentResult
from optimizer.families.cglp import CglpFamily
from optimizer.fbff.design import FbffProblem, FfSpace, design_at
from optimizer.fbff.moves import twelve_moves
from optimizer.fbff.pipeline import controller_msg, fit_both
from optimizer.fbff.refine import refine_feedforward
from optimizer.frf_data import Frd

FS = 10_000.0


def test_refinement_starts_at_the_frf_design_and_only_improves() -> None:
    axis = SimAxis("wb-002")
    axis.configure()
    axis.activate()
    try:
        f = np.geomspace(10.0, 4000.0, 300)
        plant = Frd(f, axis.stage.true_frf(f))
        fits = fit_both(plant, FS, 1.5)
        fam = CglpFamily(FS, fits.rigid.a3, reset=False)
        problem = FbffProblem(fam, FfSpace(fits.filtered, True, FS), plant)
        theta = np.array([150.0, 0.1, 0.33, 3.0, 10.0])
        x0 = problem.ff.x_of_fit()
        base = design_at(problem, "frf", np.r_[theta, x0])
        traj = twelve_moves((0.5e-3, 2e-3), fs=FS)
        sent: list[ExperimentRequest] = []

        def run(x_ff: np.ndarray, k: int) -> ExperimentResult:
            d = dataclasses.replace(base, x_ff=x_ff, gains=problem.ff.gains(x_ff[None, :])[0],
                                    sos=problem.ff.sos(x_ff[None, :])[0])  # fmt: skip
            req = ExperimentRequest(experiment_id=f"refine-{k}", controller=controller_msg(
                problem, d), trajectory=traj, channels=["e"], seed=7)  # fmt: skip
            sent.append(req)
            return axis.run_experiment(req)

        out = refine_feedforward(problem, theta, x0, run, budget=7)
    finally:
        axis.shutdown()
    assert out.experiments == len(sent) == 7
    np.testing.assert_allclose(sent[0].controller.ff_gains, base.gains)  # the centre first
    np.testing.assert_allclose(out.start_rms_m.mean(), out.best_history_m[0])
    # 7 experiments already find a better feedforward than the FRF's (measured: 8 % lower)
    assert np.mean(out.rms_m) < 0.97 * np.mean(out.start_rms_m)
    assert np.all(np.diff(out.best_history_m) <= 0)
    for req in sent[1:]:  # only the feedforward moved
        np.testing.assert_array_equal(req.controller.c_pre, sent[0].controller.c_pre)
    assert len({tuple(r.controller.ff_gains) for r in sent}) == len(sent)
