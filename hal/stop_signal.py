"""When a HAL process (node, router) should stop: SIGINT, SIGTERM, or its launcher gone."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["stop_requested", "watch_parent"]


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
    """An event set on SIGINT / SIGTERM or, with ``parent_fd``, when that pipe closes
    (:func:`watch_parent`); the former signal handlers are back on exit. Both signals are
    unblocked meanwhile: a mask inherited from the launcher would keep them pending for ever."""
    stop = threading.Event()
    if parent_fd is not None:
        watch_parent(parent_fd, stop)
    previous = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    blocked = signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
    try:
        yield stop
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
