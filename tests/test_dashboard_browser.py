"""The dashboard in a real browser: headless Chromium (Debian package) driven by Playwright,
against a real ``settle serve --embedded-axis wb-ref`` on a free port.

Three jobs, all started from the page: one (the spec the page offers, the PID demo's) is paused,
resumed and cancelled with the page's buttons; a short CMA-ES job shows its tuned controller;
the third is the demo job of 800 experiments that issue 14's speed goal names, flat out:
``settle demo --controller higs`` (the PID demo's budget is 200 since issue 18; a family
without a ``demo_budget`` gets 800 and spends them all), during which every main-thread task
longer than 50 ms is recorded with a PerformanceObserver. A missing Chromium fails these tests
(``tests/browser.py``); ``.ci/run`` installs it.

The goal "no main-thread task over 200 ms" is checked on the main thread's CPU time per task,
from Chromium's own trace (``RunTask`` events, thread time): on an engineer's desk the browser
has a PC of its own, here it shares 2 cores with a job running flat out and whatever else the
machine runs, so a task's wall time (what the PerformanceObserver sees, printed with ``-s``)
also counts the time the scheduler gave to other processes. On a quiet machine (1-minute load
average below ``QUIET_LOAD`` at the job's end) the wall time is asserted too.
"""

from __future__ import annotations

import json
import os
import time

import pytest

from optimizer.tuning import registry
from services.commands.demo import OTHER_BUDGET, demo_spec
from tests.api_server import http_client, serving
from tests.browser import chromium_page
from tests.confirmations import RESERVE as CONFIRM_RESERVE
from tests.confirmations import repeats as confirmation_repeats

# Issue 14's goals for the flat-out demo job of 800 experiments.
MAX_TASK_MS = 200.0
MAX_RESULT_DELAY_S = 2.0
FLAT_OUT_FAMILY = "higs"
# Playwright's default polling runs a check on every animation frame, which makes the page
# render a frame each time: polling the long waits less often keeps that load off the page.
POLL_MS = 250
# The job, its axis node and the browser keep about 1.5 of the cores busy; a 1-minute load average
# below this means nobody else ran, and the long tasks' wall time is asserted too.
QUIET_LOAD = len(os.sched_getaffinity(0)) + 1.0

# Every task over 50 ms (the long-task threshold) from the first paint on.
LONG_TASKS = """
window.__longTasks = [];
new PerformanceObserver((list) => {
  for (const e of list.getEntries()) window.__longTasks.push([e.startTime, e.duration]);
}).observe({ type: "longtask", buffered: true });
"""


# On an engineer's desk the dashboard has a PC of its own; here the service, its axis node and
# the flat-out job share the 2 cores with the browser. At niceness 10 they yield the cores to the
# browser when it has work, as a separate machine would, so a long task's wall time is the
# page's own work (on the quiet machine at equal priority one task in ~20 000 waited 215 ms wall
# for 60 ms of CPU, behind the job's worker).
SERVICE_NICE = 10


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serving(tmp_path_factory.mktemp("runs"), nice=SERVICE_NICE) as srv:
        yield srv


@pytest.fixture(scope="module")
def api(server):
    with http_client(server) as c:
        yield c


@pytest.fixture()
def page(server):
    with chromium_page() as p:
        errors: list[str] = []
        p.on("pageerror", lambda e: errors.append(str(e)))
        p.add_init_script(LONG_TASKS)
        p.goto(server.url + "/")
        yield p
        assert not errors, errors


def _main_thread_tasks(trace: bytes) -> tuple[list[tuple[float, float]], list[str]]:
    """``(wall ms, CPU ms)`` of every task on the renderer's main thread in a Chromium trace, and
    what the trace saw inside the longest one (CPU time): its events over 2 ms, ``name[what]
    wall/CPU ms``. Time a task spends after them is the canvases' rasterisation at the end of
    the task (``CanvasRenderingContext2D::FinalizeFrame``, category ``blink``, not recorded
    here: it makes the trace several times larger)."""
    events = json.loads(trace)["traceEvents"]
    main = {
        (e["pid"], e["tid"])
        for e in events
        if e.get("name") == "thread_name" and e["args"].get("name") == "CrRendererMain"
    }
    on_main = [e for e in events if e.get("ph") == "X" and (e["pid"], e["tid"]) in main]
    tasks = [e for e in on_main if e["name"] == "RunTask"]
    if not tasks:
        return [], []
    worst = max(tasks, key=lambda e: e.get("tdur", e["dur"]))
    inside = []
    for e in on_main:
        if e is worst or not worst["ts"] <= e["ts"] < worst["ts"] + worst["dur"] or e["dur"] < 2e3:
            continue
        d = (e.get("args") or {}).get("data") or {}
        what = d.get("functionName") or d.get("type") or d.get("url", "")
        inside.append(
            f"+{(e['ts'] - worst['ts']) / 1e3:.0f} {e['name']}[{what}] "
            f"{e['dur'] / 1e3:.0f}/{e.get('tdur', e['dur']) / 1e3:.0f}"
        )
    times = [(e["dur"] / 1e3, e.get("tdur", e["dur"]) / 1e3) for e in tasks]
    return times, inside[:12]


