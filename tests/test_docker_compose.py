"""docker/compose.yaml without Docker: it parses, it wires what the issue asks for, and every
``settle`` command line it names — commands and healthchecks — is one the CLI accepts (``hal
...`` goes on to hal.node); the healthcheck of a node is run against a real node. What the
image runs is the wheel, which tests/test_packaging.py installs and runs."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from hal.node import build_parser as build_hal_parser
from services.cli import build_parser
from services.commands.hal import build_ping_parser
from services.embedded import EmbeddedAxis, free_port

COMPOSE = Path(__file__).resolve().parents[1] / "docker" / "compose.yaml"
DOCKERFILE = COMPOSE.parent / "Dockerfile"
DOCKERIGNORE = COMPOSE.parents[1] / ".dockerignore"
IMAGE = "settle-tuner:0.1.0"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _settle_services(compose: dict) -> dict[str, list[str]]:
    """Services running our image (ENTRYPOINT ``settle``): their command lists."""
    return {
        name: svc["command"]
        for name, svc in compose["services"].items()
        if svc.get("image") == IMAGE
    }


class _ParseError(Exception):
    pass


def _strict(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """argparse exits on an error; raise instead so the test names the offending line."""

    def error(message: str) -> None:
        raise _ParseError(f"{parser.prog}: {message}")

    parser.error = error  # type: ignore[method-assign]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _strict(sub)
    return parser


def _parse(argv: list[str]) -> argparse.Namespace:
    args = _strict(build_parser()).parse_args(argv)
    if args.command == "hal":
        # settle hal forwards its REMAINDER to hal.node (replay and ping have their own parsers)
        assert args.rest[:1] != ["replay"], "compose runs simulated nodes, not replays"
        if args.rest[:1] == ["ping"]:
            return _strict(build_ping_parser()).parse_args(args.rest[1:])
        return _strict(build_hal_parser()).parse_args(args.rest)
    return args


def test_compose_parses_into_router_two_nodes_and_the_service(compose):
    services = compose["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    cmds = _settle_services(compose)
    assert set(cmds) == {"hal-wb-001", "hal-wb-002", "service"}
    assert "settle-runs" in compose["volumes"]
    # every Settle process connects to the router explicitly (no multicast across the bridge)
    for name, cmd in cmds.items():
        flag = "--connect" if name.startswith("hal-") else "--router"
        assert cmd[cmd.index(flag) + 1] == "tcp/router:7447", name
        assert "router" in compose["services"][name]["depends_on"]


def test_the_image_is_built_from_the_wheel_and_warmed():
    text = DOCKERFILE.read_text()
    lines = [ln.strip() for ln in text.splitlines()]
    assert 'ENTRYPOINT ["settle"]' in lines
    stages = re.split(r"^FROM ", text, flags=re.M)[1:]
    assert len(stages) == 2 and "pip wheel" in stages[0]
    final = stages[1]
    # the final stage installs the wheel and copies nothing of the source tree
    assert "COPY --from=wheel /wheels /wheels" in final and "/wheels/*.whl" in final
    assert [ln for ln in final.splitlines() if ln.startswith("COPY")] == [
        "COPY --from=wheel /wheels /wheels"
    ]
    # the numba cache is compiled from the installed package at build time
    assert "from services.bench.sim import measure" in final
    ignored = DOCKERIGNORE.read_text().split()
    assert {".git", ".venv", "runs", "**/__pycache__"} <= set(ignored)


def test_one_image_restarts_healthchecks_and_no_port_beyond_loopback(compose):
    services = compose["services"]
    settle = _settle_services(compose)
    assert [n for n in settle if "build" in services[n]] == ["hal-wb-001"]  # built once
    for name, svc in services.items():
        assert svc["restart"] == "unless-stopped", name
        for port in svc.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), (name, port)
        if name != "router":
            assert svc["healthcheck"]["test"][0] == "CMD", name
    assert "ports" not in services["router"]  # the compose network only
    for node in ("hal-wb-001", "hal-wb-002"):
        check = _parse(services[node]["healthcheck"]["test"][2:])
        assert check.machine == settle[node][settle[node].index("--machine") + 1]
        assert check.router == ["tcp/router:7447"]
    probe = services["service"]["healthcheck"]["test"]
    assert probe[1] == "python" and "http://127.0.0.1:8000/health" in probe[-1]


def test_the_node_healthcheck_sees_a_live_node_and_fails_without_one():
    with EmbeddedAxis("wb-ref") as node:
        ok = _settle_cli(["hal", "ping", "--machine", "wb-ref", "--connect", node.endpoint])
        assert ok.returncode == 0 and "alive" in ok.stdout
        other = _settle_cli(["hal", "ping", "--machine", "wb-999", "--connect", node.endpoint,
                             "--timeout", "1"])  # fmt: skip
        assert other.returncode == 1 and node.endpoint in other.stdout
    dead = f"tcp/127.0.0.1:{free_port()}"
    gone = _settle_cli(["hal", "ping", "--machine", "wb-ref", "--connect", dead, "--timeout", "1"])
    assert gone.returncode == 1


def test_compose_topology_with_real_processes(compose, tmp_path):
    """The compose lines themselves, router host replaced by a real router on loopback: the
    node connects to it, and the healthcheck and the service reach the node only through it
    (a peer session given only the router's endpoint never sees the node's token)."""
    from services.embedded_router import EmbeddedRouter
    from tests.api_server import http_client, serving

    services = compose["services"]
    with EmbeddedRouter() as router:

        def local(argv: list[str]) -> list[str]:
            listen = argv.index("--listen") + 1 if "--listen" in argv else None
            return [f"tcp/127.0.0.1:{free_port()}" if i == listen
                    else a.replace("tcp/router:7447", router.endpoint)
                    for i, a in enumerate(argv)]  # fmt: skip

        node = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *local(services["hal-wb-001"]["command"])],
            cwd=COMPOSE.parents[1], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            check = local(services["hal-wb-001"]["healthcheck"]["test"][2:])
            check[check.index("--timeout") + 1] = "20"
            ok = _settle_cli(check)
            assert ok.returncode == 0 and "wb-001/x: alive" in ok.stdout, ok.stdout + ok.stderr
            peer = [("--connect" if a == "--router" else a) for a in check]
            peer[peer.index("--timeout") + 1] = "3"
            assert _settle_cli(peer).returncode == 1  # why compose uses --router
            cmd = local(services["service"]["command"])
            router_ep = cmd[cmd.index("--router") + 1]
            # ready = /health counts the node's axis alive, seen through the router
            with serving(tmp_path, axis_args=["--router", router_ep]) as srv, http_client(srv) as c:
                axes = c.get("/axes").json()
                assert "wb-001" in str(axes), axes
        finally:
            node.terminate()
            node.wait(timeout=30)


def _settle_cli(argv: list[str]):
    import os
    import subprocess
    import sys

    repo = COMPOSE.parents[1]
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *argv], cwd=repo, capture_output=True, text=True,
        env=dict(os.environ, PYTHONPATH=str(repo)), timeout=60,
    )  # fmt: skip


def test_every_compose_command_is_accepted_by_the_cli(compose):
    seen = {}
    for name, cmd in _settle_services(compose).items():
        assert all(isinstance(a, str) for a in cmd), name
        seen[name] = _parse(cmd)
    assert seen["hal-wb-001"].machine == "wb-001" and seen["hal-wb-002"].machine == "wb-002"
    for node in ("hal-wb-001", "hal-wb-002"):
        assert seen[node].backend == "sim" and seen[node].axis == "x"
        assert seen[node].connect == ["tcp/router:7447"]
    svc = seen["service"]
    assert svc.command == "serve" and svc.host == "0.0.0.0" and svc.port == 8000
    assert svc.router == ["tcp/router:7447"] and str(svc.runs_dir) == "/data/runs"
    # the service's runs dir is the named volume: jobs and logs outlive the container
    assert "settle-runs:/data/runs" in compose["services"]["service"]["volumes"]


def test_the_check_rejects_an_option_the_cli_does_not_have():
    # the parse above must be able to fail: a misspelt option in compose would be caught
    with pytest.raises(_ParseError, match="--runs-directory"):
        _parse(["serve", "--runs-directory", "/data/runs"])
    with pytest.raises(_ParseError, match="--mashine"):
        _parse(["hal", "sim", "--mashine", "wb-001"])


TLS_COMPOSE = COMPOSE.parent / "compose.tls.yaml"
ROUTER_TLS = COMPOSE.parent / "zenoh-router-tls.json5"


def test_the_tls_override_runs_every_process_on_mutual_tls(compose):
    """docker/compose.tls.yaml over compose.yaml: every Settle command and node healthcheck is
    accepted by the CLI, connects to tls/router:7447 with its own certificate under mutual TLS
    (the names docker/make-certs.sh is told to make), and only then is the router published;
    the router config serves tls/ alone and requires client certificates."""
    tls = yaml.safe_load(TLS_COMPOSE.read_text())
    assert set(tls["services"]) == set(compose["services"])
    names = re.search(r"make-certs\.sh docker/certs ([\w\- ]+)\n", TLS_COMPOSE.read_text())
    made = set(names.group(1).split())
    for name, svc in tls["services"].items():
        if name == "router":
            assert svc["ports"] == ["7447:7447"] and "./certs:/certs:ro" in svc["volumes"]
            continue
        runs = [_parse(svc["command"])]
        if "healthcheck" in svc:
            runs.append(_parse(svc["healthcheck"]["test"][2:]))
        for args in runs:
            endpoints = args.connect if name.startswith("hal-") and args is runs[0] else args.router
            assert endpoints == ["tls/router:7447"], name
            assert args.tls_mtls and str(args.tls_ca) == "/certs/ca.pem", name
            assert str(args.tls_cert) == f"/certs/{name}.pem", name
            assert str(args.tls_key) == f"/certs/{name}.key", name
        assert name in made, (name, made)
        assert any(v.startswith("./certs:/certs") for v in svc.get("volumes", [])), name
    assert "router" in made
    router = ROUTER_TLS.read_text()
    assert '["tls/0.0.0.0:7447"]' in router and "enable_mtls: true" in router
    for f in ("ca.pem", "router.pem", "router.key"):
        assert f"/certs/{f}" in router
    assert "docker/certs/" in (COMPOSE.parents[1] / ".gitignore").read_text().split()
