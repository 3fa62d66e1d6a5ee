"""Trace metrics of point-to-point moves (DESIGN.md §5.1).

Conventions shared by every function here:

- ``e`` is the servo error trace in m, sampled at ``fs`` Hz; sample ``k`` is at time ``k / fs`` s.
- A move is one row ``(start, end_of_motion, end_of_dwell)`` of end-exclusive sample indices
  (as :class:`sim_backend.trajectory.TaskSignals` and ``MotionResult`` give them). The reference
  is stationary from sample ``end_of_motion`` on, so ``t_m`` is that sample; the settling window
  of the move is ``e[end_of_motion:end_of_dwell]``. Segments of all repetitions are just more rows.
- ``tau`` is measured in samples from ``t_m``; settling times are returned in seconds.
"""

from __future__ import annotations

import numpy as np
from scipy import signal as sps


class MetricsError(ValueError):
    """Bad input to a metric; ``field`` names the offending argument."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def _trace(e: np.ndarray) -> np.ndarray:
    arr = np.asarray(e, dtype=float)
    if arr.ndim != 1:
        raise MetricsError("e", f"expected a 1-D trace, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MetricsError("e", "contains NaN or inf (a tripped experiment has no metrics)")
    return arr


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0.0):
        raise MetricsError(name, f"must be finite and > 0, got {value!r}")
    return v


def _bounds(e_b: float | np.ndarray) -> np.ndarray:
    b = np.atleast_1d(np.asarray(e_b, dtype=float))
    if b.ndim != 1 or b.size == 0:
        raise MetricsError("e_b", "expected a scalar or a 1-D array of error bounds (m)")
    if not np.all(np.isfinite(b) & (b > 0.0)):
        raise MetricsError("e_b", "every error bound must be finite and > 0 m")
    return b


def _window(n: int, t_m_index: int, end_index: int) -> tuple[int, int]:
    t_m, end = int(t_m_index), int(end_index)
    if not 0 <= t_m <= n:
        raise MetricsError("t_m_index", f"{t_m} is outside the trace of {n} samples")
    if not t_m < end <= n:
        raise MetricsError("end_index", f"must satisfy t_m_index < end_index <= {n}, got {end}")
    return t_m, end


def _segments(segments: np.ndarray, n: int) -> np.ndarray:
    seg = np.asarray(segments)
    if seg.ndim != 2 or seg.shape[1] != 3 or seg.shape[0] == 0:
        raise MetricsError("segments", f"expected an (n_moves, 3) array, got shape {seg.shape}")
    if not np.issubdtype(seg.dtype, np.integer):
        if not np.all(seg == np.round(seg)):
            raise MetricsError("segments", "sample indices must be integers")
        seg = seg.astype(np.int64)
    bad = ~((seg[:, 0] >= 0) & (seg[:, 0] <= seg[:, 1]) & (seg[:, 1] < seg[:, 2]))
    bad |= seg[:, 2] > n
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise MetricsError(
            f"segments[{i}]",
            f"need 0 <= start <= end_of_motion < end_of_dwell <= {n}, got {seg[i].tolist()}",
        )
    return seg.astype(np.int64)


def _tau(tau_samples: float | np.ndarray) -> np.ndarray:
    tau = np.atleast_1d(np.asarray(tau_samples, dtype=float))
    if tau.ndim != 1 or not np.all(np.isfinite(tau) & (tau >= 0.0)):
        raise MetricsError("tau_samples", "expected finite values >= 0 (samples after t_m)")
    # The window is t >= t_m + tau: the first sample inside is ceil(tau); the tolerance keeps
    # a bisection midpoint like 120.0000000001 on sample 120.
    return np.ceil(tau - 1e-9).astype(np.int64)


def settling_time_vs_bound(
    e: np.ndarray, fs: float, t_m_index: int, end_index: int, e_b: float | np.ndarray
) -> np.ndarray:
    """Settling time (s) of one move for each error bound in ``e_b`` (m) (seed 001, Fig. 5).

    ``t_s = max{s in [0, T - t_m] : |e(t_m + s)| > e_b}`` (seed 000, eq. 5) with the crossing
    interpolated linearly between the last sample outside the bound and the next one
    (seed 002, §5-2-5): the signed error is interpolated to the bound on the side of the last
    outside sample, so a piecewise-linear error gives its exact crossing.
    Returns 0 when the error never leaves the bound after ``t_m``. When the last sample of the
    window is still outside, the move never settled: the window length
    ``(end_index - t_m_index) / fs`` is returned (check with :func:`settled`).
    """
    e = _trace(e)
    fs = _positive("fs", fs)
    t_m, end = _window(e.size, t_m_index, end_index)
    bounds = _bounds(e_b)
    w = e[t_m:end]
    a = np.abs(w)
    # Suffix maximum: the last sample above b is the last k with tail_max[k] > b, and
    # tail_max is non-increasing, so one searchsorted answers every bound at once.
    tail_max = np.maximum.accumulate(a[::-1])[::-1]
    n_out = np.searchsorted(-tail_max, -bounds, side="left")  # count of k with tail_max[k] > b
    k = n_out - 1
    t_s = np.zeros(bounds.shape)
    never = k == w.size - 1
    t_s[never] = w.size / fs
    mid = (k >= 0) & ~never
    km = k[mid]
    e0, e1 = w[km], w[km + 1]
    target = np.sign(e0) * bounds[mid]
    frac = (e0 - target) / (e0 - e1)
    t_s[mid] = (km + frac) / fs
    return t_s


def settling_time(e: np.ndarray, fs: float, t_m_index: int, end_index: int, e_b: float) -> float:
    """Settling time (s) of one move for bound ``e_b`` (m); see :func:`settling_time_vs_bound`."""
    return float(settling_time_vs_bound(e, fs, t_m_index, end_index, float(e_b))[0])


def settled(e: np.ndarray, t_m_index: int, end_index: int, e_b: float) -> bool:
    """True when the move's error is inside the bound (m) at the end of its window.

    False means :func:`settling_time` returned the window length as a stand-in.
    """
    e = _trace(e)
    _, end = _window(e.size, t_m_index, end_index)
    return bool(abs(e[end - 1]) <= _bounds(e_b)[0])


def settling_times(e: np.ndarray, fs: float, segments: np.ndarray, e_b: float) -> np.ndarray:
    """Settling time (s) of every move (one per ``segments`` row) for bound ``e_b`` (m)."""
    e = _trace(e)
    seg = _segments(segments, e.size)
    return np.array([settling_time(e, fs, s[1], s[2], e_b) for s in seg])


def unsettled_moves(e: np.ndarray, segments: np.ndarray, e_b: float) -> np.ndarray:
    """Indices of the moves whose error is still outside ``e_b`` (m) at the end of the dwell."""
    e = _trace(e)
    seg = _segments(segments, e.size)
    b = _bounds(e_b)[0]
    return np.flatnonzero(np.abs(e[seg[:, 2] - 1]) > b)


def worst_settling_time(e: np.ndarray, fs: float, segments: np.ndarray, e_b: float) -> float:
    """Worst-case settling time (s) over all moves and repetitions (DESIGN.md §5.1)."""
    return float(np.max(settling_times(e, fs, segments, e_b)))


def censored_worst_settling_time(
    e: np.ndarray, fs: float, segments: np.ndarray, e_b: float
) -> tuple[float, bool]:
    """:func:`worst_settling_time` (s) and whether it is censored: a move still outside ``e_b``
    (m) at the end of its dwell, so the time is only a lower bound (a validation's verdict)."""
    return worst_settling_time(e, fs, segments, e_b), bool(unsettled_moves(e, segments, e_b).size)


def worst_settling_time_vs_bound(
    e: np.ndarray, fs: float, segments: np.ndarray, e_b: np.ndarray
) -> np.ndarray:
    """Worst-case settling time (s) over moves for each bound in ``e_b`` (m) (seed 001, Fig. 5)."""
    e = _trace(e)
    seg = _segments(segments, e.size)
    per_move = np.stack([settling_time_vs_bound(e, fs, s[1], s[2], e_b) for s in seg])
    return per_move.max(axis=0)


def peak_after_per_move(e: np.ndarray, segments: np.ndarray, tau_samples: np.ndarray) -> np.ndarray:
    """``max_{t in [t_m + tau, T]} |e(t)|`` (m) per move and tau: shape ``(n_moves, n_tau)``.

    ``tau_samples`` (samples after ``t_m``, any real >= 0, rounded up to the next sample) may
    be an array: the tuner evaluates every tau from one stored trace. A window that starts
    after the end of the dwell is empty and gives 0, as the indicator of seed 000 eq. 11 does.
    """
    e = _trace(e)
    seg = _segments(segments, e.size)
    tau = _tau(tau_samples)
    out = np.zeros((seg.shape[0], tau.size))
    for i, (_, t_m, end) in enumerate(seg):
        a = np.abs(e[t_m:end])
        tail_max = np.maximum.accumulate(a[::-1])[::-1]
        inside = tau < a.size
        out[i, inside] = tail_max[tau[inside]]
    return out


def peak_after(e: np.ndarray, segments: np.ndarray, tau_samples: np.ndarray) -> np.ndarray:
    """``J(tau) = max over moves of max_{t in [t_m + tau, T]} |e(t)|`` (m), seed 000 eq. 10/11.

    One value per entry of ``tau_samples``; see :func:`peak_after_per_move`.
    """
    return peak_after_per_move(e, segments, tau_samples).max(axis=0)


def iae_before(
    e: np.ndarray, fs: float, segments: np.ndarray, tau_samples: np.ndarray
) -> np.ndarray:
    """IAE cost of seed 001 eq. 3: ``V(tau) = sum over moves of int_{t_m}^{t_m + tau} |e| dt``.

    In m·s, one value per tau (samples). The integral is the rectangle sum over the samples
    ``t_m <= k < t_m + tau`` times ``1/fs`` (the error is held between samples), clipped to the
    move's dwell. Seed 001 minimises it subject to ``peak_after(tau) <= e_b``; use
    :func:`iae_cost` for both at once. (The lower integration limit is garbled in our copy of
    seed 001; its text reads "integral absolute error over a time interval with duration tau
    after the reference motion has finished", which is what this computes.)
    """
    e = _trace(e)
    fs = _positive("fs", fs)
    seg = _segments(segments, e.size)
    tau = _tau(tau_samples)
    total = np.zeros(tau.size)
    for _, t_m, end in seg:
        csum = np.concatenate(([0.0], np.cumsum(np.abs(e[t_m:end]))))
        total += csum[np.minimum(tau, end - t_m)] / fs
    return total


def iae_cost(
    e: np.ndarray, fs: float, segments: np.ndarray, tau_samples: np.ndarray, e_b: float
) -> tuple[np.ndarray, np.ndarray]:
    """Seed 001 eq. 3 as a pair: the IAE ``V(tau)`` (m·s) and whether the bound ``e_b`` (m)
    holds after ``t_m + tau`` in every move (bool), one entry per tau (samples)."""
    b = _bounds(e_b)[0]
    return iae_before(e, fs, segments, tau_samples), peak_after(e, segments, tau_samples) <= b


def rms_after_settling(e: np.ndarray, fs: float, segments: np.ndarray, e_b: float) -> np.ndarray:
    """RMS error (m) of each move from its settling instant to the end of its dwell.

    Uses the samples at or after ``t_m + t_s`` (seed 002, Table 5-3). NaN for a move that never
    settled (nothing is left to average).
    """
    e = _trace(e)
    seg = _segments(segments, e.size)
    t_s = settling_times(e, fs, seg, e_b)
    out = np.full(seg.shape[0], np.nan)
    for i, (_, t_m, end) in enumerate(seg):
        first = t_m + int(np.ceil(t_s[i] * fs - 1e-9))
        if first < end and abs(e[end - 1]) <= e_b:
            out[i] = float(np.sqrt(np.mean(e[first:end] ** 2)))
    return out


def window_psd(
    e: np.ndarray,
    fs: float,
    start_index: int,
    end_index: int,
    *,
    method: str = "periodogram",
    window: str = "hann",
    nfft: int | None = None,
    nperseg: int | None = None,
    detrend: str | bool = "constant",
) -> tuple[np.ndarray, np.ndarray]:
    """One-sided PSD (m^2/Hz) of ``e[start_index:end_index]`` at frequencies (Hz).

    ``method`` is ``"periodogram"`` (one segment, e.g. ``nfft = 3 * length`` for the
    zero padding of seed 002 Fig. 5-22) or ``"welch"`` (averaged segments of ``nperseg``).
    Density scaling: ``sum(psd) * df`` is the (detrended) mean square of the window.
    """
    e = _trace(e)
    fs = _positive("fs", fs)
    start, end = _window(e.size, start_index, end_index)
    x = e[start:end]
    if method == "periodogram":
        f, p = sps.periodogram(
            x, fs=fs, window=window, nfft=nfft, detrend=detrend, scaling="density"
        )
    elif method == "welch":
        f, p = sps.welch(
            x,
            fs=fs,
            window=window,
            nperseg=nperseg,
            nfft=nfft,
            detrend=detrend,
            scaling="density",
        )
    else:
        raise MetricsError("method", f"expected 'periodogram' or 'welch', got {method!r}")
    return f, p


def cumulative_psd(f_hz: np.ndarray, psd: np.ndarray) -> np.ndarray:
    """Cumulative power (m^2) up to each frequency of a one-sided PSD on a uniform grid (Hz).

    Rectangle sum ``cumsum(psd) * df``, so the last value is the mean square the PSD carries
    (Parseval) exactly, without the half-bin error of a trapezoid.
    """
    f = np.asarray(f_hz, dtype=float)
    p = np.asarray(psd, dtype=float)
    if f.ndim != 1 or f.size < 2 or p.shape != f.shape:
        raise MetricsError("psd", "expected 1-D f_hz and psd of equal length >= 2")
    df = np.diff(f)
    if not np.allclose(df, df[0], rtol=1e-9):
        raise MetricsError("f_hz", "frequency grid must be uniform")
    return np.cumsum(p) * df[0]


def rms_at_rest(e: np.ndarray, segments: np.ndarray) -> float:
    """RMS error (m) while the reference is at rest: over every move's
    ``e[end_of_motion:end_of_dwell]`` together (seed 002 use case 1: the settling and bonding
    stages of the Fig. 5-2 move; the tracking stage is left out)."""
    e = _trace(e)
    seg = _segments(segments, e.size)
    parts = [e[s[1] : s[2]] for s in seg]
    n = sum(p.size for p in parts)
    if n == 0:
        raise MetricsError("segments", "no sample at rest")
    return float(np.sqrt(sum(float(np.dot(p, p)) for p in parts) / n))
