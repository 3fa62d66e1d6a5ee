"""A real ``settle serve`` process on a free loopback port, with an embedded sim axis node."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from services.embedded import free_port

REPO_ROOT = Path(__file__).resolve().parents[1]


class ServeProcess:
    """``settle serve --embedded-axis MACHINE`` (or ``--endpoint ENDPOINT`` of a node that runs
    elsewhere) in its own process group; ``url`` when up."""

    def __init__(
        self,
        runs_dir: Path,
        machine: str = "wb-ref",
        token: str | None = None,
        endpoint: str | None = None,
        extra: tuple[str, ...] = (),
        axis_args: list[str] | None = None,
        nice: int = 0,
    ) -> None:
        """nice: the service's (and so its nodes' and job workers') scheduling niceness."""
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.runs_dir = runs_dir
        self.machine = machine
        self.token = token
        self._log = tempfile.TemporaryFile()
        self._final = ""  # the output once stop() closed the log
        env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
        env.pop("SETTLE_API_TOKEN", None)
        if token is not None:
            env["SETTLE_API_TOKEN"] = token
        axis = ["--endpoint", endpoint] if endpoint else ["--embedded-axis", machine]
        if axis_args is not None:  # e.g. --router R --store postgresql://... (issue 16)
            axis = list(axis_args)
        cmd = [sys.executable, "-m", "services.cli", "serve", "--port", str(self.port), *axis,
               "--runs-dir", str(runs_dir), "--log-level", "warning", *extra]  # fmt: skip
        if nice:
            cmd = ["nice", "-n", str(int(nice)), *cmd]  # nice execs it: the pid stays the service's
        self.proc = subprocess.Popen(
            cmd, cwd=REPO_ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip

    def headers(self) -> dict[str, str]:
        return {} if self.token is None else {"Authorization": f"Bearer {self.token}"}

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Until ``/health`` answers and sees the embedded axis; raises with the server log."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"settle serve exited {self.proc.returncode}: {self.output()}")
            try:
                h = httpx.get(f"{self.url}/health", timeout=1.0).json()
                if h.get("axes_alive", 0) >= 1:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"settle serve not ready in {timeout_s} s: {self.output()}")

    def output(self) -> str:
        """The server's last 3000 characters of output (also after :meth:`stop`)."""
        if self._log.closed:
            return self._final
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace")[-3000:]

    def kill9(self) -> None:
        """SIGKILL to the group: the service dies mid-whatever, nothing is closed."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT to the group (uvicorn shuts down, the lifespan closes Zenoh); SIGKILL after."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=timeout_s)
        if not self._log.closed:
            self._final = self.output()
            self._log.close()
        return self.proc.returncode


@contextmanager
def serving(runs_dir: Path, **kwargs: object) -> Iterator[ServeProcess]:
    """A ready ``settle serve`` on ``runs_dir`` (kwargs as :class:`ServeProcess`), stopped
    cleanly at the end (a non-zero exit fails the test, with the server's output)."""
    srv = ServeProcess(runs_dir, **kwargs)
    try:
        srv.wait_ready()
        yield srv
    finally:
        assert srv.stop() == 0, srv.output()


@contextmanager
def http_client(srv: ServeProcess) -> Iterator[httpx.Client]:
    """An HTTP client for ``srv`` with its token header (if any)."""
    with httpx.Client(base_url=srv.url, headers=srv.headers(), timeout=30.0) as c:
        yield c
