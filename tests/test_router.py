"""``settle router``: a real router process between a real HAL node and a real client, each
connected only to the router (the node listens nowhere), so everything the client gets went
through it; a killed router is restarted on its port and the client reaches the node again."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from hal.client import HalClient
from hal.lease import LeaseRequest
from services.embedded import PACKAGE_ROOT, spawn_node
from services.embedded_router import EmbeddedRouter
from tests.process_helpers import alive, until


def _node(router: str, machine: str) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "hal.node", "sim", "--machine", machine, "--connect", router]
    return spawn_node(cmd)


def test_client_reaches_node_only_through_the_router() -> None:
    router = EmbeddedRouter().start()
    proc, pipe = _node(router.endpoint, "wb-001")
    try:
        with HalClient([router.endpoint], mode="client") as hal:
            assert hal.wait_for_axis("wb-001", "x", 60), "node not seen through the router"
            info = hal.info("wb-001", "x")
            assert info.machine_id == "wb-001"
            reply = hal.lease("wb-001", "x", LeaseRequest(op="acquire", owner="t", ttl_s=5))
            assert reply.granted and reply.owner == "t"
            # the router dies: the node's token goes with the only link to it
            router.kill()
            until(lambda: ("wb-001", "x") not in hal.axes(), 10, "the axis to disappear")
            router.start()  # same port: node and client reconnect by themselves
            assert hal.wait_for_axis("wb-001", "x", 30), "axis not back after router restart"
            assert hal.info("wb-001", "x").machine_id == "wb-001"
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
        os.close(pipe)
        assert router.stop() == 0  # SIGTERM: a clean exit


def test_settle_router_command_stops_cleanly_and_rejects_bad_endpoint(capsys) -> None:
    env = dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT))
    bad = subprocess.run(
        [sys.executable, "-m", "services.cli", "router", "--listen", "nonsense"],
        capture_output=True, text=True, env=env, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        "settle router: --listen: expected an endpoint like tcp/127.0.0.1:7447, got 'nonsense'"
    ]
    from services.cli import main as cli_main

    assert cli_main(["router", "--listen", "tls/127.0.0.1:7447"]) == 2  # in this process
    assert capsys.readouterr().err.strip() == (
        "settle router: --listen: a tls/ endpoint needs --tls-cert and --tls-key"
    )
    from services.embedded import free_port

    port = free_port()
    p = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        line = p.stdout.readline()
        assert line.startswith(f"hal.router ready tcp/127.0.0.1:{port}"), line
        p.send_signal(signal.SIGINT)
        assert p.wait(15) == 0
        t0 = time.monotonic()
        until(lambda: not alive(p.pid), 5, "the router to be gone")
        assert time.monotonic() - t0 < 5
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_router_config_file_access_control(tmp_path) -> None:
    """``--config``: zenoh's own access control on the router. With ``deny`` by default and no
    rule a client connected to it sees no node, although the node is up and connected too; the
    same file with ``allow`` (the control, started at the same time) lets it through, so the
    denied client has had as long as the allowed one needed, and 2 s more."""
    routers, nodes = {}, {}
    try:
        for permission in ("allow", "deny"):
            conf = tmp_path / f"{permission}.json5"
            conf.write_text(
                f'{{access_control: {{enabled: true, default_permission: "{permission}", '
                "rules: [], subjects: [], policies: []}}"
            )
            routers[permission] = EmbeddedRouter(config_file=str(conf)).start()
            nodes[permission] = _node(routers[permission].endpoint, "wb-002")
        with (
            HalClient([routers["allow"].endpoint], mode="client") as allowed,
            HalClient([routers["deny"].endpoint], mode="client") as denied,
        ):
            assert allowed.wait_for_axis("wb-002", "x", 30)
            assert not denied.wait_for_axis("wb-002", "x", 2.0)
    finally:
        for proc, pipe in nodes.values():
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
            os.close(pipe)
        for router in routers.values():
            assert router.stop() == 0
