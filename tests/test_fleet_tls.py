"""A fleet over TLS through the router: ``settle router`` listening on ``tls/`` with mutual TLS
(only certificates of the fleet's CA get in), a simulated node connecting to it with its own
certificate, and the fleet's client side (``settle serve --router``, as docker/compose.tls.yaml
runs it, ``settle hal ping --router``, ``settle fleet``) passing the ``--tls-*`` files on.
Certificates from ``docker/make-certs.sh``; the router, the node and the service are real
processes, the other commands run in this process (real Zenoh sessions)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from hal.client import HalClient
from hal.zenoh_config import TlsFiles
from services.cli import main as cli_main
from services.embedded import PACKAGE_ROOT
from services.fleet.embedded import EmbeddedFleet
from tests.api_server import ServeProcess

MAKE_CERTS = PACKAGE_ROOT / "docker" / "make-certs.sh"


def _tls(d: Path, me: str, ca: str = "ca") -> list[str]:
    return ["--tls-ca", str(d / f"{ca}.pem"), "--tls-cert", str(d / f"{me}.pem"),
            "--tls-key", str(d / f"{me}.key"), "--tls-mtls"]  # fmt: skip


def test_tls_fleet_router_node_and_clients(tmp_path, capsys) -> None:
    pki = tmp_path / "pki"
    subprocess.run([str(MAKE_CERTS), str(pki), "fleet", "client"], check=True)
    subprocess.run([str(MAKE_CERTS), str(pki / "other"), "rogue"], check=True)
    mine = TlsFiles(pki / "ca.pem", pki / "fleet.pem", pki / "fleet.key", mtls=True)
    # the router on tls/ (mutual TLS) and the node through it: start() sees the axis over TLS
    with EmbeddedFleet(["wb-001"], tls=mine) as fleet:
        router = fleet.router.endpoint
        assert router.startswith("tls/127.0.0.1:")
        client = TlsFiles(pki / "ca.pem", pki / "client.pem", pki / "client.key", mtls=True)
        with HalClient([router], mode="client", tls=client) as hal:
            assert hal.wait_for_axis("wb-001", "x", 20)
            assert hal.info("wb-001", "x").machine_id == "wb-001"
        # the service as compose.tls.yaml runs it: its router check and its session use the files
        srv = ServeProcess(tmp_path / "srv", axis_args=["--router", router, *_tls(pki, "client")])
        try:
            srv.wait_ready(60)  # /health sees wb-001 through the TLS router
        finally:
            assert srv.stop() == 0, srv.output()
        ping = ["hal", "ping", "--machine", "wb-001", "--router", router, "--timeout", "20"]
        assert cli_main([*ping, *_tls(pki, "client")]) == 0
        capsys.readouterr()
        # settle fleet passes its files on: it reaches the router and lists the live axes
        spec = tmp_path / "fleet.toml"
        spec.write_text(f'select = "wb-9*"\nrouters = ["{router}"]\n')
        runs = ["--runs-dir", str(tmp_path / "runs")]
        assert cli_main(["fleet", str(spec), *runs, *_tls(pki, "client")]) == 2
        assert capsys.readouterr().err.strip() == (
            "settle fleet: select: 'wb-9*' matches no live axis"
        )
        # without the files, one line naming what is missing; a certificate of another CA is
        # refused by the router (mutual TLS)
        assert cli_main(["fleet", str(spec), *runs]) == 2
        assert capsys.readouterr().err.strip() == (
            "settle fleet: connect: a tls/ endpoint needs --tls-ca (the CA of its certificate)"
        )
        rogue = ["--tls-ca", str(pki / "ca.pem"), "--tls-cert", str(pki / "other" / "rogue.pem"),
                 "--tls-key", str(pki / "other" / "rogue.key"), "--tls-mtls"]  # fmt: skip
        assert cli_main(["fleet", str(spec), *runs, *rogue]) == 2
        assert capsys.readouterr().err.startswith(
            f"settle fleet: routers: no router answers at {router}"
        )
