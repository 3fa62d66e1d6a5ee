"""``free_port`` never hands out a port promised to a server that has not bound it yet.

``settle serve --port P`` starts its embedded nodes before uvicorn binds P; a node asking the OS
for a free port could get P itself (seen once in a full test run: the node took the HTTP port
and the service exited with "address already in use"). The OS is replaced here by a socket
that returns the excluded port first, which is the race made certain."""

from __future__ import annotations

import socket

from services import embedded


class _Socket:
    """A socket whose ``bind(("127.0.0.1", 0))`` gets the next port of ``ports``."""

    ports: list[int] = []

    def __enter__(self) -> _Socket:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def bind(self, addr: tuple[str, int]) -> None:
        assert addr == ("127.0.0.1", 0)
        self.port = _Socket.ports.pop(0)

    def getsockname(self) -> tuple[str, int]:
        return ("127.0.0.1", self.port)


def test_an_excluded_port_the_os_hands_out_is_asked_again(monkeypatch):
    monkeypatch.setattr(embedded.socket, "socket", _Socket)
    _Socket.ports = [8123, 8123, 40001]
    assert embedded.free_port(exclude={8123}) == 40001 and _Socket.ports == []
    _Socket.ports = [8123]
    assert embedded.free_port() == 8123


def test_a_real_free_port_is_bindable_and_not_excluded():
    taken = embedded.free_port()
    port = embedded.free_port(exclude={taken})
    assert port != taken
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))  # free: nothing holds it
