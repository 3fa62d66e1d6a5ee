"""Hostile input against a real ``settle serve`` (no token: the default), over HTTP.

Non-finite numbers, oversized bodies, file paths outside the data directory, absurd durations,
cross-site requests, the log of a running job, a second owner of the axis.
"""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest

from services.mcap_log import read_log
from tests.api_server import http_client, serving
from tests.job_specs import fast_job

JOB = fast_job("wb-ref", 4000)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serving(tmp_path_factory.mktemp("runs")) as srv:
        yield srv


@pytest.fixture(scope="module")
def api(server):
    with http_client(server) as c:
        yield c


def _post_raw(api: httpx.Client, path: str, text: str) -> httpx.Response:
    return api.post(path, content=text, headers={"content-type": "application/json"})


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_numbers_are_422_naming_the_field(api, literal):
    cases = [
        ("/jobs", f'{{"task": {{"dwell_s": {literal}}}}}', ["body", "task", "dwell_s"]),
        ("/jobs", f'{{"budget": {{"max_experiments": {literal}}}}}',
         ["body", "budget", "max_experiments"]),
        ("/jobs", f'{{"controller": {{"lower": [1, {literal}, 3, 4], "upper": [2, 3, 4, 5]}}}}',
         ["body", "controller", "lower", 1]),
        ("/jobs", f'{{"frf": {{"mass_band_hz": [{literal}, 200]}}}}',
         ["body", "frf", "mass_band_hz", 0]),
        ("/axes/wb-ref/x/frf", f'{{"f_min_hz": {literal}}}', ["body", "f_min_hz"]),
    ]  # fmt: skip
    for path, body, loc in cases:
        r = _post_raw(api, path, body)
        assert r.status_code == 422, (body, r.status_code, r.text)
        detail = r.json()["detail"]  # a JSON body, not a 500 page
        hit = [e for e in detail if e["loc"] == loc]
        assert hit, (body, detail)
        assert "finite" in hit[0]["msg"] and literal in hit[0]["msg"], hit


def test_oversized_bodies_are_413_before_parsing_and_block_nobody(server, api):
    big = "[" + ",".join(["1.0"] * 2_500_000) + "]"  # ~10 MB
    results: dict[str, float] = {}

    def health_while() -> None:
        t0 = time.perf_counter()
        for _ in range(5):
            assert httpx.get(f"{server.url}/health", timeout=5).status_code == 200
        results["health_s"] = time.perf_counter() - t0

    t = threading.Thread(target=health_while)
    t0 = time.perf_counter()
    t.start()
    r = _post_raw(api, "/jobs", big)
    results["big_s"] = time.perf_counter() - t0
    t.join()
    assert r.status_code == 413, r.text
    assert results["big_s"] < 5 and results["health_s"] < 5, results

    def chunks():  # no Content-Length: the limit counts the streamed bytes
        for _ in range(40):
            yield b" " * 50_000

    r = api.post("/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_file_paths_only_inside_the_data_directory(server, api, tmp_path):
    outside = tmp_path / "frf.npz"
    np.savez(outside, frequencies_hz=np.array([1.0, 2.0]), response=np.array([1j, 2j]))
    answers = set()
    for path in ("/etc/passwd", "/no/such/file.npz", str(outside), "../outside.npz"):
        r = api.post("/jobs", json={**JOB, "frf": {"file": path}})
        assert r.status_code == 422, (path, r.text)
        (err,) = r.json()["detail"]
        assert err["loc"] == ["body", "frf", "file"]
        answers.add(err["msg"])
    # one answer for every outside path: whether a file exists there is not revealed
    assert len(answers) == 1 and "data directory" in answers.pop()


def test_absurd_durations_and_counts_are_422_with_units(api):
    for section, field, value, unit in [("task", "dwell_s", 1e6, "s"),
                                        ("task", "distance_m", 3.0, "m"),
                                        ("tau", "hi", 10**9, "samples"),
                                        ("limits", "max_duration_s", 1e5, "s"),
                                        ("frf", "lines", 10**7, "lines")]:  # fmt: skip
        r = api.post("/jobs", json={**JOB, section: {field: value}})
        assert r.status_code == 422, r.text
        (err,) = r.json()["detail"]
        assert err["loc"] == ["body", section, field]
        assert err["msg"].startswith("at most ") and f" {unit}, got" in err["msg"], err
    r = api.post("/jobs", json={**JOB, "task": {"dwell_s": 9.0, "repetitions": 50}})
    assert r.status_code == 422 and "at most 60 s" in r.text


def test_cross_site_requests_cannot_change_state_without_a_token(server, api):
    evil = {"Origin": "http://evil.example"}
    r = api.post("/jobs", json=JOB, headers=evil)
    assert r.status_code == 403 and "Origin" in r.json()["detail"]
    assert api.post("/axes/wb-ref/x/frf", json={}, headers=evil).status_code == 403
    # DNS rebinding: the page's own origin, but under a foreign Host name
    rebound = {"Host": "evil.example:8000", "Origin": "http://evil.example:8000"}
    assert api.post("/jobs", json=JOB, headers=rebound).status_code == 403
    # reading is fine, and so is our own dashboard's origin (validation answers, not 403)
    assert api.get("/jobs", headers=evil).status_code == 200
    own = {"Origin": server.url}
    assert api.post("/jobs", json={"task": {"e_b_m": -1}}, headers=own).status_code == 422


def test_docs_are_offline_and_the_schema_requires_no_auth_without_a_token(server, api):
    assert api.get("/redoc").status_code == 404  # ReDoc would need a CDN
    schema = api.get("/openapi.json").json()
    assert "securitySchemes" not in schema.get("components", {})
    assert all("security" not in op for p in schema["paths"].values() for op in p.values())


def test_running_job_log_downloads_and_reads_back_and_the_axis_has_one_owner(server, api):
    r = api.post("/jobs", json=JOB)
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    try:
        second = api.post("/jobs", json=JOB)
        assert second.status_code == 409, second.text
        assert f"axis wb-ref/x is busy: job {job_id} since 20" in second.json()["detail"]
        seen = []
        deadline = time.monotonic() + 60
        while len(seen) < 4 and time.monotonic() < deadline:
            resp = api.get(f"/jobs/{job_id}/log")
            assert resp.status_code == 200
            assert int(resp.headers["content-length"]) == len(resp.content)
            log = _read_bytes(resp.content)
            assert log.job_id == job_id and log.spec is not None
            n = len(log.experiments)
            assert [x.index for x in log.experiments] == list(range(n))
            if n and (not seen or n > seen[-1]):
                seen.append(n)
            time.sleep(0.3)
        assert len(seen) >= 4, seen  # downloaded while it grew, each a readable prefix
    finally:
        api.post(f"/jobs/{job_id}/cancel")
        deadline = time.monotonic() + 30
        while api.get(f"/jobs/{job_id}").json()["state"] != "cancelled":
            assert time.monotonic() < deadline
            time.sleep(0.2)


def _read_bytes(data: bytes):
    import tempfile

    with tempfile.NamedTemporaryFile(suffix=".mcap") as f:
        f.write(data)
        f.flush()
        return read_log(f.name)
