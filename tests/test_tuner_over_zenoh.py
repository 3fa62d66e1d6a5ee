"""The settling tuner against a HAL node process over Zenoh gives the in-process result.

The node (``python -m hal.node sim --machine wb-ref``) runs the same deterministic simulation as
an in-process :class:`~hal.backends.sim.SimAxis`, so the whole job — FRF, search box, every
experiment the tuner asks and what it concludes — must be identical, byte for byte in the traces.
"""

from __future__ import annotations

import numpy as np
import pytest

from hal.backends.sim import SimAxis
from hal.client import HalClient
from optimizer.experiment_client import AxisClient, ExperimentClient, HalAxisClient
from optimizer.identification import estimate_mass
from optimizer.settling_tuner import SettlingTuner, TunerConfig
from optimizer.studies.headline import (
    HeadlineConfig,
    forward_back,
    measure_plant,
    search_family,
)
from services.bench.hal_roundtrip import free_port, spawn_node
from tests.recording_client import Recorder

MACHINE = "wb-ref"
CFG = HeadlineConfig(dwell_s=0.03)


def _tune(client: ExperimentClient) -> tuple[Recorder, object, np.ndarray]:
    rec = Recorder(client)
    plant = measure_plant(rec, CFG, "z")
    mass = estimate_mass(plant, CFG.mass_band_hz)
    family = search_family(plant, rec.info().fs_hz, mass, CFG)
    cfg = TunerConfig(max_experiments=40, max_experiments_per_tau=30,
                      ff_gains=(0.0, 0.0, mass, 0.0, 0.0), job_id="zenoh")  # fmt: skip
    res = SettlingTuner(rec, family, plant, forward_back(CFG), CFG.spec, cfg).run()
    return rec, res, plant.response


@pytest.fixture(scope="module")
def node_endpoint():
    port = free_port()
    proc = spawn_node(MACHINE, port)
    try:
        yield f"tcp/127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_tuning_over_zenoh_matches_in_process(node_endpoint):
    axis = SimAxis(MACHINE)
    axis.configure()
    axis.activate()
    local, res_local, frf_local = _tune(AxisClient(axis))

    with HalClient(node_endpoint) as hal:
        assert hal.wait_for_axis(MACHINE, "x", timeout=20.0)
        remote, res_remote, frf_remote = _tune(HalAxisClient(hal, MACHINE))

    np.testing.assert_array_equal(frf_remote, frf_local)
    assert res_local.experiments == res_remote.experiments == len(remote.requests) > 0
    assert [r.experiment_id for r in remote.requests] == [r.experiment_id for r in local.requests]
    for a, b in zip(local.requests, remote.requests, strict=True):
        np.testing.assert_array_equal(a.controller.c_pre, b.controller.c_pre)
    for a, b in zip(local.results, remote.results, strict=True):
        assert a.status == b.status
        np.testing.assert_array_equal(a.e, b.e)
    assert res_remote.settling_time_s == res_local.settling_time_s
    np.testing.assert_array_equal(res_remote.theta, res_local.theta)
    assert res_remote.history == res_local.history
    assert res_remote.infeasible == res_local.infeasible
