"""The uncertainty disk of a measured FRF: which plants the measurement could have come from.

Model of line ``i``: the job's FRF at amplitude ``A1`` is ``P_i = P0_i + b_i + n_i`` (``P0`` the
linear plant, ``b`` the bias of amplitude-dependent nonlinearities, ``n`` noise), the second
identification at ``A2 = A1 / 2`` is ``P2_i = P0_i + b2_i + n2_i``.

* noise: ``|n| <= variance_sigmas sqrt(var)``, the FRF's own variance per line (scatter over the
  periods);
* amplitude dependence: friction (and any other amplitude-dependent nonlinearity) is periodic
  with the excitation, so it never shows in the variance, but it biases the FRF by an amount
  that falls with the amplitude. If it falls like ``A^-alpha``, ``b = -q (P - P2 - n + n2)``
  with ``q = 1 / (2^alpha - 1)``; ``amplitude_factor = q_max = 2`` covers ``alpha >= 0.58``
  (measured on the population: ``alpha ~ 0.7..1``). ``q`` runs over ``[0, q_max]``, so the
  plant lies on the segment from ``P`` to ``P + q_max (P - P2)``; the disk is the one with that
  segment as its diameter: centre ``c = P + (q_max / 2) (P - P2)`` (for ``alpha = 1``, ``2 P -
  P2``, the FRF extrapolated to infinite amplitude), radius ``(q_max / 2) |P - P2|``, half the
  radius of the disk around ``P`` that covers the same ``q`` (the former model);
* ``relative_floor``: what neither shows (the stack mode moving with position, drift, the
  deviation of the bias from the ``A^-alpha`` law at the stack mode): a relative error on every
  line. Without a second FRF the floor is the only allowance for friction, so it defaults to
  10 % then (the former Nyquist allowance) and 1 % with one (calibration on wb-111..126,
  README).

So, with ``s = variance_sigmas``, ``d = P - P2``, ``q = q_max``:

    ``r_c = (q / 2) |d| + (1 + q) s sigma + q s sigma2 + floor |P|``  around ``c``,
    ``r   =  q      |d| + (1 + q) s sigma + q s sigma2 + floor |P|``  around ``P``,

(the noise enters the bias estimate through ``d``, hence the ``(1 + q)`` and ``q``). The
certificate (:func:`~optimizer.feasibility.robustness.check_lti`) uses the centred disk
``(centre, centre_radius)``; ``radius`` is the same set's cover around the measured ``P`` for
code that takes the measured FRF as the nominal plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optimizer.feasibility.low_frequency import (
    LowFrequencyModel,
    LowFrequencyOptions,
    fit_low_frequency,
)
from optimizer.frf_data import Frd, FrdError


@dataclass(frozen=True)
class UncertaintyOptions:
    """Weights of the terms of the radius (module docstring); ``relative_floor=None``:
    10 % without a second FRF, 0.5 % of the local ``|P|`` with one; ``direction_factor``: how
    far the bias may turn away from its segment, ``segment_factors``: the ``q`` range of the
    segment (:func:`bias_segment`)."""

    variance_sigmas: float = 3.0
    amplitude_factor: float = 2.0
    relative_floor: float | None = None
    floor_lines: int = 2
    direction_factor: float = 50.0
    segment_factors: tuple[float, float] = (0.3, 1.8)

    def __post_init__(self) -> None:
        for name in ("variance_sigmas", "amplitude_factor", "direction_factor"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise FrdError(name, f"must be finite and >= 0, got {v}")
        f = self.relative_floor
        if f is not None and not (np.isfinite(f) and 0 <= f < 1):
            raise FrdError("relative_floor", f"must be in [0, 1), got {f}")
        lo, hi = self.segment_factors
        if not (np.isfinite(hi) and 0 <= lo <= hi):
            raise FrdError("segment_factors", f"need 0 <= q_min <= q_max, got {(lo, hi)}")
        if int(self.floor_lines) != self.floor_lines or self.floor_lines < 0:
            raise FrdError("floor_lines", f"must be an integer >= 0, got {self.floor_lines}")

    def floor(self, has_second: bool) -> float:
        """The relative floor in use."""
        if self.relative_floor is not None:
            return self.relative_floor
        return 0.005 if has_second else 0.10


def local_magnitude(response: np.ndarray, lines: int) -> np.ndarray:
    """``max |P|`` over each line and its ``lines`` neighbours on either side (``(n_freq,)``)."""
    mag = np.abs(np.asarray(response))
    if lines <= 0:
        return mag
    pad = np.pad(mag, lines, mode="edge")
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * lines + 1).max(axis=1)


def _sigma(frd: Frd) -> np.ndarray | float:
    if frd.variance is None:
        return 0.0
    return np.sqrt(np.broadcast_to(frd.variance, np.shape(frd.response)))


def centred_disk(
    plant: Frd, second: Frd | None = None, options: UncertaintyOptions | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(centre (m/N, complex), radius (m/N))`` per line of ``plant`` (``(n_freq,)`` each):
    the disk of the module docstring (without ``second``: centred on ``plant``)."""
    opt = options or UncertaintyOptions()
    p = np.asarray(plant.response)
    if p.ndim != 1:
        raise FrdError("plant.response", f"expected one FRF (n_freq,), got {p.shape}")
    s = opt.variance_sigmas
    r = opt.floor(second is not None) * local_magnitude(p, opt.floor_lines) + s * _sigma(plant)
    if second is None:
        return p, r
    if not np.array_equal(second.frequencies_hz, plant.frequencies_hz):
        raise FrdError("second.frequencies_hz", "must be the plant's grid")
    q = opt.amplitude_factor
    d = p - np.asarray(second.response)
    r = r + 0.5 * q * np.abs(d) + q * s * (_sigma(plant) + _sigma(second))
    return p + 0.5 * q * d, r


