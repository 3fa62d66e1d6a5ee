"""SIGINT and SIGTERM stop our commands as Ctrl-C does, whatever the parent left in place.

``docker stop`` and systemd send SIGTERM, whose default action ends the process at once,
without closing logs or stopping child nodes. A parent can also hand a process SIGINT ignored
(a background job of a non-interactive shell, ``nohup``-style launchers: Python then keeps
it ignored) or blocked in the signal mask (inherited across ``exec``: the signal stays pending
for ever). Either way ``kill -INT`` would let a job run to its end."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

__all__ = ["stop_signals"]

_STOP = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """Within the block SIGINT and SIGTERM raise KeyboardInterrupt in the main thread, even
    when the process started with them ignored or blocked; the previous handlers and mask are
    restored after it.

    uvicorn handles both signals itself while it serves and re-raises the one it got after its
    graceful shutdown; with this handler in place that arrives as KeyboardInterrupt too."""

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, interrupt) for sig in _STOP}
    blocked = signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
