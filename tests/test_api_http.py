"""The REST service end to end: a real ``settle serve`` process (uvicorn) with an embedded
simulated axis node subprocess, called over HTTP with httpx.

One server for the module, with ``SETTLE_API_TOKEN`` set, so every call below also proves that
the token is accepted; the auth test calls without it.
"""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from services.mcap_log import read_log
from tests.api_server import ServeProcess

TOKEN = "test-token-5f1c"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ServeProcess(tmp_path_factory.mktemp("runs"), token=TOKEN)
    try:
        srv.wait_ready()
        yield srv
    finally:
        code = srv.stop()
        # the lifespan must close the Zenoh session, or the process hangs at exit
        assert code == 0, srv.output() if code is None else f"exit code {code}"


@pytest.fixture(scope="module")
def api(server):
    with httpx.Client(base_url=server.url, headers=server.headers(), timeout=30.0) as c:
        yield c


def test_health_needs_no_token_and_reports_the_axis(server):
    h = httpx.get(f"{server.url}/health", timeout=5.0)
    assert h.status_code == 200
    body = h.json()
    assert body["status"] == "ok" and body["zenoh"] is True
    assert body["axes_alive"] == 1 and body["auth"] is True


def test_every_other_route_needs_the_bearer_token(server):
    for method, path in [("GET", "/axes"), ("GET", "/axes/wb-ref/x"), ("GET", "/jobs"),
                         ("POST", "/jobs"), ("GET", "/jobs/x/events")]:  # fmt: skip
        r = httpx.request(method, f"{server.url}{path}", timeout=5.0)
        assert r.status_code == 401, (method, path, r.text)
        assert r.headers["www-authenticate"].startswith("Bearer")
    wrong = {"Authorization": "Bearer not-the-token"}
    assert httpx.get(f"{server.url}/axes", headers=wrong, timeout=5.0).status_code == 401


def test_axes_list_shows_the_live_node(api):
    axes = api.get("/axes").json()
    assert [(a["machine"], a["axis"]) for a in axes] == [("wb-ref", "x")]
    assert axes[0]["busy"] is False


def test_axis_info_and_unknown_axis(api):
    info = api.get("/axes/wb-ref/x")
    assert info.status_code == 200
    assert info.json()["fs_hz"] == 10_000.0 and info.json()["backend"] == "sim"
    missing = api.get("/axes/wb-999/x")
    assert missing.status_code == 404 and "wb-999/x" in missing.json()["detail"]
    assert api.post("/axes/wb-999/x/frf", json={}).status_code == 404


def test_frf_shows_the_rigid_body_mass_line(api):
    body = {"f_min_hz": 10, "f_max_hz": 1000, "n_lines": 60, "period_samples": 2000, "periods": 3}
    r = api.post("/axes/wb-ref/x/frf", json=body)
    assert r.status_code == 200, r.text
    frf = r.json()
    assert frf["status"] == "ok"
    f = np.array(frf["frequencies_hz"])
    p = np.array(frf["re"]) + 1j * np.array(frf["im"])
    assert f.size == p.size > 10 and np.all(np.diff(f) > 0) and f[0] >= 10 and f[-1] <= 1000
    np.testing.assert_allclose(frf["magnitude_db"], 20 * np.log10(np.abs(p)), rtol=1e-9)
    # below the first mode the stage is a mass: 1/(|P| w^2) is the moving mass, ~1.5 kg
    band = (f >= 40) & (f <= 150)
    mass = np.median(1.0 / (np.abs(p[band]) * (2 * np.pi * f[band]) ** 2))
    assert 1.0 < mass < 2.5, mass


def test_frf_invalid_band_is_422_naming_the_field(api):
    r = api.post("/axes/wb-ref/x/frf", json={"f_min_hz": 100, "f_max_hz": 50})
    assert r.status_code == 422
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", "f_max_hz"] and "f_min_hz" in err["msg"]
    r = api.post("/axes/wb-ref/x/frf", json={"rms_n": -1})
    assert r.json()["detail"][0]["loc"] == ["body", "rms_n"]
    # valid on its own, but the identification PID it asks for leaves its box: 422, not 500
    r = api.post("/axes/wb-ref/x/frf", json={"id_crossover_hz": 900})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "id_crossover_hz"]