def _model(page, expr: str):
    return page.evaluate(f"() => {{ const m = window.settleDashboard.model; return {expr}; }}")


def _start_from_page(page, edit=None) -> str:
    """Open the new-job form, check it offers the demo's spec, optionally edit it, start."""
    page.click("#new-job-open")
    page.wait_for_function("document.querySelector('#spec').value.includes('max_experiments')")
    spec = json.loads(page.input_value("#spec"))
    if edit is not None:
        spec = edit(spec)
        page.fill("#spec", json.dumps(spec))
    page.click("#start")
    page.wait_for_function("location.hash.startsWith('#job=')")
    return page.evaluate("() => decodeURIComponent(location.hash.slice(5))")


def _state_badge(page, state: str, timeout_s: float = 60.0) -> None:
    page.wait_for_function(
        f"document.querySelector('#job-state').textContent === '{state}'",
        timeout=timeout_s * 1e3, polling=POLL_MS,
    )  # fmt: skip


def _enabled(page) -> set[str]:
    return set(
        page.eval_on_selector_all(
            "#job-actions button", "bs => bs.filter(b => !b.disabled).map(b => b.dataset.action)"
        )
    )


def test_page_offers_the_demo_spec_and_controls_a_job(page, api):
    offered = api.get("/jobs/demo-spec").json()
    demo = demo_spec()
    pid_budget = registry.tuning_class("pid").demo_budget  # the plan's, the default family's
    assert offered["budget"]["max_experiments"] == pid_budget == demo.budget.max_experiments
    assert offered["task"] == demo.task.model_dump(mode="json")
    assert offered["budget"] == demo.budget.model_dump(mode="json")
    page.click("#new-job-open")
    page.wait_for_function("document.querySelector('#spec').value.includes('max_experiments')")
    assert json.loads(page.input_value("#spec")) == offered
    page.click("#new-job-close")

    job_id = _start_from_page(page)
    # the tuning phase, with experiments arriving, before pausing
    page.wait_for_function(
        "(() => { const m = window.settleDashboard.model;"
        " return m.job && m.job.progress.phase === 'esc' && m.rows.length > 5; })()",
        timeout=90_000,
    )
    assert _enabled(page) == {"pause", "cancel"}
    page.click("#job-actions button[data-action=pause]")
    _state_badge(page, "paused")
    assert _enabled(page) == {"resume", "cancel"}
    n = api.get(f"/jobs/{job_id}").json()["experiments"]
    time.sleep(1.0)
    assert api.get(f"/jobs/{job_id}").json()["experiments"] == n, "a paused job ran experiments"
    page.click("#job-actions button[data-action=resume]")
    _state_badge(page, "running")
    page.wait_for_function(
        f"window.settleDashboard.model.rows.length > {n + 3}", timeout=60_000
    )  # it goes on
    page.click("#job-actions button[data-action=cancel]")
    _state_badge(page, "cancelled")
    assert _enabled(page) == set()
    assert api.get(f"/jobs/{job_id}").json()["state"] == "cancelled"
    # the axis is free again, and the page says so; its FRF button measures and plots
    page.wait_for_function(
        "[...document.querySelectorAll('#axes tbody td')].some(t => t.textContent === 'idle')",
        timeout=15_000,
    )
    page.click("#axes button:not([disabled])")
    page.wait_for_function(  # the measurement's answer, or its error, in the axes panel
        "!document.querySelector('#axis-status').textContent.startsWith('measuring')",
        timeout=90_000,
    )
    status = page.text_content("#axis-status")
    assert status.startswith("FRF of wb-ref/x: ok"), status
    page.wait_for_function(  # plotted on the next render tick, and not replaced by the job's
        "document.querySelector('#bode-caption').textContent.includes('axis wb-ref/x')",
        timeout=5e3,
    )
    plotted, measured = page.evaluate(
        "[window.settleDashboard.charts['chart-bode-mag'].data[1].length,"
        " window.settleDashboard.model.bode.frequencies_hz.length]"
    )
    assert plotted == measured > 100  # FrfIn's default log grid (200 lines, duplicates merged)


