"""An embedded Zenoh router: ``python -m hal.router`` as a child process on loopback, for
``settle fleet --embedded``, the fleet benchmark and tests. ::

    with EmbeddedRouter() as router:      # router.endpoint == "tcp/127.0.0.1:<port>"
        ...                               # nodes and clients --connect router.endpoint

Tied to this process like the embedded nodes (:func:`services.embedded.spawn_node`): it holds
the read end of a pipe from us and stops at EOF, so it never outlives us, however we die.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from types import TracebackType

from hal.zenoh_config import TlsFiles
from services.embedded import EmbeddedAxisError, free_port, spawn_node

__all__ = ["EmbeddedRouter", "router_command"]


def router_command(
    port: int, config_file: str | None = None, tls: TlsFiles | None = None
) -> list[str]:
    """``python -m hal.router --listen tcp/127.0.0.1:<port> [--config FILE]``; with ``tls``
    it listens on ``tls/127.0.0.1:<port>`` with those files."""
    extra = [] if config_file is None else ["--config", config_file]
    scheme = "tcp" if tls is None else "tls"
    return [sys.executable, "-m", "hal.router", "--listen", f"{scheme}/127.0.0.1:{port}", *extra,
            *TlsFiles.arguments_of(tls)]  # fmt: skip


class EmbeddedRouter:
    """Start a router on ``port`` (default: a free one) and wait until it accepts TCP
    connections (``start_timeout_s``, s). :meth:`restart` starts it again on the same port.
    ``tls``: listen on ``tls/127.0.0.1:<port>`` presenting ``tls.cert`` (``endpoint`` says
    ``tls/``; its clients need the CA)."""

    def __init__(
        self, port: int | None = None, start_timeout_s: float = 20.0,
        config_file: str | None = None, tls: TlsFiles | None = None,
    ) -> None:  # fmt: skip
        self.config_file = config_file
        self.tls = tls
        self.port = free_port() if port is None else int(port)
        self.endpoint = f"{'tcp' if tls is None else 'tls'}/127.0.0.1:{self.port}"
        self.start_timeout_s = float(start_timeout_s)
        self.proc: subprocess.Popen | None = None
        self._pipe: int | None = None
        self._stderr = None

    def start(self) -> EmbeddedRouter:
        self._stderr = tempfile.TemporaryFile()
        cmd = router_command(self.port, self.config_file, self.tls)
        self.proc, self._pipe = spawn_node(cmd, stderr=self._stderr)
        deadline = time.monotonic() + self.start_timeout_s
        while not _accepts(self.port):
            code = self.proc.poll()
            if code is not None or time.monotonic() > deadline:
                why = f"exited with code {code}" if code is not None else "no TCP listener"
                tail = self._tail()
                self.stop()
                raise EmbeddedAxisError(f"embedded router on {self.endpoint}: {why} {tail}")
            time.sleep(0.05)
        return self

    def _tail(self) -> str:
        if self._stderr is None:
            return ""
        self._stderr.seek(0)
        return self._stderr.read().decode("utf-8", "replace").strip()[-300:]

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL (a router crash), no clean-up by the router itself."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(10)
            self._release()

    def restart(self) -> EmbeddedRouter:
        """Stop it if still running, then start again on the same port."""
        self.stop()
        return self.start()

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (clean close), SIGKILL after ``timeout_s``; the exit code."""
        proc, self.proc = self.proc, None
        code = None
        if proc is not None:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout_s)
            code = proc.returncode
        self._release()
        return code

    def _release(self) -> None:
        if self._pipe is not None:
            os.close(self._pipe)
            self._pipe = None
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def __enter__(self) -> EmbeddedRouter:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:  # fmt: skip
        self.stop()


def _accepts(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0
