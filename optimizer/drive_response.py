"""The frequency response of a drive description: what a controller message makes the axis do.

Evaluated from the very second-order sections the drive runs (at its sample rate), for loop plots
and analysis of logged experiments whatever family produced them.
"""

from __future__ import annotations

import numpy as np

from hal.messages import ControllerMsg
from optimizer.describing.higs_df import higs_df
from optimizer.frf_data import sos_frequency_response

__all__ = ["controller_response"]


def controller_response(ctrl: ControllerMsg, f_hz: np.ndarray) -> tuple[np.ndarray, str]:
    """``C(e^{j 2 pi f / fs})`` (N/m) of a drive description, and what it is: ``"exact"``
    (linear), ``"describing function"`` (HIGS) or ``"linear part"`` (reset: element omitted).
    ``f_hz`` in Hz, > 0."""
    f = np.asarray(f_hz, dtype=float)
    fs = ctrl.fs_hz
    pre = sos_frequency_response(ctrl.c_pre, f, fs)
    post = sos_frequency_response(ctrl.c_post, f, fs)
    par = sos_frequency_response(ctrl.c_par, f, fs)
    nl = ctrl.nonlinear
    if nl.kind == "higs" and nl.params is not None:
        d = higs_df(2.0 * np.pi * f, nl.params.omega_h_rad_s, nl.params.k_h)
        return par + pre * d * post, "describing function"
    return par + pre * post, "exact" if nl.kind == "none" else "linear part"