def test_a_cmaes_job_shows_its_tuned_controller(page, api):
    """A job whose tuner is CMA-ES (``[controller] tuner = "cmaes"``): the progress line, the
    result's reduction and the best-controller panel name CMA-ES's design, not an ESC's."""

    def edit(spec: dict) -> dict:
        spec["controller"]["tuner"] = "cmaes"
        spec["budget"]["max_experiments"] = 24
        spec["baselines"] = ["fba"]
        return spec

    job_id = _start_from_page(page, edit)
    page.wait_for_function(
        "document.querySelector('#progress-text').textContent.includes('CMA-ES experiments')",
        timeout=90_000, polling=POLL_MS,
    )  # fmt: skip
    _state_badge(page, "done", timeout_s=180.0)
    result = api.get(f"/jobs/{job_id}").json()["result"]
    assert result["tuned"] == "CMA-ES" and list(result["controllers"]) == ["CMA-ES", "FBA"]
    # 4 of the 24 are kept for the confirmation (a fifth), spent while a controller could win
    confirmations = result["tuner"]["confirmations"]
    repeats = confirmation_repeats(confirmations)
    assert confirmations and 2 <= repeats <= 4
    assert result["controllers"]["CMA-ES"]["experiments"] == 20 + repeats
    page.wait_for_function(
        "document.querySelector('#best-name').textContent.startsWith('CMA-ES')",
        timeout=15_000, polling=POLL_MS,
    )  # fmt: skip
    drive = json.loads(page.text_content("#best-drive"))
    assert drive["controller"] == "CMA-ES"
    assert drive["theta"] == result["controllers"]["CMA-ES"]["theta"]
    assert drive["experiment_id"] == result["controllers"]["CMA-ES"]["validation_id"]
    # its first experiment is FBA's design, which settles: the best of them settles too
    assert result["reduction_vs_fba"] is not None
    assert "CMA-ES settling-time reduction" in page.text_content("#result-table")
    # the confirmation's repeats: the table's filter shows them, each naming the row of its
    # controller's first measurement; the panel lists the tuned controller's measurements
    page.select_option("#f-kind", "repeat")
    page.wait_for_function(
        f"document.querySelectorAll('#experiments tbody tr').length === {repeats}",
        timeout=15_000, polling=POLL_MS,
    )  # fmt: skip
    kinds = page.eval_on_selector_all(
        "#experiments tbody tr td:nth-child(2)", "tds => tds.map(t => t.textContent)"
    )
    firsts = {int(k.removeprefix("repeat of #")) for k in kinds}
    assert len(kinds) == repeats and len(firsts) == len(confirmations), kinds
    chosen = next(c for c in confirmations if c["theta"] == drive["theta"])
    shown = ", ".join(f"{v:.3f}" for v in chosen["settling_ms"])
    assert f"measured in tuning: {shown} ms" in page.text_content("#best-facts")


def _flat_out_spec(offered: dict) -> dict:
    """The demo job of 800 experiments (``settle demo --controller higs``), as the page's
    default spec is written (``GET /jobs/demo-spec``)."""
    demo = demo_spec(controller=FLAT_OUT_FAMILY)
    assert demo.budget.max_experiments == OTHER_BUDGET == 800
    spec = demo.model_dump(mode="json", exclude={"axis": {"endpoint"}})
    assert spec["task"] == offered["task"]  # the same task as the PID demo's
    return spec


