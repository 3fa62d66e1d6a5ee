"""The job's MCAP log: round trip, NaN, SIGKILL recovery, repair, resume, Foxglove layout."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hal.messages import (
    ControllerMsg,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    MessageError,
    MoveMsg,
    TrajectoryMsg,
)
from services import log_schemas as ls
from services.mcap_log import JobLog, read_log, repair_log

REPO = Path(__file__).resolve().parents[1]
FS = 10_000.0
THETA_NAMES = ["kp", "ki", "kd"]


def make_pair(i: int, n: int = 520, seed: int = 0) -> tuple[ExperimentRequest, ExperimentResult]:
    """A request and a result with noisy 5-channel traces of ``n`` samples."""
    rng = np.random.default_rng(seed + i)
    req = ExperimentRequest(
        experiment_id=f"exp-{i}",
        controller=ControllerMsg(fs_hz=FS, ff_gains=np.array([0, 0, 1.5, 0, 0.0])),
        trajectory=TrajectoryMsg(moves=[MoveMsg(distance_m=2e-3), MoveMsg(distance_m=-2e-3)]),
        seed=i,
    )
    r = 1e-3 * (1 - np.cos(np.linspace(0, 2 * np.pi, n)))
    e = 1e-6 * rng.standard_normal(n)
    res = ExperimentResult(
        experiment_id=f"exp-{i}",
        status="ok",
        fs_hz=FS,
        r=r,
        y=r - e,
        e=e,
        u=rng.standard_normal(n),
        u_ff=np.gradient(np.gradient(r)) * 1.5 * FS**2,
        segments=np.array([[20, 120, 270], [270, 370, 520]]),
        duration_s=n / FS,
        meta={"machine_id": "wb-ref"},
    )
    return req, res


def _frf() -> tuple[FrfResult, FrfRequest]:
    f = np.geomspace(10, 2000, 40)
    p = -1 / (1.5 * (2 * np.pi * f) ** 2) * np.exp(-2j * np.pi * f / FS)
    res = FrfResult(
        experiment_id="frf-0",
        status="ok",
        frequencies_hz=f,
        response=p,
        variance=np.full(f.size, 1e-14),
        coherence=np.full(f.size, 0.99),
    )
    req = FrfRequest(experiment_id="frf-0", controller=ControllerMsg(fs_hz=FS), n_lines=40)
    return res, req


def _full_log(path: Path, n_exp: int = 3) -> None:
    with JobLog(path, "job-7") as log:
        log.write_spec({"axis": "wb-ref/x", "e_b_m": 1e-6, "tau_s": [0.008, 0.024]})
        log.write_frf(*_frf())
        for i in range(n_exp):
            log.write_feasibility([i, 2.0, 3.0], True, theta_names=THETA_NAMES)
            req, res = make_pair(i)
            log.write_experiment(
                req,
                res,
                theta=[i, 2.0, 3.0],
                theta_names=THETA_NAMES,
                metrics={"worst_settling_time_s": 0.004 + i * 1e-4, "J_m": float("inf")},
            )
        log.write_feasibility(
            [9.0, 9.0, 9.0], False, ["nyquist: 2 unstable closed-loop poles"], details={"n": 2}
        )
        log.write_feasibilities([[8.0, np.nan, 1.0], [7.0, 1.0, 1.0]], [False, True],
                                [["modulus margin"], []], theta_names=THETA_NAMES,
                                details=[{"certificate": "rejected"}, None])  # fmt: skip
        log.write_iteration(0, 0.008, 0.024, 3.2e-6, {"experiments": n_exp, "infeasible": 1})
        log.write_iteration(1, 0.008, 0.016, None, {"experiments": n_exp}, extra={"dir": "up"})
        log.write_event("started", "tuning", {"tau_samples": 80})
        log.write_result({"theta": np.array([1.0, 2.0, 3.0]), "settling_time_s": 0.0042})


# ---------------------------------------------------------------------------- round trip


def _dump(model) -> str:
    """A model as canonical JSON with arrays as lists (exact float64 repr), for equality."""
    return json.dumps(model.model_dump(), default=lambda a: [a.dtype.str, a.tolist()])


def test_every_channel_round_trips(tmp_path):
    path = tmp_path / "job.mcap"
    _full_log(path)
    log = read_log(path)
    assert log.complete and log.n_lost_bytes == 0 and log.job_id == "job-7"
    assert log.log_format_version == ls.LOG_FORMAT_VERSION
    assert log.spec == {"axis": "wb-ref/x", "e_b_m": 1e-6, "tau_s": [0.008, 0.024]}

    frf, frf_req = _frf()
    got = log.frf
    np.testing.assert_array_equal(got.result.frequencies_hz, frf.frequencies_hz)
    np.testing.assert_array_equal(got.result.response, frf.response)
    np.testing.assert_array_equal(got.result.variance, frf.variance)
    assert _dump(got.measurement) == _dump(frf_req)

    assert [x.index for x in log.experiments] == [0, 1, 2]
    for i, x in enumerate(log.experiments):
        req, res = make_pair(i)
        assert _dump(x.request) == _dump(req)
        for name in ("r", "y", "e", "u", "u_ff", "segments"):
            # JSON floats are written with repr, which round-trips float64 exactly.
            np.testing.assert_array_equal(getattr(x.result, name), getattr(res, name))
        assert x.result.meta == res.meta and x.result.duration_s == res.duration_s
        np.testing.assert_array_equal(x.theta, [i, 2.0, 3.0])
        assert x.theta_names == THETA_NAMES
        assert x.metrics["worst_settling_time_s"] == 0.004 + i * 1e-4
        assert np.isnan(x.metrics["J_m"])  # inf is logged as null
        np.testing.assert_allclose(x.t, np.arange(520) / FS, atol=1e-12)

    assert [f.accepted for f in log.feasibility] == [True, True, True, False, False, True]
    single, batch = log.feasibility[3], log.feasibility[4:]
    assert single.reasons == ["nyquist: 2 unstable closed-loop poles"]
    assert single.details == {"n": 2} and single.theta_names == []
    np.testing.assert_array_equal(batch[0].theta, [8.0, np.nan, 1.0])  # NaN kept as NaN
    assert [(b.reasons, b.details, b.theta_names) for b in batch] == [
        (["modulus margin"], {"certificate": "rejected"}, THETA_NAMES),
        ([], {}, THETA_NAMES),
    ]
    it0, it1 = log.iterations
    assert (it0.tau_lo_s, it0.tau_hi_s, it0.best_j_m) == (0.008, 0.024, 3.2e-6)
    assert it0.counts == {"experiments": 3, "infeasible": 1}
    assert np.isnan(it1.best_j_m) and it1.extra == {"dir": "up"}
    assert log.result == {"theta": [1.0, 2.0, 3.0], "settling_time_s": 0.0042}
    assert [(e.kind, e.data) for e in log.events] == [("started", {"tau_samples": 80})]


def test_dict_inputs_are_validated_with_the_hal_models(tmp_path):
    req, res = make_pair(0)
    with JobLog(tmp_path / "a.mcap", "j") as log:
        log.write_experiment(req.model_dump(), res.model_dump())
        bad = {**res.model_dump(), "status": "fine"}
        with pytest.raises(MessageError, match=r"^result\.status"):
            log.write_experiment(make_pair(1)[0].model_dump(), bad)
        with pytest.raises(ValueError, match="result.experiment_id"):
            log.write_experiment(make_pair(2)[0], res)
        with pytest.raises(ValueError, match="already logged as experiment 0"):
            log.write_experiment(req, res)
        with pytest.raises(ValueError, match="theta_names: 2 names for 3 values"):
            log.write_experiment(*make_pair(3), theta=[1, 2, 3], theta_names=["a", "b"])
        log.write_spec({"x": 1})
        with pytest.raises(ValueError, match="spec: already written"):
            log.write_spec({"x": 2})
    assert [x.request.experiment_id for x in read_log(tmp_path / "a.mcap").experiments] == ["exp-0"]
    with pytest.raises(FileExistsError, match="JobLog.resume"):
        JobLog(tmp_path / "a.mcap", "j")
    with pytest.raises(RuntimeError, match="closed"):
        log.write_event("late")


def test_nan_in_a_trace_is_valid_json_null_and_reads_back_as_nan(tmp_path):
    req, res = make_pair(0)
    e = res.e.copy()
    e[[5, 6, 7]] = [np.nan, np.inf, -np.inf]
    res = res.model_copy(update={"e": e, "status": "tripped", "trip_sample": 5})
    path = tmp_path / "nan.mcap"
    with JobLog(path, "j") as log:
        log.write_experiment(req, res)
    with open(path, "rb") as f:
        raw = [m.data for _, ch, m in make_reader(f).iter_messages() if ch.topic == ls.TOPIC_RESULT]

    def refuse(token: str) -> float:
        raise AssertionError(f"non-standard JSON constant {token}")

    body = json.loads(raw[0], parse_constant=refuse)
    assert body["e"][5:8] == [None, None, None]
    back = read_log(path).experiments[0].result
    assert np.isnan(back.e[5:8]).all() and back.trip_sample == 5
    np.testing.assert_array_equal(back.e[:5], e[:5])
    np.testing.assert_array_equal(back.e[8:], e[8:])


# ---------------------------------------------------------------------------- Foxglove layout


def _check(schema: dict, value, where: str) -> None:
    """The subset of JSON Schema the log schemas use: type, enum, properties, required, items."""
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else kinds
        py = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
        ok = any(
            (k == "number" and isinstance(value, int | float) and not isinstance(value, bool))
            or (k == "integer" and isinstance(value, int) and not isinstance(value, bool))
            or (k in py and isinstance(value, py[k]))
            for k in kinds
        )
        assert ok, f"{where}: {type(value).__name__} is not {kinds}"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"{where}: missing required {key!r}"
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties")
        for key, item in value.items():
            if key in props:
                _check(props[key], item, f"{where}.{key}")
            elif isinstance(extra, dict):
                _check(extra, item, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            _check(schema["items"], item, f"{where}[{i}]")


def test_seeking_reader_sees_jsonschema_channels_and_messages_match_them(tmp_path):
    path = tmp_path / "job.mcap"
    _full_log(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {}
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data) == ls.CHANNEL_SCHEMAS[ch.topic]
            topics[ch.topic] = ch.id
        assert set(topics) == set(ls.CHANNEL_SCHEMAS)
        counts = summary.statistics.channel_message_counts
        assert counts[topics[ls.TOPIC_RESULT]] == counts[topics[ls.TOPIC_REQUEST]] == 3
        assert counts[topics[ls.TOPIC_FEASIBILITY]] == 4
        assert counts[topics[ls.TOPIC_FEASIBILITY_BATCH]] == 1
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        n = 0
        for _, ch, msg in reader.iter_messages():
            _check(ls.CHANNEL_SCHEMAS[ch.topic], json.loads(msg.data), ch.topic)
            n += 1
        assert n == summary.statistics.message_count == read_log(path).n_messages


def test_schema_check_rejects_a_message_that_breaks_the_schema():
    # Guards the helper above: a check that never fails would make the previous test vacuous.
    with pytest.raises(AssertionError, match="missing required 'status'"):
        _check(ls.EXPERIMENT_RESULT, {"index": 0, "experiment_id": "x", "fs_hz": 1.0}, "m")
    with pytest.raises(AssertionError, match=r"m\.e\[1\]"):
        _check(ls.EXPERIMENT_RESULT["properties"]["e"], [1.0, "a"], "m.e")


# ---------------------------------------------------------------------------- crash, repair, resume

CHILD = """
import sys, time
sys.path.insert(0, {repo!r})
from tests.test_mcap_log import make_pair
from services.mcap_log import JobLog
log = JobLog({path!r}, "job-k")
log.write_spec({{"n": {n}}})
for i in range({n}):
    log.write_experiment(*make_pair(i), theta=[float(i)])
