"""Zenoh over TLS between real processes, with certificates made by ``docker/make-certs.sh``.

A CA signs a node certificate and a client certificate (subjectAltName 127.0.0.1); a second,
unrelated CA signs a rogue client. A ``hal.node`` listening on ``tls/`` is reached by
``settle hal ping`` and ``settle serve`` holding the CA, and not by a client trusting the other
CA; with ``--tls-mtls`` only a client presenting a certificate of the node's CA gets in.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from hal.client import HalClient
from hal.messages import ExperimentRequest, MoveMsg, TrajectoryMsg
from hal.zenoh_config import TlsFiles, session_config
from services.cli import main as cli_main
from services.embedded import PACKAGE_ROOT, free_port, spawn_node
from tests.api_server import serving

MACHINE = "wb-ref"
MAKE_CERTS = PACKAGE_ROOT / "docker" / "make-certs.sh"


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """Certificates made by docker/make-certs.sh (what the README tells an operator to run):
    ``ca`` signs ``node`` and ``client``; ``other-ca`` (another run: another CA) ``rogue``."""
    d = tmp_path_factory.mktemp("pki")
    subprocess.run([str(MAKE_CERTS), str(d), "node", "client"], check=True)
    subprocess.run([str(MAKE_CERTS), str(d / "other"), "rogue"], check=True)
    for f in ("ca.pem", "rogue.pem", "rogue.key"):
        (d / "other" / f).rename(d / ("other-ca.pem" if f == "ca.pem" else f))
    return d


def _files(d: Path, ca: str, me: str | None = None, mtls: bool = False) -> list[str]:
    out = ["--tls-ca", str(d / f"{ca}.pem")]
    if me is not None:
        out += ["--tls-cert", str(d / f"{me}.pem"), "--tls-key", str(d / f"{me}.key")]
    return out + (["--tls-mtls"] if mtls else [])


class TlsNode:
    """``python -m hal.node sim`` listening only on ``tls/127.0.0.1:<port>``."""

    def __init__(self, pki: Path, mtls: bool) -> None:
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        cmd = [sys.executable, "-m", "hal.node", "sim", "--machine", MACHINE, "--listen",
               self.endpoint, *_files(pki, "ca", "node", mtls)]  # fmt: skip
        self.proc, self._pipe = spawn_node(cmd, stderr=subprocess.PIPE)

    def stop(self) -> None:
        self.proc.terminate()
        assert self.proc.wait(10) == 0, self.proc.stderr.read()
        self.proc.stderr.close()


def _ping(endpoint: str, *tls: str, timeout_s: float = 20.0) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.cli", "hal", "ping", "--machine", MACHINE,
           "--connect", endpoint, "--timeout", str(timeout_s), *tls]  # fmt: skip
    return subprocess.Popen(cmd, cwd=PACKAGE_ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


@pytest.fixture(scope="module", params=[False, True], ids=["tls", "mtls"])
def node(request, pki):
    n = TlsNode(pki, mtls=request.param)
    n.mtls = request.param
    yield n
    n.stop()


def test_only_a_client_trusting_the_nodes_ca_reaches_it(node, pki):
    """Real ``settle hal ping`` processes, in parallel: with the node's CA (and, for mutual
    TLS, a certificate of that CA) the axis is seen (exit 0); trusting another CA, or without
    a client certificate under mutual TLS, it is not (exit 1 after its timeout)."""
    good = _ping(node.endpoint, *_files(pki, "ca", "client" if node.mtls else None, node.mtls))
    bad = [_ping(node.endpoint, *_files(pki, "other-ca", "rogue", node.mtls), timeout_s=4)]
    if node.mtls:  # the right CA, but no certificate of our own: refused by the node
        bad.append(_ping(node.endpoint, *_files(pki, "ca"), timeout_s=4))
        # a certificate of another CA, though we trust the node's: refused too
        bad.append(_ping(node.endpoint, *_files(pki, "ca", "rogue", True), timeout_s=4))
    out, err = good.communicate(timeout=60)
    assert good.returncode == 0, (out, err)
    assert f"{MACHINE}/x: alive" in out
    for p in bad:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 1, (out, err)
        assert "no liveliness token" in out


def test_an_experiment_over_tls_from_a_client(node, pki):
    me = "client" if node.mtls else None
    tls = TlsFiles(pki / "ca.pem", me and pki / f"{me}.pem", me and pki / f"{me}.key",
                   node.mtls).check()  # fmt: skip
    with HalClient(node.endpoint, tls=tls) as client:
        assert client.wait_for_axis(MACHINE, "x", 20.0)
        info = client.info(MACHINE, "x")
        req = ExperimentRequest(
            experiment_id="tls-1", controller=_pid(info.fs_hz),
            trajectory=TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, dwell_s=0.02)]),
        )  # fmt: skip
        res = client.run_experiment(MACHINE, "x", req, timeout=20.0, raise_on_trip=False)
    assert res.status in ("ok", "tripped") and res.e.size > 0


def _pid(fs_hz: float):
    from services.bench.hal_roundtrip import pid_lowpass

    return pid_lowpass(fs_hz, 20.0)


@pytest.mark.parametrize("node", [True], ids=["mtls"], indirect=True)
def test_the_service_reaches_a_tls_node(node, pki, tmp_path):
    """``settle serve --endpoint tls/... --tls-*`` (mutual TLS, the stricter case): up once it
    sees the axis (``serving`` waits for ``/health`` to count it alive), and lists it."""
    extra = tuple(_files(pki, "ca", "client", True))
    with serving(tmp_path, endpoint=node.endpoint, extra=extra) as srv:
        axes = httpx.get(f"{srv.url}/axes", timeout=10).json()
    assert [(a["machine"], a["axis"]) for a in axes] == [(MACHINE, "x")], axes


def test_tls_options_are_checked_with_one_line_errors(pki, tmp_path, capsys):
    """A tls/ endpoint without the files it needs, a missing file, a certificate without its
    key, mutual TLS without a certificate: exit 2 and one line naming the option (the first
    as a real process: no traceback), for ping, serve and run alike."""
    ep = f"tls/127.0.0.1:{free_port()}"
    argv = ["hal", "ping", "--machine", MACHINE, "--connect", ep]
    p = subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=PACKAGE_ROOT,
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.strip() == "settle hal: connect: a tls/ endpoint needs --tls-ca (the CA of " \
        "its certificate)"  # fmt: skip
    cases = [
        ([*argv, "--tls-ca", str(tmp_path / "nope.pem")], "--tls-ca: cannot read"),
        (["serve", "--endpoint", ep, "--tls-ca", str(pki / "ca.pem"), "--tls-cert",
          str(pki / "client.pem")], "--tls-cert / --tls-key: give both"),
        (["run", "x.toml", "--tls-ca", str(pki / "ca.pem"), "--tls-mtls"],
         "--tls-mtls: needs --tls-ca, --tls-cert and --tls-key"),
    ]  # fmt: skip
    for args, what in cases:
        assert cli_main(args) == 2, args
        err = capsys.readouterr().err
        assert what in err and len(err.strip().splitlines()) == 1, (args, err)
    with pytest.raises(ValueError, match="listen: a tls/ endpoint needs --tls-cert"):
        session_config(listen=[ep])