def test_dashboard_and_openapi_are_served(server):
    page = httpx.get(f"{server.url}/", timeout=5.0)
    assert page.status_code == 200 and 'id="chart-nyquist"' in page.text
    # the charting library is served from the package, not from a CDN
    lib = httpx.get(f"{server.url}/static/vendor/uplot/uPlot.iife.min.js", timeout=5.0)
    assert lib.status_code == 200 and "uPlot" in lib.text
    js = httpx.get(f"{server.url}/static/dashboard.js", timeout=5.0)
    assert js.status_code == 200 and "EventSource" in js.text
    # offline machine: the page must not pull anything from another host
    assert "http://" not in page.text and "https://" not in page.text
    spec = httpx.get(f"{server.url}/openapi.json", timeout=5.0).json()
    # this server has a token: the schema says so (and only then: tests/test_api_hostile.py)
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    assert spec["paths"]["/jobs"]["post"]["security"] == [{"HTTPBearer": []}]
    for path in ("/health", "/axes", "/axes/{machine}/{axis}/frf", "/jobs", "/jobs/{job_id}"):
        assert path in spec["paths"], path
    docs = httpx.get(f"{server.url}/docs", timeout=5.0)
    assert docs.status_code == 200 and "cdn" not in docs.text
    js_url = docs.text.split('<script src="')[1].split('"')[0]
    assert js_url.startswith("/docs-assets/")
    asset = httpx.get(f"{server.url}{js_url}", timeout=5.0)
    assert asset.status_code == 200 and "SwaggerUIBundle" in asset.text


# ---------------------------------------------------------------------------- jobs

SMALL_JOB = {
    "name": "api test",
    "axis": {"machine": "wb-ref", "axis": "x"},
    "budget": {"max_experiments": 6, "max_experiments_per_tau": 3},
    "baselines": ["fba"],
}


def sse_events(api: httpx.Client, job_id: str, stop_kind: str = "end", timeout: float = 60.0):
    """Parse the job's event stream into ``(event, data)`` pairs until ``stop_kind``."""
    events = []
    with api.stream("GET", f"/jobs/{job_id}/events", timeout=timeout) as resp:
        assert resp.status_code == 200
        assert resp.headers["content-type"].startswith("text/event-stream")
        name, data = "message", []
        for line in resp.iter_lines():
            if line.startswith("event:"):
                name = line[6:].strip()
            elif line.startswith("data:"):
                data.append(line[5:].strip())
            elif line == "" and data:
                events.append((name, json.loads("\n".join(data))))
                if name == stop_kind:
                    break
                name, data = "message", []
    return events


def test_invalid_spec_is_422_naming_the_field_path(api):
    bad = {**SMALL_JOB, "task": {"e_b_m": -1e-6}, "frf": {"f_min_hz": 100, "f_max_hz": 10},
           "budget": {"max_experimentz": 5}}  # fmt: skip
    r = api.post("/jobs", json=bad)
    assert r.status_code == 422
    locs = {tuple(e["loc"]): e["msg"] for e in r.json()["detail"]}
    assert ("body", "task", "e_b_m") in locs and "greater than 0" in locs[("body", "task", "e_b_m")]
    assert locs[("body", "frf", "f_max_hz")] == "must be > f_min_hz"
    assert ("body", "budget", "max_experimentz") in locs
    assert all(j["name"] != "api test" for j in api.get("/jobs").json())


def test_a_family_field_is_checked_by_its_own_family_over_http(api):
    """The controller section is its family's: 422 names the family's field, another family's
    field, or the unknown family."""
    cases = [
        ({"family": "higs", "plant_uncertainty": 2.0}, ("body", "controller", "plant_uncertainty")),
        ({"family": "pid", "parallel_lag": False}, ("body", "controller", "parallel_lag")),
        ({"family": "nope"}, ("body", "controller", "family")),
    ]
    for controller, loc in cases:
        r = api.post("/jobs", json={**SMALL_JOB, "controller": controller})
        assert r.status_code == 422, r.text
        assert loc in {tuple(e["loc"]) for e in r.json()["detail"]}, (loc, r.json())


