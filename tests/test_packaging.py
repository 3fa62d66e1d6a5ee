"""The wheel is what the Docker image installs: build it, install it in a fresh venv outside the
checkout, and run ``settle serve`` (dashboard, docs, a short job) and ``settle run`` from it.

The fresh venv gets the dev venv's third-party packages through a ``.pth`` path line (a path line
adds the directory only: the editable install's import hook there is not run), so our own
packages come from the wheel alone; the test asserts that.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import site
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from services.embedded import free_port
from tests.job_specs import PID_LOWER, PID_UPPER, fast_job
from tests.process_helpers import alive, descendants, until

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> dict:
    """A venv outside the checkout with the wheel installed; its paths and environment."""
    root = tmp_path_factory.mktemp("wheel")
    # built from the tracked files only, as the Docker build context is (and pip's in-tree
    # build/ directory lands in the copy, not the checkout)
    src = root / "src"
    tracked = subprocess.run(
        ["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    for rel in tracked:
        if (REPO / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, src / rel)
    dist = root / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)],
        check=True, capture_output=True,
    )  # fmt: skip
    (wheel,) = dist.glob("settle_tuner-*.whl")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    out = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import site; print(site.getsitepackages()[0])"],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    fresh_site = Path(out.stdout.strip())
    (fresh_site / "dev_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install",
         "--no-deps", "--no-index", "-q", str(wheel)],
        check=True, capture_output=True,
    )  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "SETTLE_API_TOKEN")}
    work = root / "work"
    work.mkdir()
    return {"venv": venv, "site": fresh_site, "env": env, "cwd": work, "wheel": wheel}


def _settle(fresh: dict, *args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(fresh["venv"] / "bin" / "settle"), *args], cwd=fresh["cwd"], env=fresh["env"],
        capture_output=True, text=True, **kw,
    )  # fmt: skip


def test_the_wheel_carries_the_data_files_and_the_license(fresh):
    import zipfile

    names = set(zipfile.ZipFile(fresh["wheel"]).namelist())
    static = ("index.html", "dashboard.js", "dashboard.css")
    for need in [f"services/api/static/{f}" for f in static] + ["sim_backend/stages/wb_ref.toml"]:
        assert need in names, need
    assert any(n.endswith("licenses/LICENSE") for n in names)
    # every data file of the checkout's packages is in the wheel
    tracked = subprocess.run(
        ["git", "ls-files", "hal", "optimizer", "sim_backend", "services"], cwd=REPO,
        capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    assert {t for t in tracked if not t.endswith(".py")} <= names


def test_installed_package_comes_from_the_wheel_and_knows_its_version(fresh):
    code = "import services, hal, sim_backend; print(services.__file__, hal.__file__)"
    out = subprocess.run(
        [str(fresh["venv"] / "bin" / "python"), "-c", code], cwd=fresh["cwd"],
        env=fresh["env"], capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    assert all(p.startswith(str(fresh["site"])) for p in out), out
    v = _settle(fresh, "--version")
    assert v.returncode == 0 and v.stdout.strip() == "settle 0.1.0", v


def test_serve_and_run_from_the_installed_wheel(fresh):
    runs = fresh["cwd"] / "runs"
    port = free_port()
    proc = subprocess.Popen(
        [str(fresh["venv"] / "bin" / "settle"), "serve", "--port", str(port), "--embedded-axis",
         "wb-ref", "--runs-dir", str(runs), "--log-level", "warning"],
        cwd=fresh["cwd"], env=fresh["env"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        start_new_session=True,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:

        def ready() -> bool:
            if proc.poll() is not None:
                raise AssertionError(proc.stderr.read().decode())
            try:
                return httpx.get(f"{url}/health", timeout=1).json()["axes_alive"] == 1
            except httpx.HTTPError:
                return False

        until(ready, 120, "settle serve from the wheel", 0.2)
        with httpx.Client(base_url=url, timeout=30) as http:
            assert http.get("/").status_code == 200
            assert "dashboard.js" in http.get("/").text
            assert http.get("/static/dashboard.js").status_code == 200
            assert http.get("/docs").status_code == 200
            spec = fast_job("wb-ref", 4)
            r = http.post("/jobs", json=spec)
            assert r.status_code == 201, r.text
            job_id = r.json()["id"]
            job = until(
                lambda: (j := http.get(f"/jobs/{job_id}").json())["state"] in ("done", "failed")
                and j, 120, "job end", 0.2,
            )  # fmt: skip
            assert job["state"] == "done", job["error"]
            assert job["result"]["tuner"]["experiments"] == 4
        node_pids = descendants(proc.pid)
        assert node_pids, "the embedded node runs as a child"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        code = proc.wait(30)
    assert code == 0
    until(lambda: not any(alive(p) for p in node_pids), 10, "embedded node gone")

    job_file = fresh["cwd"] / "job.toml"
    job_file.write_text(
        'baselines = []\n[axis]\nmachine = "wb-001"\nendpoint = "embedded"\n'
        f"[controller]\nsearch = 'pid'\nlower = {PID_LOWER}\nupper = {PID_UPPER}\n"
        "[task]\ndwell_s = 0.015\nvalidation_dwell_s = 0.03\n"
        "[budget]\nmax_experiments = 3\nmax_experiments_per_tau = 3\n"
    )
    t0 = time.monotonic()
    run = _settle(fresh, "run", str(job_file), "--runs-dir", str(runs), "--json", timeout=300)
    assert run.returncode == 0, run.stderr
    doc = json.loads(run.stdout)  # exactly one JSON document on stdout
    assert doc["state"] == "done" and doc["machine"] == "wb-001", time.monotonic() - t0
    assert (runs / doc["job_id"] / "job.mcap").exists()


def test_every_repository_path_the_readme_names_exists():
    import re

    text = (REPO / "README.md").read_text()
    tops = ("hal/", "optimizer/", "services/", "sim_backend/", "docker/", "tests/", ".ci/")
    named = {m for m in re.findall(r"`([A-Za-z0-9_./-]+)`", text) if m.startswith(tops)}
    named |= {m for m in re.findall(r"`([A-Z]+[A-Za-z.]*)`", text) if m in ("LICENSE",)}
    assert named, "the README names files"
    missing = sorted(p for p in named if not (REPO / p.split("::")[0]).exists())
    assert not missing, missing
