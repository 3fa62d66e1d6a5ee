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
from collections.abc import Iterator
from contextlib import contextmanager

from services.embedded import free_port

__all__ = ["postgres_server", "pg_bin"]


def pg_bin() -> str:
    """The newest installed server's bin directory; AssertionError if there is none."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    assert found, "PostgreSQL is not installed: apt-get install -y postgresql (see .ci/run)"
    return os.path.dirname(found[-1])


def _as_owner(cmd: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


@contextmanager
def postgres_server() -> Iterator[str]:
    """A fresh server for the block; its URL ``postgresql://postgres@127.0.0.1:<port>/postgres``."""
    bindir = pg_bin()
    tmp = tempfile.mkdtemp(prefix="settle-pg-")
    data = os.path.join(tmp, "data")
    if os.geteuid() == 0:
        shutil.chown(tmp, "postgres", "postgres")
    port = free_port()
    run = {"check": True, "capture_output": True, "timeout": 120}
    try:
        subprocess.run(_as_owner([f"{bindir}/initdb", "-D", data, "-A", "trust", "-U",
                                  "postgres", "--no-sync"]), **run)  # fmt: skip
        opts = f"-p {port} -k {tmp} -c listen_addresses=127.0.0.1 -c fsync=off"
        subprocess.run(_as_owner([f"{bindir}/pg_ctl", "-D", data, "-o", opts, "-l",
                                  os.path.join(tmp, "log"), "-w", "start"]), **run)  # fmt: skip
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    finally:
        if os.path.exists(os.path.join(data, "postmaster.pid")):
            subprocess.run(_as_owner([f"{bindir}/pg_ctl", "-D", data, "-m", "immediate", "-w",
                                      "stop"]), capture_output=True, timeout=60)  # fmt: skip
        shutil.rmtree(tmp, ignore_errors=True)