def test_flat_out_demo_job_never_blocks_and_shows_the_result_at_once(page, api, server):
    browser = page.context.browser
    browser.start_tracing(
        page=page, categories=["devtools.timeline", "disabled-by-default-devtools.timeline"]
    )
    job_id = _start_from_page(page, _flat_out_spec)
    t_start = page.evaluate("performance.now()")
    _state_badge(page, "done", timeout_s=600)
    load = os.getloadavg()[0]  # over the last minute of the job
    tasks_cpu, worst_inside = _main_thread_tasks(browser.stop_tracing())
    rec = api.get(f"/jobs/{job_id}").json()
    assert rec["state"] == "done"
    # it searched to the budget less the confirmation's reserve, then confirmed
    tuner = rec["result"]["tuner"]
    assert tuner["stop_reason"] == "max_experiments" and tuner["confirmations"]
    repeats = confirmation_repeats(tuner["confirmations"])
    assert tuner["experiments"] == OTHER_BUDGET - CONFIRM_RESERVE + repeats
    # the result table appears within 2 s of the job's end (same machine clock)
    page.wait_for_selector("#result tr:nth-child(2)", timeout=5_000)
    # each controller's two validations: the 200 ms window and the task's own dwell
    cells = page.evaluate(
        "[...document.querySelectorAll('#result tr')]"
        ".map(r => [...r.children].map(c => c.textContent))"
    )
    assert cells[0][1:3] == ["worst settling time (validation)", "on the task's dwell"]
    for name, *shown in cells[1:]:
        c = rec["result"]["controllers"][name]
        ms = c["task_settling_ms"]
        if ms is None:
            assert shown[1] == "—"
        elif c["task_censored"]:
            assert shown[1].startswith("not settled (≥ "), shown
        else:
            assert shown[1] == f"{ms:.3f} ms"
    shown_ms = _model(page, "m.resultShownAt")
    delay_s = shown_ms / 1e3 - rec["updated"]
    tasks = page.evaluate("window.__longTasks")
    during = sorted(d for s, d in tasks if s >= t_start)
    cpu = sorted(c for _, c in tasks_cpu)
    wall_of_worst = max(tasks_cpu, key=lambda t: t[1])[0]
    print(
        f"\nflat-out job {job_id}: {rec['experiments']} experiments, result shown "
        f"{delay_s:.2f} s after the end; main-thread tasks {len(cpu)}, longest CPU "
        f"{cpu[-1]:.0f} ms ({wall_of_worst:.0f} ms wall; next {[round(c) for c in cpu[-5:-1]]}), "
        f"total CPU {sum(cpu) / 1e3:.1f} s; long tasks (wall, observer) {len(during)}, longest "
        f"{[round(d) for d in during[-5:]]} ms; render steps (ms) {_model(page, 'm.renderMaxMs')}; "
        f"load average {load:.1f} at the end"
        f"\nin the longest CPU task: {worst_inside}"
    )
    assert len(cpu) > 1000  # the trace saw the page at work (thousands of events arrived)
    assert cpu[-1] < MAX_TASK_MS, (cpu[-5:], worst_inside)
    assert delay_s < MAX_RESULT_DELAY_S
    if load < QUIET_LOAD:  # nothing else running: the wall time is the page's own work
        assert max(during, default=0.0) < MAX_TASK_MS, during[-5:]

    # every logged experiment is in the page's model, fetched incrementally
    n_logged = len(api.get(f"/jobs/{job_id}/experiments").json())
    page.wait_for_function(f"window.settleDashboard.model.rows.length === {n_logged}")
    # the plots have data: convergence, J*, Bode, Nyquist, |S|, the validation traces
    page.wait_for_function("window.settleDashboard.charts['chart-val'] !== undefined", timeout=15e3)
    lengths = page.evaluate(
        """() => { const c = window.settleDashboard.charts; const n = (id, i) => {
             const d = c[id].data[i]; return Array.isArray(d[0]) ? d[0].length : d.length; };
           return { best: n('chart-best', 0), j: n('chart-j', 0), bode: n('chart-bode-mag', 1),
                    nyq: c['chart-nyquist'].data.length, nyqEsc: n('chart-nyquist', 3),
                    sens: c['chart-sens'].data.length, val: c['chart-val'].data.length }; }"""
    )
    loop = api.get(f"/jobs/{job_id}/loop").json()
    n_lines = len(loop["frf"]["frequencies_hz"])
    assert lengths["best"] == rec["result"]["tuner"]["experiments"]
    assert lengths["bode"] == n_lines and lengths["nyqEsc"] == n_lines
    # J* per DIRECT batch, one point per (experiments, tau) run: the tuner logs ~20 iterations
    # per experiment (candidates certified on the FRF), the chart needs at most one per run
    its = page.evaluate("window.settleDashboard.model.iterations")
    runs = {(x, tau) for x, _, tau in its}
    assert len(runs) == len(its) == lengths["j"] and 100 < lengths["j"] <= OTHER_BUDGET + 50
    # one curve per controller the loop view has (ESC-HIGS, FBA-linear; FBA-HIGS was not
    # certified), + the circle and -1 on the Nyquist, the bound on |S|, +-e_b on the traces
    names = list(loop["controllers"])
    validated = [n for n, c in loop["controllers"].items() if c.get("experiment_id")]
    assert names[0].startswith("ESC") and len(names) >= 2
    assert lengths["nyq"] == 3 + len(names) and lengths["sens"] == 2 + len(names)
    assert lengths["val"] == 3 + len(validated)
    # the best controller: parameters with units and the drive's sections
    drive = json.loads(page.text_content("#best-drive"))
    assert drive["controller"] == names[0] and drive["drive"]["fs_hz"] == 10_000.0
    assert drive["theta"] == rec["result"]["controllers"][names[0]]["theta"]
    pid_rows = 4 if drive["pid_kp_ki_kd_f"] else 0  # a PID's kp, ki, kd, f
    assert page.locator("#best-params tbody tr").count() == len(drive["theta"]) + pid_rows

    # never a censored window length shown as a settling time
    cells_js = "[...document.querySelectorAll('#experiments tbody tr td:nth-child(4)')]"
    page.select_option("#f-result", "unsettled")
    page.wait_for_function(  # the table redraws on the next render tick
        f"{cells_js}.length > 0 && {cells_js}.every(t => t.textContent.startsWith('not settled'))",
        timeout=5e3,
    )
    # sort by settling time: settled ones first, ascending
    page.select_option("#f-result", "settled")
    page.click("#experiments th[data-key=settling_s]")
    page.wait_for_function(
        f"{cells_js}.length > 2 && {cells_js}.every((t, i, a) => i === 0 ||"
        " parseFloat(a[i - 1].textContent) <= parseFloat(t.textContent))",
        timeout=5e3,
    )

    # a click opens a trace; the plot has its samples and the bound
    page.click("#experiments tbody tr:nth-child(1)")
    page.wait_for_function("window.settleDashboard.model.trace !== null", timeout=10_000)
    eid = _model(page, "m.trace.experiment_id")
    assert eid == _model(page, "m.traceId") and f"exp={eid}" in page.evaluate("location.hash")
    trace = api.get(f"/jobs/{job_id}/traces/{eid}").json()
    # the model holds the trace at once, the chart is drawn at the page's next render tick
    page.wait_for_function(
        "(c => c !== undefined && c.data[1].length > 0)"
        "(window.settleDashboard.charts['chart-trace'])",
        timeout=10_000,
    )
    n_trace = page.evaluate("window.settleDashboard.charts['chart-trace'].data[1].length")
    assert n_trace == len(trace["e"]) > 1000
    assert eid in page.text_content("#trace-caption")

    # the job list finds it; a deep link in a fresh page opens job and experiment
    page.fill("#job-search", job_id[-4:])
    page.wait_for_function(
        f"[...document.querySelectorAll('#jobs a')].some(a => a.textContent.includes('{job_id}'))"
    )
    fresh = page.context.browser.new_context().new_page()
    fresh.goto(f"{server.url}/#job={job_id}&exp={eid}")
    fresh.wait_for_function(
        "window.settleDashboard.model.trace &&"
        f" window.settleDashboard.model.trace.experiment_id === '{eid}'",
        timeout=15_000,
    )
    # the model has the trace; the header is drawn by the page's 100 ms render interval, which
    # under load came after a bare read of it once (the test's race, not the page's)
    fresh.wait_for_function(
        "document.querySelector('#job-state').textContent === 'done'", timeout=10_000
    )
    fresh.context.close()


