# hal first: its package sets the BLAS thread default before numpy loads (hal/blas_threads.py)
import hal as _hal  # noqa: F401
