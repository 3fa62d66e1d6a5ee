"""A real PostgreSQL server for tests and the fleet bench, from Debian's package (``apt-get
install postgresql``: ``/usr/lib/postgresql/<v>/bin/{initdb,pg_ctl}``), in a temporary directory
on a free port.

PostgreSQL refuses to run as root, so as root the server runs as the ``postgres`` user the
package creates (``runuser``). Missing binaries are an error, never a skip (``.ci/run`` and
``make test`` install the package).
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager

from services.embedded import free_port

__all__ = ["postgres_server", "postgres_process", "PostgresServer", "pg_bin"]


def pg_bin() -> str:
    """The newest installed server's bin directory; AssertionError if there is none."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    assert found, "PostgreSQL is not installed: apt-get install -y postgresql (see .ci/run)"
    return os.path.dirname(found[-1])


def _as_owner(cmd: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


class PostgresServer:
    """A running server (see :func:`postgres_server`): ``url``; :meth:`restart` stops it
    (``-m fast``: sessions are terminated, as in a database restart) and starts it again on
    the same port and data."""

    def __init__(self, bindir: str, data: str, opts: str, log: str, url: str) -> None:
        self.bindir, self.data, self.opts, self.log, self.url = bindir, data, opts, log, url

    def _ctl(self, *args: str) -> None:
        subprocess.run(_as_owner([f"{self.bindir}/pg_ctl", "-D", self.data, *args]),
                       check=True, capture_output=True, timeout=120)  # fmt: skip

    def start(self) -> None:
        self._ctl("-o", self.opts, "-l", self.log, "-w", "start")

    def stop(self, mode: str = "fast") -> None:
        self._ctl("-m", mode, "-w", "stop")

    def restart(self, down_s: float = 0.0) -> None:
        """Stop, stay down ``down_s`` (s), start again."""
        self.stop()
        time.sleep(down_s)
        self.start()


@contextmanager
def postgres_server() -> Iterator[str]:
    """A fresh server for the block; its URL ``postgresql://postgres@127.0.0.1:<port>/postgres``."""
    with postgres_process() as server:
        yield server.url


@contextmanager
def postgres_process() -> Iterator[PostgresServer]:
    """A fresh server for the block, as a :class:`PostgresServer` (to restart it)."""
    bindir = pg_bin()
    tmp = tempfile.mkdtemp(prefix="settle-pg-")
    data = os.path.join(tmp, "data")
    if os.geteuid() == 0:
        shutil.chown(tmp, "postgres", "postgres")
    port = free_port()
    try:
        subprocess.run(_as_owner([f"{bindir}/initdb", "-D", data, "-A", "trust", "-U",
                                  "postgres", "--no-sync"]), check=True, capture_output=True,
                       timeout=120)  # fmt: skip
        opts = f"-p {port} -k {tmp} -c listen_addresses=127.0.0.1 -c fsync=off"
        server = PostgresServer(bindir, data, opts, os.path.join(tmp, "log"),
                                f"postgresql://postgres@127.0.0.1:{port}/postgres")  # fmt: skip
        server.start()
        yield server
    finally:
        if os.path.exists(os.path.join(data, "postmaster.pid")):
            subprocess.run(_as_owner([f"{bindir}/pg_ctl", "-D", data, "-m", "immediate", "-w",
                                      "stop"]), capture_output=True, timeout=60)  # fmt: skip
        shutil.rmtree(tmp, ignore_errors=True)
