"""Every Settle process runs one BLAS thread unless its environment asks for more
(hal/blas_threads.py): checked on the OpenBLAS numpy really loads, in fresh interpreters."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hal.blas_threads import VARIABLES

# the thread count of the OpenBLAS inside numpy's wheel, read from the library itself
_PROBE = """
import glob, os, ctypes, sys
{imports}
import numpy
lib = glob.glob(os.path.join(os.path.dirname(numpy.__file__), os.pardir, "numpy.libs",
                             "*openblas*"))
blas = ctypes.CDLL(lib[0])
print(blas.scipy_openblas_get_num_threads64_())
"""


def _threads(imports: str, **env: str) -> int:
    clean = {k: v for k, v in os.environ.items() if k not in VARIABLES}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE.format(imports=imports)],
        env={**clean, **env}, capture_output=True, text=True, check=True, timeout=60,
    )  # fmt: skip
    return int(out.stdout.strip())


@pytest.mark.parametrize("package", ["hal", "optimizer", "services.cli"])
def test_importing_settle_first_gives_one_blas_thread(package: str) -> None:
    assert _threads(f"import {package}") == 1


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one core: OpenBLAS's default is 1")
def test_without_settle_numpy_keeps_its_default() -> None:
    # the peer: the same probe without our import sees OpenBLAS's own default (one per core)
    assert _threads("") > 1


def test_an_explicit_setting_is_left_alone() -> None:
    assert _threads("import services.cli", OPENBLAS_NUM_THREADS="2") == 2
