"""The unit cube ``[0, 1]^d`` <-> a parameter box, log10-scaled per dimension where asked.

One mapping for every search: DIRECT's points, FBA's Sobol samples and the families'
``to_unit`` / ``from_unit`` (parameters in their own units; a log-scaled bound must be > 0).
"""

from __future__ import annotations

import numpy as np

__all__ = ["from_unit", "to_unit"]


def _scaled(x: np.ndarray, log: np.ndarray) -> np.ndarray:
    return np.where(log, np.log10(np.where(log, x, 1.0)), x)


def from_unit(u: np.ndarray, lower: np.ndarray, upper: np.ndarray, log: np.ndarray) -> np.ndarray:
    """Points ``u (..., d)`` of the unit cube (clipped to it) as parameters in
    ``[lower, upper]`` (clipped to the box against rounding)."""
    s_lo, s_hi = _scaled(lower, log), _scaled(upper, log)
    s = s_lo + np.clip(u, 0.0, 1.0) * (s_hi - s_lo)
    return np.clip(np.where(log, np.power(10.0, s), s), lower, upper)


def to_unit(x: np.ndarray, lower: np.ndarray, upper: np.ndarray, log: np.ndarray) -> np.ndarray:
    """Inverse of :func:`from_unit` (not clipped: a point outside the box maps outside)."""
    s_lo, s_hi = _scaled(lower, log), _scaled(upper, log)
    return (_scaled(np.asarray(x, float), log) - s_lo) / (s_hi - s_lo)
