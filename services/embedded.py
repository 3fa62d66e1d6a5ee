"""An embedded simulated axis: a HAL node *subprocess* on loopback Zenoh, for demos and headless
jobs without a machine.

The node runs as its own process (``python -m hal.node sim --machine M --listen
tcp/127.0.0.1:PORT``) so the job talks to it exactly as it would to a real axis: over Zenoh, with
liveliness, timeouts and the node's own interlocks. ::

    with EmbeddedAxis("wb-ref") as emb:
        client = HalClient(emb.endpoint)   # or use emb.client
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Collection
from pathlib import Path
from types import TracebackType
from typing import Any

from hal.client import HalClient

__all__ = ["EmbeddedAxis", "EmbeddedAxisError", "free_port", "node_command", "spawn_node"]

# the directory holding our packages (the checkout, or site-packages of an installed wheel)
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


class EmbeddedAxisError(RuntimeError):
    """The node did not come up (exited, or no liveliness token within the timeout)."""


def free_port(exclude: Collection[int] = ()) -> int:
    """A TCP port on 127.0.0.1 free right now (the node binds it a moment later), none of
    ``exclude``: ports promised to another server that has not bound them yet (``settle
    serve``'s HTTP port while its embedded nodes start), which the OS may hand out again."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in exclude:
            return port


def node_command(backend: str, machine: str, port: int, axis: str = "x", *extra: str) -> list[str]:
    """``python -m hal.node <backend>`` for ``machine``/``axis`` on ``tcp/127.0.0.1:<port>``."""
    return [
        sys.executable, "-m", "hal.node", backend, "--machine", machine, "--axis", axis,
        "--listen", f"tcp/127.0.0.1:{port}", *extra,
    ]  # fmt: skip


def spawn_node(cmd: list[str], stderr: Any = subprocess.DEVNULL) -> tuple[subprocess.Popen, int]:
    """Start the node command ``cmd`` (:func:`node_command`) tied to this process: the process
    and the write end of its parent pipe (close it, or die, and the node stops).

    The node runs in its own process group (a Ctrl-C in the terminal reaches us, and we stop
    it cleanly) and holds the pipe's read end; it stops when it reads EOF, i.e. when this
    process is gone however it died (SIGKILL included). The write end is not inheritable, so no
    other child keeps the node alive."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(PACKAGE_ROOT), env.get("PYTHONPATH", "")) if p
    )
    read_end, write_end = os.pipe()
    try:
        proc = subprocess.Popen(
            [*cmd, "--parent-fd", str(read_end)], env=env, stdout=subprocess.DEVNULL,
            stderr=stderr, start_new_session=True, pass_fds=(read_end,),
        )  # fmt: skip
    except BaseException:
        os.close(write_end)
        raise
    finally:
        os.close(read_end)
    return proc, write_end


class EmbeddedAxis:
    """Start a simulated ``machine`` node and wait until its ``alive`` token is seen.

    ``pace``: sim time scale (1.0 = real time, 0 = as fast as possible). ``start_timeout_s``:
    how long to wait for the liveliness token (s); the first start compiles the simulator.
    ``client`` is a :class:`HalClient` connected to the node, closed by :meth:`stop`.
    """

    def __init__(
        self,
        machine: str = "wb-ref",
        axis: str = "x",
        port: int | None = None,
        pace: float = 0.0,
        start_timeout_s: float = 60.0,
        extra_args: tuple[str, ...] = (),
        backend: str = "sim",
    ) -> None:
        self.machine = machine
        self.axis = axis
        self.port = free_port() if port is None else int(port)
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.pace = float(pace)
        self.start_timeout_s = float(start_timeout_s)
        self.extra_args = tuple(extra_args)
        self.backend = backend
        self.proc: subprocess.Popen | None = None
        self.client: HalClient | None = None
        self._stderr = None
        self._parent_pipe: int | None = None

    def command(self) -> list[str]:
        return node_command(self.backend, self.machine, self.port, self.axis, "--pace",
                            str(self.pace), *self.extra_args)  # fmt: skip

    def start(self) -> EmbeddedAxis:
        """Spawn the node and block until it is discoverable; raises EmbeddedAxisError at once
        (with the node's own message) when it exits during start-up."""
        # stderr to a file, not a pipe: a chatty node must never block on a full pipe.
        self._stderr = tempfile.TemporaryFile()
        self.proc, self._parent_pipe = spawn_node(self.command(), stderr=self._stderr)
        try:
            self.client = HalClient(self.endpoint)
            self._wait_up()
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_up(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while not self.client.wait_for_axis(self.machine, self.axis, 0.1):
            code = self.proc.poll()
            if code is not None:
                why = f"exited with code {code}: {self._stderr_tail()}"
            elif time.monotonic() >= deadline:
                why = f"no liveliness token within {self.start_timeout_s:g} s"
            else:
                continue
            raise EmbeddedAxisError(f"embedded axis {self.machine}/{self.axis}: {why}")

    def _stderr_tail(self) -> str:
        if self._stderr is None:
            return ""
        try:
            self._stderr.seek(0)
            return self._stderr.read().decode("utf-8", "replace").strip()[-300:]
        except (OSError, ValueError):
            return ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (the node closes its session), SIGKILL after ``timeout_s``; the exit code."""
        if self.client is not None:
            self.client.close()
            self.client = None
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=timeout_s)
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
        if self._parent_pipe is not None:
            os.close(self._parent_pipe)
            self._parent_pipe = None
        return proc.returncode

    def __enter__(self) -> EmbeddedAxis:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
