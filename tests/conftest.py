"""Guards of the whole test run."""

from __future__ import annotations

import faulthandler
import os
import sys

import pytest

import hal  # noqa: F401  (before numpy: one BLAS thread in the test process too, as in ours)

# A failed test that leaves a Zenoh session open can keep the interpreter from exiting after the
# report (its native threads outlive the test), and CI would then wait out its whole time budget
# instead of showing the failure. faulthandler's watchdog is a C thread: it still fires when
# the interpreter is stuck in finalisation, dumps every thread's stack and exits with status 1.
EXIT_GRACE_S = float(os.environ.get("SETTLE_TEST_EXIT_GRACE_S", "120"))


def pytest_unconfigure(config: pytest.Config) -> None:
    sys.stderr.flush()
    faulthandler.dump_traceback_later(EXIT_GRACE_S, exit=True)
