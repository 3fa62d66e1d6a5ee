"""An embedded fleet for ``settle fleet --embedded`` and the fleet benchmark: a router and one
simulated HAL node per machine, each node connected to the router only (it listens nowhere), all
child processes tied to this one (:func:`services.embedded.spawn_node`). ::

    with EmbeddedFleet(["wb-001", "wb-002"], pace=1.0) as fleet:
        fleet.router.endpoint          # connect a HalClient(mode="client") here
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from types import TracebackType

from hal.client import HalClient
from hal.zenoh_config import TlsFiles
from services.embedded import EmbeddedAxisError, spawn_node
from services.embedded_router import EmbeddedRouter

__all__ = ["EmbeddedFleet"]


class EmbeddedFleet:
    """``machines`` on simulated nodes at ``pace`` (1.0 real time, 0 flat out) behind one
    router; :meth:`start` waits (``start_timeout_s``, s) until every axis is seen through it.
    ``tls``: the router listens on ``tls/`` presenting ``tls.cert``, and the nodes (and the
    start-up check) connect with the same files (one certificate for all: a test fleet)."""

    def __init__(
        self, machines: list[str], axis: str = "x", pace: float = 0.0,
        start_timeout_s: float = 120.0, backend: str = "sim", tls: TlsFiles | None = None,
    ) -> None:  # fmt: skip
        self.machines = list(machines)
        self.axis = axis
        self.pace = float(pace)
        self.start_timeout_s = float(start_timeout_s)
        self.backend = backend
        self.tls = tls
        self.router = EmbeddedRouter(tls=tls)
        self.nodes: dict[str, tuple[subprocess.Popen, int, object]] = {}

    def node_command(self, machine: str) -> list[str]:
        return [
            sys.executable, "-m", "hal.node", self.backend, "--machine", machine, "--axis",
            self.axis, "--connect", self.router.endpoint, "--pace", str(self.pace),
            *TlsFiles.arguments_of(self.tls),
        ]  # fmt: skip

    def start(self) -> EmbeddedFleet:
        try:
            self.router.start()
            for m in self.machines:
                self.start_node(m)
            with HalClient([self.router.endpoint], mode="client", tls=self.tls) as hal:
                deadline = time.monotonic() + self.start_timeout_s
                for m in self.machines:
                    left = max(deadline - time.monotonic(), 0.1)
                    if not hal.wait_for_axis(m, self.axis, left):
                        raise EmbeddedAxisError(
                            f"embedded fleet: {m}/{self.axis} not seen through the router "
                            f"within {self.start_timeout_s:g} s"
                        )
        except BaseException:
            self.stop()
            raise
        return self

    def start_node(self, machine: str) -> None:
        err = tempfile.TemporaryFile()
        proc, pipe = spawn_node(self.node_command(machine), stderr=err)
        self.nodes[machine] = (proc, pipe, err)

    def pids(self) -> list[int]:
        """The router's and the nodes' process ids."""
        procs = [p for p, _, _ in self.nodes.values()]
        if self.router.proc is not None:
            procs.append(self.router.proc)
        return [p.pid for p in procs]

    def stop(self) -> None:
        """SIGTERM every node, then the router; SIGKILL what is left after 10 s."""
        nodes, self.nodes = self.nodes, {}
        for proc, _, _ in nodes.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc, pipe, err in nodes.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
            os.close(pipe)
            err.close()  # type: ignore[attr-defined]
        self.router.stop()

    def __enter__(self) -> EmbeddedFleet:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:  # fmt: skip
        self.stop()
