"""Arrays as the project's compiled (numba) kernels take them.

The kernels' signatures are fixed at import (``cache=True``, compiled once per machine), so an
input must already have the signature's layout: C-contiguous, writable, of the given dtype.
"""

from __future__ import annotations

import numpy as np

__all__ = ["kernel_array"]


def kernel_array(x: np.ndarray, dtype: type, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``x`` (broadcast to ``shape``) as the kernels take it: C-contiguous, writable (a
    read-only view, e.g. of ``np.broadcast_to``, is copied)."""
    x = np.asarray(x) if shape is None else np.broadcast_to(x, shape)
    return np.require(x, dtype, ["C", "W"])
