"""The ``fbff`` family as a job (seed 004): a real job over a HAL node process with a small
design budget; its 12-move figures recomputed from the logged traces, the designs' feedforward
what the drive ran, the reset design certified on the logged FRF, a killed copy of its log
resumed without touching the axis, and a bad spec refused naming the field."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer.families.cglp import CglpFamily
from optimizer.fbff.moves import rms_per_move
from optimizer.feasibility.cglp_certificate import certify_cglp
from optimizer.frf_data import Frd
from optimizer.tuning.fbff import FbffTuning
from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.manager import JobManager
from services.jobs.spec import SpecError, parse_spec
from services.mcap_log import read_log
from tests.process_helpers import executions

SPEC = {
    "axis": {"machine": "wb-001", "endpoint": "embedded"},
    "controller": {
        "family": "fbff",
        "maxiter": 4,
        "popsize": 4,
        "distances_m": [0.5e-3, 2e-3],
    },  # fmt: skip
    "task": {"validation_dwell_s": 0.06},
}


def _cut_log(src, dst, marker: bytes) -> None:
    """Copy ``src`` up to and including the experiment result whose payload holds
    ``marker`` (as a writer killed after logging it leaves the file)."""
    from mcap.records import Channel, Message

    from services.mcap_log import _scan, _Sink

    records, topics = [], {}
    for rec in _scan(src).records:
        records.append(rec)
        if isinstance(rec, Channel):
            topics[rec.id] = rec.topic
        if isinstance(rec, Message) and topics.get(rec.channel_id) == "/experiment/result" \
                and marker in rec.data:  # fmt: skip
            break
    with open(dst, "wb") as stream:
        sink = _Sink(stream, 1 << 20)
        sink.copy(records)
        sink.writer.finish()


def test_bad_fbff_specs_name_the_field() -> None:
    for ctrl, where in (({"bound_points": [[1.0, 0.0]]}, "bound_points"),
                        ({"distances_m": [0.5]}, "distances_m"),
                        ({"f1_fixed_hz": -3}, "f1_fixed_hz"),
                        ({"lower": [1.0], "upper": [2.0]}, "lower/upper")):  # fmt: skip
        with pytest.raises(SpecError, match=where):
            parse_spec({**SPEC, "controller": {"family": "fbff", **ctrl}})


def test_rest_refuses_a_bad_fbff_section_with_its_path(tmp_path) -> None:
    from fastapi.testclient import TestClient

    from services.api.app import create_app
    from services.api.settings import ApiSettings

    app = create_app(ApiSettings(runs_dir=tmp_path, token=None))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        body = {"axis": {"machine": "wb-ref"},
                "controller": {"family": "fbff", "distances_m": [1.0]}}  # fmt: skip
        r = c.post("/jobs", json=body)
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "controller", "distances_m"] and "(0, 0.04] m" in err["msg"]


def test_fbff_job_runs_logs_and_resumes(tmp_path) -> None:
    with EmbeddedAxis("wb-001") as node:
        mgr = JobManager(tmp_path / "runs", HalConnector(endpoint=node.endpoint))
        try:
            job_id = mgr.create(SPEC)
            assert mgr.wait(job_id, 240) == "done", mgr.get(job_id)["error"]
            result = mgr.get(job_id)["result"]
            path = mgr.log_path(job_id)
            log = read_log(path)
        finally:
            mgr.close()
        # the log as a kill right after the reset design's 12 moves were logged leaves it
        cut = tmp_path / "cut" / "runs" / job_id / "job.mcap"
        cut.parent.mkdir(parents=True)
        _cut_log(path, cut, f"{job_id}-moves12-reset".encode())
    # a fresh node (the first one would answer the repeated validation ids from its cache)
    with EmbeddedAxis("wb-001") as node:
        mgr = JobManager(tmp_path / "cut" / "runs", HalConnector(endpoint=node.endpoint))
        try:
            before = executions(node)
            again = mgr.resume_from_log(cut)
            assert mgr.wait(again, 240) == "done", mgr.get(again)["error"]
            replayed = mgr.get(again)["result"]
            # the FRFs, both 12-move experiments and the baseline's two validations came from
            # the log: only the tuned design's two (its window, the task's dwell) were not in it
            assert executions(node) == before + 2
        finally:
            mgr.close()
    tuner = result["tuner"]
    line = FbffTuning.demo_line(result)
    assert set(line["controllers"]) == {"linear+rigid", "reset+filtered"}
    assert replayed["tuner"]["rms_nm"] == tuner["rms_nm"]
    by_id = {x.request.experiment_id: x for x in log.experiments}
    for tag, rep in (("linear", tuner["linear+rigid"]), ("reset", tuner)):
        x = by_id[f"{job_id}-moves12-{tag}"]
        # the reported RMS per move is the logged trace's (4 moves: 2 distances x 2 ways)
        got = rms_per_move(x.result.e, x.result.segments) * 1e9
        np.testing.assert_allclose(got, rep["rms_nm"], rtol=1e-6)
        assert len(rep["rms_nm"]) == 4 and rep["f1_hz"] > 0
        np.testing.assert_allclose(x.request.controller.ff_gains, rep["ff_gains"])
    assert np.any(by_id[f"{job_id}-moves12-reset"].request.controller.c_ff[0, 4:] != 0)
    # the reset design's feedback is certified on both logged FRFs (recomputed here)
    plant = Frd(log.frf.result.frequencies_hz, log.frf.result.response)
    second = Frd(log.second_frf.result.frequencies_hz, log.second_frf.result.response)
    th = np.array(list(tuner["theta"].values()))
    fam = CglpFamily(result["fs_hz"], tuner["fits"]["rigid"]["a3"], reset=True,
                     shape_boxes_hz=tuple(map(tuple, tuner["bands_hz"])))  # fmt: skip
    assert certify_cglp(fam, th[None, :], plant).certified[0]
    assert certify_cglp(fam, th[None, :], second).certified[0]
    assert result["controllers"]["reset-filtered"]["status"] == "ok"  # the runner's validation