log.write_event("never-flushed", "lost with the open chunk")
print("ready", flush=True)
time.sleep(60)
"""


@pytest.fixture
def killed_log(tmp_path) -> Path:
    """A log whose writer process was SIGKILLed after 4 flushed experiments."""
    path = tmp_path / "killed.mcap"
    code = CHILD.format(repo=str(REPO), path=str(path), n=4)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    return path


def test_sigkilled_writer_keeps_every_flushed_experiment(killed_log):
    with open(killed_log, "rb") as f, pytest.raises(Exception):  # noqa: B017 - any failure
        make_reader(f).get_summary()
    log = read_log(killed_log)
    assert not log.complete and log.job_id == "job-k" and log.spec == {"n": 4}
    assert [x.request.experiment_id for x in log.experiments] == [f"exp-{i}" for i in range(4)]
    for i, x in enumerate(log.experiments):
        np.testing.assert_array_equal(x.result.u, make_pair(i)[1].u)
    assert log.events == []  # the event sat in the open chunk


def test_repair_makes_a_seekable_file_with_all_messages(killed_log, tmp_path):
    fixed = tmp_path / "fixed.mcap"
    report = repair_log(killed_log, fixed)
    assert report.n_messages == 1 + 2 * 4 and not report.was_complete
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 9
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        topics = [ch.topic for _, ch, _ in reader.iter_messages()]
    assert topics.count(ls.TOPIC_RESULT) == 4
    back = read_log(fixed)
    assert back.complete and back.job_id == "job-k"
    before = read_log(killed_log)
    for a, b in zip(before.experiments, back.experiments, strict=True):
        assert a.log_time_ns == b.log_time_ns
        np.testing.assert_array_equal(a.result.e, b.result.e)


def test_a_cut_file_recovers_exactly_the_chunks_before_the_cut(tmp_path):
    path = tmp_path / "whole.mcap"
    with JobLog(path, "j") as log:
        for i in range(3):
            log.write_experiment(*make_pair(i, n=100))
    data = path.read_bytes()
    with open(path, "rb") as f:
        chunks = sorted(
            make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset
        )
    assert len(chunks) == 3  # one flush, one chunk per experiment
    for k, c in enumerate(chunks):
        end = c.chunk_start_offset + c.chunk_length
        for cut, n_exp in ((end - 1, k), (end, k + 1), (end + 5, k + 1)):
            torn = tmp_path / "torn.mcap"
            torn.write_bytes(data[:cut])
            log = read_log(torn)
            assert len(log.experiments) == n_exp and not log.complete, (k, cut)
            assert log.n_lost_bytes == (cut - c.chunk_start_offset if cut < end else cut - end)


def test_resume_continues_a_killed_log(killed_log):
    log = JobLog.resume(killed_log)
    assert log.job_id == "job-k" and log.n_experiments == 4 and len(log.previous.experiments) == 4
    with log:
        with pytest.raises(ValueError, match="already logged as experiment 2"):
            log.write_experiment(*make_pair(2))
        with pytest.raises(ValueError, match="spec: already written"):
            log.write_spec({})
        assert log.write_experiment(*make_pair(4)) == 4
        log.write_event("resumed")
    assert not Path(f"{killed_log}.resume.tmp").exists()
    back = read_log(killed_log)
    assert back.complete and back.spec == {"n": 4}
    assert [x.index for x in back.experiments] == [0, 1, 2, 3, 4]
    assert [x.request.experiment_id for x in back.experiments] == [f"exp-{i}" for i in range(5)]
    times = [x.log_time_ns for x in back.experiments]
    assert times == sorted(times)
    with open(killed_log, "rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.channels) == len(ls.CHANNEL_SCHEMAS)  # no duplicate channels


def test_concurrent_writers_share_one_mcap_writer(tmp_path):
    path = tmp_path / "threads.mcap"
    with JobLog(path, "j") as log:

        def experiments() -> None:
            for i in range(20):
                log.write_experiment(*make_pair(i, n=50))

        def events() -> None:
            for i in range(200):
                log.write_event("tick", data={"i": i})

        threads = [threading.Thread(target=experiments), threading.Thread(target=events)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    back = read_log(path)
    assert [x.index for x in back.experiments] == list(range(20))
    assert sorted(e.data["i"] for e in back.events) == list(range(200))


def test_a_job_that_raises_still_gets_a_finished_log_saying_why(tmp_path):
    path = tmp_path / "err.mcap"
    with pytest.raises(ZeroDivisionError), JobLog(path, "j") as log:
        log.write_experiment(*make_pair(0))
        _ = 1 / 0
    back = read_log(path)
    assert back.complete and len(back.experiments) == 1
    assert back.events[-1].kind == "error" and "ZeroDivisionError" in back.events[-1].message


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_log(p)
    os.truncate(p, 0)
    assert read_log(p).experiments == []


def test_a_batch_of_feasibility_verdicts_is_the_same_records_as_one_call_each(tmp_path):
    """write_feasibilities (one call for a certified batch) writes what write_feasibility
    writes for each candidate, in order; a batch whose lists disagree in length names them."""
    rng = np.random.default_rng(3)
    thetas = rng.random((5, 3))
    thetas[2, 1] = np.nan
    ok = [True, False, False, True, False]
    why = [[], ["modulus margin: |S| >= 7.1 dB"], ["nyquist: unstable", "x"], [], ["y"]]
    det = [None, {"certificate": "rejected"}, None, {"certificate": "certified"}, {}]
    with JobLog(tmp_path / "one.mcap", "j") as log:
        for t, a, r, d in zip(thetas, ok, why, det, strict=True):
            log.write_feasibility(t, a, r, theta_names=THETA_NAMES, details=d)
    with JobLog(tmp_path / "batch.mcap", "j") as log:
        log.write_feasibilities(thetas, ok, why, theta_names=THETA_NAMES, details=det)
        log.write_feasibilities(thetas[:0], [], [], theta_names=THETA_NAMES)  # nothing written
        with pytest.raises(ValueError, match="expected 2 of each"):
            log.write_feasibilities(thetas[:2], ok[:2], why[:1])
        with pytest.raises(ValueError, match="theta_names: 3 names for 2 values"):
            log.write_feasibilities(thetas[:2, :2], ok[:2], why[:2], theta_names=THETA_NAMES)
    one, batch = read_log(tmp_path / "one.mcap"), read_log(tmp_path / "batch.mcap")
    assert len(batch.feasibility) == 5
    # one message for the batch (its records share their log time)
    assert one.n_messages - batch.n_messages == 4
    assert len({v.log_time_ns for v in batch.feasibility}) == 1
    for a, b in zip(one.feasibility, batch.feasibility, strict=True):
        np.testing.assert_array_equal(a.theta, b.theta)
        assert (a.theta_names, a.accepted, a.reasons, a.details) == (
            b.theta_names,
            b.accepted,
            b.reasons,
            b.details,
        )


def test_a_log_of_format_1_is_continued_as_format_2_and_others_are_refused(tmp_path):
    """JobLog.resume continues a version-1 log (2 adds only the batch channel): the old records
    stay, new batches join them, and the file then says version 2; a version it does not
    know is refused with the versions it continues, the file untouched."""
    import shutil

    from mcap.writer import Writer

    old = tmp_path / "old.mcap"
    shutil.copy(REPO / "tests" / "data" / "pre_interface_job.mcap", old)
    before = read_log(old)
    assert before.log_format_version == 1 and before.feasibility
    log = JobLog.resume(old)
    assert log.previous.log_format_version == 1
    log.write_feasibilities([[1.0, 2.0, 3.0, 4.0]], [False], [["modulus margin"]])
    log.close()
    after = read_log(old)
    assert after.log_format_version == ls.LOG_FORMAT_VERSION == 2
    assert len(after.feasibility) == len(before.feasibility) + 1
    assert after.feasibility[-1].reasons == ["modulus margin"]
    assert [x.request.experiment_id for x in after.experiments] == [
        x.request.experiment_id for x in before.experiments
    ]

    odd = tmp_path / "odd.mcap"
    with open(odd, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("settle.job", {"job_id": "j", "log_format_version": "0"})
        w.finish()
    data = odd.read_bytes()
    with pytest.raises(ValueError, match="log format version 0, this writer continues only "
                                         "versions 1, 2"):  # fmt: skip
        JobLog.resume(odd)
    assert odd.read_bytes() == data
