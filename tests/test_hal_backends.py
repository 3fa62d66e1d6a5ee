"""The sim backend and the driver adapter (over the sim stage wrapped as a drive), in process."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from hal.axis import LifecycleError, LifecycleState
from hal.backends import identification
from hal.backends.driver import AxisDriver, DriverAxis
from hal.backends.sim import SimAxis, from_description, to_description
from hal.backends.sim_driver import SimDriver
from hal.messages import FrfRequest, MoveMsg, TrajectoryMsg
from services.bench.hal_roundtrip import pid_lowpass, reference_request
from sim_backend import experiment as sim_exp
from sim_backend.controller import gfore
from sim_backend.trajectory import build_task, forward_back

MACHINE = "wb-003"
CHANNELS = ("r", "y", "e", "u", "u_ff")


@pytest.fixture(scope="module")
def sim() -> SimAxis:
    axis = SimAxis(MACHINE)
    axis.configure()
    axis.activate()
    return axis


@pytest.fixture(scope="module")
def drv() -> DriverAxis:
    axis = DriverAxis(SimDriver(MACHINE), MACHINE)
    axis.configure()
    axis.activate()
    return axis


def _ref(sim: SimAxis, eid: str = "e1", **kw):
    return reference_request(eid, sim.stage.fs, sim.stage.moving_mass_kg).model_copy(update=kw)


def test_sim_axis_equals_sim_backend_called_directly(sim):
    req = _ref(sim, repetitions=2, seed=5)
    res = sim.run_experiment(req)
    direct = sim_exp.run_motion(
        sim.stage, to_description(req.controller), build_task(forward_back(), sim.stage.fs), 2, 5
    )
    assert res.status == "ok" and res.experiment_id == "e1"
    for c in CHANNELS:
        np.testing.assert_array_equal(getattr(res, c), getattr(direct, c))
    np.testing.assert_array_equal(res.segments, direct.segments)
    assert res.duration_s == pytest.approx(2 * 0.052)
    # the PID tracks: error well inside 1 mm during the 2 mm moves, settles to micrometres
    assert np.max(np.abs(res.e)) < 2e-4 and np.max(np.abs(res.e[-20:])) < 5e-5


def test_driver_adapter_equals_sim_backend(sim, drv):
    assert isinstance(drv.driver, AxisDriver)
    req = _ref(sim, repetitions=3, seed=11)
    a, b = sim.run_experiment(req), drv.run_experiment(req)
    assert a.status == b.status == "ok"
    for c in CHANNELS:
        np.testing.assert_array_equal(getattr(a, c), getattr(b, c))
    np.testing.assert_array_equal(a.segments, b.segments)
    assert drv.info().backend == "driver" and drv.info().hard_limits == sim.info().hard_limits


def _frf_req(sim, **kw) -> FrfRequest:
    ctrl = pid_lowpass(sim.stage.fs, sim.stage.moving_mass_kg)
    base = dict(experiment_id="f1", controller=ctrl, period_samples=2000, periods=4,
                f_min_hz=10.0, f_max_hz=2000.0, n_lines=60, rms_n=20.0)  # fmt: skip
    return FrfRequest(**{**base, **kw})


def test_frf_matches_the_true_plant_and_the_driver_path(sim, drv):
    req = _frf_req(sim)
    a, b = sim.measure_frf(req), drv.measure_frf(req)
    assert a.status == b.status == "ok"
    np.testing.assert_array_equal(a.response, b.response)
    p = sim.stage.true_frf(a.frequencies_hz)
    rel = np.abs(a.response - p) / np.abs(p)
    # friction and the cable slab bend the low end; above 100 Hz the stage is close to linear
    above = a.frequencies_hz >= 100.0
    assert np.median(rel[above]) < 0.05 and np.max(rel[above]) < 0.15
    assert a.meta["n_periods"] == 3 and a.meta["excitation_lines"] == a.frequencies_hz.size


def test_identification_on_the_linearised_noise_free_plant_is_exact(sim):
    req = _frf_req(sim)
    ms = identification.design_excitation(req, sim.stage.fs)
    w = ms.signal(req.periods)
    cap = sim_exp.run_injection(
        sim.stage, to_description(req.controller), w, noise=False, nonlinear=False
    )
    res = identification.estimate_to_result(req, ms, cap.u, cap.y, w, {})
    p = sim.stage.true_frf(res.frequencies_hz)
    assert np.max(np.abs(res.response - p) / np.abs(p)) < 0.02


@pytest.mark.parametrize("backend", ["sim", "drv"])
def test_backend_rejects_what_it_cannot_execute(backend, sim, drv, request):
    axis = request.getfixturevalue(backend)
    unstable_ff = np.array([[1.0, 0, 0, 1.0, -1.5, 0.0]])
    req = _ref(
        sim, controller=pid_lowpass(sim.stage.fs, 1.5).model_copy(update={"c_ff": unstable_ff})
    )
    res = axis.run_experiment(req)
    assert res.status == "rejected" and res.field.startswith("controller.c_ff")
    fast = TrajectoryMsg(moves=[MoveMsg(distance_m=0.03, move_time_s=0.002)])
    res = axis.run_experiment(_ref(sim, trajectory=fast))
    assert res.status == "rejected" and res.field == "trajectory.moves[0].move_time_s"


def test_sim_trips_on_the_error_limit(sim):
    req = _ref(sim)
    req = req.model_copy(update={"limits": req.limits.model_copy(update={"max_abs_e_m": 1e-6})})
    res = sim.run_experiment(req)
    assert res.status == "tripped" and res.trip_sample is not None
    assert np.abs(res.e[res.trip_sample]) > 1e-6 and res.e.size == res.trip_sample + 1


@pytest.mark.parametrize(
    "make",
    [lambda: SimAxis(MACHINE, pace=1.0), lambda: DriverAxis(SimDriver(MACHINE, pace=1.0), MACHINE)],
)
def test_abort_stops_a_paced_run_early(make, sim):
    axis = make()
    axis.configure()
    axis.activate()
    long = TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, dwell_s=3.0)])
    out = {}
    t = threading.Thread(
        target=lambda: out.update(r=axis.run_experiment(_ref(sim, trajectory=long)))
    )
    t0 = time.monotonic()
    t.start()
    time.sleep(0.2)
    axis.abort()
    t.join(5.0)
    assert time.monotonic() - t0 < 1.5
    assert out["r"].status == "tripped" and "abort" in out["r"].reason


@pytest.mark.parametrize("driver", [False, True])
def test_a_paced_run_ends_its_machine_time_after_its_start_not_after_the_computing(
    driver, sim, monkeypatch
):
    """A real move ends its machine time after it starts: the simulation's computing lies
    inside the paced hold, not before it (slowed here by 0.25 s to tell the two apart)."""
    real = sim_exp.run_motion

    def slow(*a, **k):
        time.sleep(0.25)
        return real(*a, **k)

    monkeypatch.setattr(sim_exp, "run_motion", slow)
    axis = (
        DriverAxis(SimDriver(MACHINE, pace=1.0), MACHINE) if driver else SimAxis(MACHINE, pace=1.0)
    )
    axis.configure()
    axis.activate()
    req = _ref(sim, trajectory=TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, dwell_s=0.6)]))
    t0 = time.monotonic()
    res = axis.run_experiment(req)
    took = time.monotonic() - t0
    assert res.status == "ok"
    assert res.duration_s > 0.5
    assert res.duration_s <= took < res.duration_s + 0.15


def test_lifecycle_transitions_and_recovery():
    driver = SimDriver(MACHINE)
    axis = DriverAxis(driver, MACHINE)
    assert axis.state is LifecycleState.UNCONFIGURED
    with pytest.raises(LifecycleError):
        axis.activate()
    axis.configure()
    with pytest.raises(LifecycleError, match="inactive"):
        axis.run_experiment(reference_request("x", 1e4, 1.5))
    axis.activate()
    loads = driver.safe_loads
    axis.error("tripped")
    assert axis.state is LifecycleState.ERROR
    assert axis.recover() and axis.state is LifecycleState.INACTIVE
    assert driver.safe_loads == loads + 1  # recovery put the safe controller in the loop
    axis.activate()
    axis.shutdown()
    assert axis.state is LifecycleState.FINALIZED


def test_controller_mapping_round_trips_reset():
    desc = to_description(pid_lowpass(1e4, 1.5)).__class__(fs=1e4, nonlinear=gfore(300.0, 0.3, 1e4))
    back = to_description(from_description(desc))
    np.testing.assert_array_equal(back.nonlinear.a, desc.nonlinear.a)
    np.testing.assert_array_equal(back.nonlinear.a_rho, desc.nonlinear.a_rho)
    np.testing.assert_array_equal(back.c_par, desc.c_par)
