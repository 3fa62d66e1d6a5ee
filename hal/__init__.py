"""Hardware abstraction layer: the axis contract, its backends and the HAL node."""

# first, before anything loads numpy: one BLAS thread per process (see the module)
from hal import blas_threads as _blas_threads  # noqa: F401
