"""SIGINT and SIGTERM stop our commands as Ctrl-C does, whatever the parent left in place.

``docker stop`` and systemd send SIGTERM, whose default action ends the process at once,
without closing logs or stopping child nodes. A parent can also hand a process SIGINT ignored
(a background job of a non-interactive shell: Python then keeps it ignored) or blocked in the
signal mask; either way ``kill -INT`` would let a job run to its end. The HAL's
:func:`~hal.stop_signal.stop_handler` installs the handler over both."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

from hal.stop_signal import stop_handler

__all__ = ["stop_signals"]


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """Within the block SIGINT and SIGTERM raise KeyboardInterrupt in the main thread, even
    when the process started with them ignored or blocked.

    uvicorn handles both signals itself while it serves and re-raises the one it got after its
    graceful shutdown; with this handler in place that arrives as KeyboardInterrupt too."""

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    with stop_handler(interrupt):
        yield
