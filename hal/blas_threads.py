"""One BLAS/OpenMP thread per Settle process unless the environment already says otherwise.

Why: Settle's linear algebra is small (Gaussian-process fits of ~120 points, Cholesky factors
of a few hundred, candidate batches of 32), where a BLAS's worker threads cost more than they
save, and a service runs several such jobs (and HAL nodes) side by side on few cores. Measured
on the 2-core machine with other work running (load ~3): one ESC run on wb-ref (173
experiments, in process) took 54.8 s of CPU with OpenBLAS's default threads and 16.7 s with
one; its GP fits alone 23.7 s and 1.8 s (profiled). The results are the same to the last bit
either way.

The variables are read when numpy first loads OpenBLAS, so this must run before numpy's first
import: ``hal/__init__.py`` imports it, and ``optimizer`` and ``services`` import ``hal`` first.
A user who wants more threads sets e.g. ``OPENBLAS_NUM_THREADS=2`` (then this leaves it alone).
"""

from __future__ import annotations

import os

#: the thread-count variables of the BLAS / OpenMP runtimes numpy and scipy may load
VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

for _name in VARIABLES:
    os.environ.setdefault(_name, "1")