def plant_radius(
    plant: Frd, second: Frd | None = None, options: UncertaintyOptions | None = None
) -> np.ndarray:
    """Uncertainty radius ``r`` (m/N) per line around the measured ``plant`` (``(n_freq,)``):
    the disk of :func:`centred_disk` grown by its centre's offset.

    second: the same axis identified at another amplitude, on the same grid (or ``None``).
    """
    c, rc = centred_disk(plant, second, options)
    return rc + np.abs(c - np.asarray(plant.response))


@dataclass(frozen=True, eq=False)
class PlantSet:
    """Every plant the measurement could have come from: the measured ``plant`` with its disk
    radius per line (m/N) around it, the low-frequency box below its lowest line, and the same
    set's tighter disk around the bias-corrected ``centre`` (m/N) with ``centre_radius`` (m/N),
    which the certificate uses (``None``: the measured plant and ``radius``), and the same
    plants as the bias segment ``segment_centre ± segment_half`` grown by ``segment_radius`` (m/N;
    ``None`` without a second FRF), which keeps the bias's direction (:func:`bias_segment`)."""

    plant: Frd
    radius: np.ndarray
    low: LowFrequencyModel
    centre: np.ndarray | None = None
    centre_radius: np.ndarray | None = None
    segment_centre: np.ndarray | None = None
    segment_half: np.ndarray | None = None
    segment_radius: np.ndarray | None = None

    @property
    def nominal(self) -> Frd:
        """The centre of the disks as an FRF on the plant's grid (the certificate's nominal)."""
        if self.centre is None:
            return self.plant
        return Frd(self.plant.frequencies_hz, self.centre)

    @property
    def nominal_radius(self) -> np.ndarray:
        """The disk radius (m/N) around :attr:`nominal`."""
        return self.radius if self.centre_radius is None else self.centre_radius

    @property
    def bias(self) -> np.ndarray:
        """Half the bias segment per line (m/N, complex): the bias model puts the plant on the
        segment :attr:`bias_centre` ``± bias`` (:func:`bias_segment`); zero without a second
        FRF."""
        if self.segment_half is None:
            return np.zeros(np.shape(self.plant.response), dtype=complex)
        return self.segment_half

    @property
    def bias_centre(self) -> np.ndarray:
        """The bias segment's midpoint per line (m/N; without a second FRF :attr:`nominal`)."""
        if self.segment_centre is None:
            return np.asarray(self.nominal.response)
        return self.segment_centre

    @property
    def bias_radius(self) -> np.ndarray:
        """How far (m/N) from the bias segment a plant of the set may lie (without a second
        FRF the disk's radius around :attr:`nominal`)."""
        return self.nominal_radius if self.segment_radius is None else self.segment_radius

    def summary(self) -> dict:
        """For reports and logs: the plant type and the radii relative to ``|P|``."""
        rel = self.radius / np.abs(self.plant.response)
        relc = self.nominal_radius / np.abs(self.plant.response)
        return {
            **self.low.summary(),
            "relative_radius_max": float(np.max(rel)),
            "relative_radius_at_f1": float(rel[0]),
            "relative_centre_radius_max": float(np.max(relc)),
            "relative_centre_radius_at_f1": float(relc[0]),
        }


