"""The engineer's bound on ``|S_fb&ff|`` (seed 004, eq. 3) and the largest ``f1`` a loop meets.

The bound is given as data points ``(f / f1, |W| in dB)`` of a fixed shape that is shifted
along the frequency axis with ``f1``, the frequency where ``W = 1`` (0 dB)::

    W(f, f1) = W0(f / f1),   W0 interpolated linearly in (log f, dB), constant beyond the last
    point, continued with the first segment's slope below the first point.

``W0`` must be non-decreasing and pass 0 dB. Then ``W(f, f1)`` does not grow with ``f1`` at any
``f``, so the ``f1`` a loop meets form an interval ``(0, f1*]`` and::

    f1* = min_f  f / W0^{-1}(|S_fb&ff(f)|)

(0 when ``|S_fb&ff|`` exceeds the bound's ceiling somewhere). Maximising ``f1`` (seed §3) is
maximising ``f1*``; the design with ``f1`` fixed asks ``f1* >= f1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Bound", "DEFAULT_BOUND_POINTS"]

#: +40 dB/dec through (f1, 0 dB), then +20 dB/dec to 12 dB at 4 f1 and a 20 dB ceiling from
#: 10 f1: above the bandwidth ``|S_fb| ~ 1`` and the ceiling is what ``|1 - P C_ff|`` may
#: reach at the structural modes (a rigid-body feedforward multiplies the error there by
#: ``|P m s^2|``, ~4 at wb-ref's 1 kHz mode), while near ``f1`` and the first resonance the
#: bound is what shapes the design
DEFAULT_BOUND_POINTS: tuple[tuple[float, float], ...] = (
    (0.01, -80.0), (1.0, 0.0), (4.0, 12.0), (10.0, 20.0),
)  # fmt: skip


@dataclass(frozen=True)
class Bound:
    """``W0`` from ``points`` ``((f/f1, dB), ...)``, ratios increasing, dB non-decreasing,
    with 0 dB inside its range. Errors name the field."""

    points: tuple[tuple[float, float], ...] = DEFAULT_BOUND_POINTS

    def __post_init__(self) -> None:
        p = np.asarray(self.points, float)
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
            raise ValueError("bound_points: expected at least two [f/f1, dB] pairs")
        if not np.all(np.isfinite(p)):
            raise ValueError("bound_points: every value must be finite")
        if np.any(p[:, 0] <= 0) or np.any(np.diff(p[:, 0]) <= 0):
            raise ValueError("bound_points: the ratios f/f1 must be > 0 and increasing")
        if np.any(np.diff(p[:, 1]) < 0) or p[1, 1] <= p[0, 1]:
            raise ValueError("bound_points: the dB values must not decrease (the first "
                             "segment must rise)")  # fmt: skip
        if not (p[0, 1] <= 0.0 <= p[-1, 1]):
            raise ValueError("bound_points: the shape must pass 0 dB (that is where f = f1)")

    @property
    def _x(self) -> np.ndarray:
        return np.log10(np.asarray(self.points, float)[:, 0])

    @property
    def _db(self) -> np.ndarray:
        return np.asarray(self.points, float)[:, 1]

    @property
    def ceiling_db(self) -> float:
        """The highest value of the bound (dB)."""
        return float(self._db[-1])

    def w0_db(self, ratio: np.ndarray) -> np.ndarray:
        """``W0(f / f1)`` in dB for ratios (any shape)."""
        x, db = self._x, self._db
        lx = np.log10(np.asarray(ratio, float))
        slope = (db[1] - db[0]) / (x[1] - x[0])
        return np.where(lx < x[0], db[0] + slope * (lx - x[0]), np.interp(lx, x, db))

    def w(self, f_hz: np.ndarray, f1_hz: float | np.ndarray) -> np.ndarray:
        """``|W(f, f1)|`` (linear magnitude) at ``f_hz``; ``f1_hz`` broadcast against it."""
        return 10.0 ** (self.w0_db(np.asarray(f_hz, float) / np.asarray(f1_hz, float)) / 20.0)

    def inverse_ratio(self, mag: np.ndarray) -> np.ndarray:
        """The smallest ratio ``f/f1`` at which ``W0`` reaches ``mag`` (linear magnitude);
        inf above the ceiling."""
        x, db = self._x, self._db
        m_db = 20.0 * np.log10(np.maximum(np.asarray(mag, float), 1e-300))
        slope = (db[1] - db[0]) / (x[1] - x[0])
        # on flat segments np.interp would be ambiguous: use the strictly rising points only
        keep = np.r_[True, np.diff(db) > 0]
        lx = np.where(
            m_db < db[0], x[0] + (m_db - db[0]) / slope, np.interp(m_db, db[keep], x[keep])
        )
        return np.where(m_db > db[-1], np.inf, 10.0**lx)

    def max_f1(self, f_hz: np.ndarray, s_mag: np.ndarray) -> np.ndarray:
        """``f1*`` (Hz) of ``|S_fb&ff|`` magnitudes ``s_mag (..., n_f)`` on ``f_hz (n_f,)``:
        the largest ``f1`` with ``|S| <= W(f, f1)`` at every line (0 if none)."""
        r = self.inverse_ratio(s_mag)
        with np.errstate(divide="ignore"):
            return np.min(np.asarray(f_hz, float) / r, axis=-1)
