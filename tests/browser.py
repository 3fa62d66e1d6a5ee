"""Headless Chromium from the Debian package, driven by Playwright for Python.

Playwright cannot download its own browser builds here, so it launches ``/usr/bin/chromium``
(``apt-get install chromium``; ``.ci/run`` installs it when missing). A missing browser is an
error, never a skip: a CI run without it must fail loudly.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

CHROMIUM = Path(os.environ.get("SETTLE_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]  # fmt: skip


def _niced(nice: int, directory: str) -> str:
    """A launcher running Chromium at niceness ``nice`` (raising a priority needs root; without
    it ``nice`` warns and runs it unchanged)."""
    path = Path(directory) / "chromium"
    path.write_text(f'#!/bin/sh\nexec nice -n {nice} {CHROMIUM} "$@"\n')
    path.chmod(0o755)
    return str(path)


@contextmanager
def chromium_page(width: int = 1400, height: int = 1000, nice: int = 0) -> Iterator:
    """A fresh page in a headless Chromium (at ``nice`` relative to this process); raises
    RuntimeError when the browser is missing."""
    from playwright.sync_api import sync_playwright

    if not CHROMIUM.exists():
        raise RuntimeError(
            f"{CHROMIUM} not found: install it with `apt-get update && apt-get install -y "
            "chromium` (.ci/run does), or point SETTLE_CHROMIUM at a Chromium binary"
        )
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as pw:
        exe = _niced(nice, tmp) if nice else str(CHROMIUM)
        browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            ctx = browser.new_context(viewport={"width": width, "height": height})
            yield ctx.new_page()
        finally:
            browser.close()
