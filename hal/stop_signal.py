"""When a HAL process (node, router) should stop: SIGINT, SIGTERM, or its launcher gone."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["stop_handler", "stop_requested", "watch_parent"]

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_handler(handler: Callable[[int, Any], None]) -> Iterator[None]:
    """``handler`` for SIGINT and SIGTERM within the block, whatever the launcher left in
    place: an inherited ``SIG_IGN`` (a background job of a non-interactive shell) is replaced,
    and both signals are unblocked (a mask inherited across ``exec`` would keep them pending
    for ever). The former handlers and mask are back on exit."""
    previous = {sig: signal.signal(sig, handler) for sig in _STOP_SIGNALS}
    blocked = signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        for sig, old in previous.items():
            signal.signal(sig, old)


def watch_parent(fd: int, stop: threading.Event) -> threading.Thread:
    """Set ``stop`` when the pipe ``fd`` reaches EOF: every write end is closed, i.e. the
    process that launched us is gone, however it died (a SIGKILL runs no cleanup)."""

    def wait() -> None:
        try:
            while os.read(fd, 64):
                pass
        except OSError:
            pass
        stop.set()

    t = threading.Thread(target=wait, name="hal-parent-watch", daemon=True)
    t.start()
    return t


@contextmanager
def stop_requested(parent_fd: int | None = None) -> Iterator[threading.Event]:
    """An event set on SIGINT / SIGTERM (:func:`stop_handler`) or, with ``parent_fd``, when
    that pipe closes (:func:`watch_parent`)."""
    stop = threading.Event()
    if parent_fd is not None:
        watch_parent(parent_fd, stop)
    with stop_handler(lambda *_: stop.set()):
        yield stop