def test_unknown_job_and_experiment_are_404(api):
    routes = [("GET", ""), ("POST", "/pause"), ("POST", "/resume"), ("POST", "/cancel"),
              ("GET", "/events"), ("GET", "/experiments"), ("GET", "/experiments/x"),
              ("GET", "/log")]  # fmt: skip
    for method, tail in routes:
        path = f"/jobs/nope{tail}"
        r = api.request(method, path)
        assert r.status_code == 404, (method, path, r.text)
        assert "nope" in r.json()["detail"]
    job = {**SMALL_JOB, "axis": {"machine": "wb-404", "axis": "x"}}
    r = api.post("/jobs", json=job)
    assert r.status_code == 404 and "wb-404/x" in r.json()["detail"]


def test_small_job_runs_to_completion_and_its_log_reads_back(api, tmp_path):
    r = api.post("/jobs", json=SMALL_JOB)
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    events = sse_events(api, job_id)
    kinds = [k for k, _ in events]
    assert kinds[0] == "snapshot" and kinds[-1] == "end"
    assert events[-1][1]["state"] == "done"
    phases = [d["data"]["phase"] for k, d in events if k == "phase"]
    assert phases[-1] == "done" and {"esc", "validation"} <= set(phases)
    # progress events a reader gets late are coalesced: each stands for data.coalesced of them
    streamed = [d["data"] for k, d in events if k == "experiment"]

    job = api.get(f"/jobs/{job_id}").json()
    assert job["state"] == "done" and job["result"]["controllers"]["ESC"]["experiments"] <= 6
    exps = api.get(f"/jobs/{job_id}/experiments").json()
    ids = [x["experiment_id"] for x in exps]
    assert len(ids) == job["experiments"] >= 2
    assert sum(d.get("coalesced", 1) for d in streamed) == len(ids)
    assert streamed[-1]["experiment_id"] == ids[-1]
    assert [d["experiment_id"] for d in streamed] == [
        x for x in ids if x in {d["experiment_id"] for d in streamed}
    ]  # in log order
    assert [x["index"] for x in exps] == list(range(len(exps)))

    trace = api.get(f"/jobs/{job_id}/experiments/{ids[-1]}").json()
    t, e = np.array(trace["t"]), np.array(trace["e"])
    assert t.size == e.size > 100 and trace["e_b_m"] == 1e-6
    np.testing.assert_allclose(np.diff(t), 1.0 / trace["fs_hz"], rtol=1e-9)
    assert api.get(f"/jobs/{job_id}/experiments/{job_id}-nope").status_code == 404

    resp = api.get(f"/jobs/{job_id}/log")
    assert resp.status_code == 200 and resp.content[:8] == b"\x89MCAP0\r\n"
    path = tmp_path / "job.mcap"
    path.write_bytes(resp.content)
    log = read_log(path)
    assert log.complete and log.job_id == job_id
    assert [x.request.experiment_id for x in log.experiments] == ids
    np.testing.assert_array_equal(log.experiments[-1].result.e, e)
    assert log.result is not None and log.result["job_id"] == job_id

    # a finished job: pausing, cancelling and resuming are state conflicts
    for action in ("pause", "cancel", "resume"):
        r = api.post(f"/jobs/{job_id}/{action}")
        assert r.status_code == 409, (action, r.text)


def test_cancel_a_running_job(api):
    big = {**SMALL_JOB, "name": "to cancel", "baselines": [],
           "budget": {"max_experiments": 5000, "max_experiments_per_tau": 1000}}  # fmt: skip
    job_id = api.post("/jobs", json=big).json()["id"]
    first = sse_events(api, job_id, stop_kind="experiment")
    assert first[-1][0] == "experiment"
    assert api.get("/axes").json()[0]["job_id"] == job_id
    busy = api.post("/axes/wb-ref/x/frf", json={"period_samples": 2000, "periods": 3})
    assert busy.status_code == 409 and job_id in busy.json()["detail"]

    r = api.post(f"/jobs/{job_id}/cancel")
    assert r.status_code == 200
    rest = sse_events(api, job_id)
    assert rest[-1] == ("end", {"job_id": job_id, "state": "cancelled"})
    job = api.get(f"/jobs/{job_id}").json()
    assert job["state"] == "cancelled" and job["experiments"] < 5000
    assert api.post(f"/jobs/{job_id}/resume").status_code == 409
    assert api.post(f"/jobs/{job_id}/pause").status_code == 409
    assert api.get("/axes").json()[0]["busy"] is False