def test_job_list_pages_newest_first_and_unknown_ids_are_404(api):
    jobs = api.get("/jobs").json()
    assert len(jobs) >= 2
    newest_first = sorted(jobs, key=lambda j: j["created"], reverse=True)
    page1 = api.get("/jobs/search", params={"limit": 1}).json()
    page2 = api.get("/jobs/search", params={"limit": 1, "offset": 1}).json()
    assert page1["total"] == len(jobs) and page1["offset"] == 0
    assert [page1["jobs"][0]["id"], page2["jobs"][0]["id"]] == [j["id"] for j in newest_first[:2]]
    done = api.get("/jobs/search", params={"q": "DONE"}).json()
    assert {j["state"] for j in done["jobs"]} == {"done"} and done["total"] >= 1
    assert api.get("/jobs/search", params={"q": "no-such-job"}).json() == {
        "total": 0,
        "offset": 0,
        "jobs": [],
    }
    r = api.get("/jobs/search", params={"limit": 0})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "limit"]
    for path in ("/jobs/nope/live", "/jobs/nope/loop", "/jobs/nope/traces/x"):
        assert api.get(path).status_code == 404, path
    known = newest_first[0]["id"]
    r = api.get(f"/jobs/{known}/traces/no-such-experiment")
    assert r.status_code == 404 and "experiment_id" in r.json()["detail"]
    r = api.get(f"/jobs/{known}/live", params={"since": -1})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "since"]