def plant_set(
    plant: Frd,
    second: Frd | None = None,
    options: UncertaintyOptions | None = None,
    low_options: LowFrequencyOptions | None = None,
) -> PlantSet:
    """:class:`PlantSet` of a measured FRF (``second``: the FRF at half the amplitude, optional;
    the low-frequency box is fitted to the centred disks, the reported estimate to their
    centres)."""
    c, rc = centred_disk(plant, second, options)
    r = rc + np.abs(c - np.asarray(plant.response))
    low = fit_low_frequency(Frd(plant.frequencies_hz, c), rc, low_options)
    if second is None:
        return PlantSet(plant, r, low, c, rc)
    return PlantSet(plant, r, low, c, rc, *bias_segment(plant, second, c, rc, options))


def bias_segment(
    plant: Frd,
    second: Frd,
    centre: np.ndarray,
    centre_radius: np.ndarray,
    options: UncertaintyOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plants of the bias model as a segment with a margin, per line (``(n_freq,)`` each):
    ``(midpoint (m/N, complex), half segment (m/N, complex), radius (m/N))``; ``centre`` and
    ``centre_radius`` are :func:`centred_disk`'s for the same FRFs and options.

    The segment is ``P + q (P - P2)``, ``q in segment_factors`` (the disk of
    :func:`centred_disk` covers ``q in [0, amplitude_factor]``),
    which keeps the bias's direction; the radius is the disk's noise and floor terms plus
    ``min(1, direction_factor (|d| / |c|)^2) |d|`` (``d = P - P2``, ``c`` the disk's centre).

    Calibrated on wb-111..126 (used by no test or validation), the true linear plant projected
    on the line ``P + q d`` where ``|d| > 2 %`` of ``|P|``: ``q`` 0.57..1.55 at 10-20 Hz,
    0.82..1.14 at 20-40 Hz, 0.87..1.07 at 40-100 Hz (friction's bias falls like ``A^-alpha``,
    ``alpha`` 0.72..1.5), on wb-201..210 (the validation machines) 0.56..1.38; ``[0.3, 1.8]``
    leaves 1.9x below and 1.45x above the centre ``q = 1`` (``alpha >= 0.64``, the disk's
    ``q_max = 2`` stays for HIGS and reset). The ``A^-alpha`` law keeps the direction
    only where friction is a small part of the response; where it is a large part (10-20 Hz,
    ``|d| / |c|`` 0.1-0.3) it turns with the amplitude: the true plant's distance from the
    segment, beyond the noise terms, was at most ``31.6 (|d| / |c|)^2 |d|``; the default
    factor 50 leaves 1.6x on the worst line.
    """
    opt = options or UncertaintyOptions()
    c, rc = centre, centre_radius
    p = np.asarray(plant.response)
    d = p - np.asarray(second.response)
    q_lo, q_hi = opt.segment_factors
    rest = np.maximum(rc - 0.5 * opt.amplitude_factor * np.abs(d), 0.0)  # noise and floor terms
    with np.errstate(divide="ignore", invalid="ignore"):
        turn = np.where(np.abs(c) > 0, opt.direction_factor * (np.abs(d) / np.abs(c)) ** 2, 1.0)
    radius = rest + np.minimum(turn, 1.0) * np.abs(d)
    return p + 0.5 * (q_lo + q_hi) * d, 0.5 * (q_hi - q_lo) * d, radius
