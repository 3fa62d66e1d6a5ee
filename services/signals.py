"""SIGTERM handled like Ctrl-C in our commands: ``docker stop`` and systemd send SIGTERM, whose
default action ends the process at once, without closing logs or stopping child nodes."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

__all__ = ["stop_signals"]


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """Within the block SIGTERM raises KeyboardInterrupt in the main thread, as SIGINT does.

    uvicorn handles both signals itself while it serves and re-raises the one it got after its
    graceful shutdown; with this handler in place that arrives as KeyboardInterrupt too."""

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
