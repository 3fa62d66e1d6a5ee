"""The README's dashboard screenshots: ``python -m tests.dashboard_screenshots docs/``.

Starts ``settle serve --embedded-axis wb-ref``, starts the demo job from the page, shoots the
live view while it tunes, then the analysis views once it is done (headless Chromium, as the
browser tests drive it).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from services.commands.demo import demo_spec
from tests.api_server import ServeProcess
from tests.browser import chromium_page

# the sticky header would cover the top of element shots
_STATIC_HEADER = "header, aside { position: static !important; }"


def shoot(out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    shots = []
    with tempfile.TemporaryDirectory() as runs:
        srv = ServeProcess(Path(runs))
        try:
            srv.wait_ready()
            with chromium_page(width=1360, height=900) as page:
                page.goto(srv.url + "/")
                page.add_style_tag(content=_STATIC_HEADER)
                page.click("#new-job-open")
                budget = demo_spec().budget.max_experiments
                page.wait_for_function(
                    f"document.querySelector('#spec').value.includes('{budget}')"
                )
                shots.append(out / "dashboard-new-job.png")
                page.screenshot(path=shots[-1])
                page.click("#start")
                page.wait_for_function(
                    "(() => { const m = window.settleDashboard.model;"
                    " return m.job && m.job.progress.experiments > 100; })()",
                    timeout=300_000,
                )
                page.wait_for_timeout(1500)
                shots.append(out / "dashboard-live.png")
                page.screenshot(path=shots[-1])
                page.wait_for_function(
                    "document.querySelector('#job-state').textContent === 'done'", timeout=300_000
                )
                page.wait_for_function("window.settleDashboard.charts['chart-val'] !== undefined")
                page.wait_for_timeout(1000)
                for name, sel in [("job", "#job"), ("analysis", "#analysis"), ("best", "#best")]:
                    shots.append(out / f"dashboard-{name}.png")
                    page.locator(sel).screenshot(path=shots[-1])
                page.select_option("#f-kind", "esc")
                page.click("#experiments th[data-key=settling_s]")
                page.wait_for_timeout(300)
                page.click("#experiments tbody tr:nth-child(1)")
                page.wait_for_function("window.settleDashboard.model.trace !== null")
                page.wait_for_timeout(500)
                shots.append(out / "dashboard-experiments.png")
                page.locator("#experiments-section").screenshot(path=shots[-1])
        finally:
            srv.stop()
    return shots


if __name__ == "__main__":
    for p in shoot(Path(sys.argv[1] if len(sys.argv) > 1 else "docs")):
        print(p)
