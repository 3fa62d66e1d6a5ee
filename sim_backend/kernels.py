"""Compiled sample loops: plant + controller + nonlinearities, one sample at a time.

The closed loop cannot be vectorised over time (every sample depends on the previous one), so
this is the one place with a loop over samples, compiled with numba (``cache=True``: compiled
once per machine, reused across processes). Everything here takes plain arrays; the Python side
(:mod:`sim_backend.runtime`, :mod:`sim_backend.experiment`) packs them.

The loop is bound by the coefficients it loads and the multiply-adds it issues (~36 ns a sample
on the reference machine; the README's performance section lists what each measure bought): the
plant runs in the coordinates of :mod:`sim_backend.modal`, the friction and ripple forces use
:mod:`sim_backend.inline_math` (no calls: a call spills every live register), sums are balanced
trees, and only multiply-add contraction is allowed (no reordering, the same result every run).
numba keys its cache on this file alone: after editing ``inline_math``, ``modal`` or ``noise``
in a development checkout, delete ``sim_backend/__pycache__/*.nb*``.

Status codes returned by :func:`closed_loop`: see ``STATUS_*``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sim_backend.inline_math import sin_and_sin2, tanh
from sim_backend.modal import CURRENT, MECH_BLOCK, MODE, XST_ROW

#: floating-point contraction only (a*b + c -> one fused multiply-add, no reordering): the same
#: result on every run of one machine, 12 % faster (measured)
_FM = {"contract"}

STATUS_OK = 0
STATUS_ERROR_LIMIT = 1
STATUS_FORCE_LIMIT = 2
STATUS_NON_FINITE = 3

NL_NONE = 0
NL_HIGS = 1
NL_RESET = 2

# indices into the packed nonlinear plant vector (Stage.nonlinear_vector), N_PLANT_PARAMS long
(P_COULOMB, P_STRIBECK, P_CABLE, P_CABLE3, P_PITCH, P_RIPPLE, P_COGGING, P_STACK_K,
 P_STACK_SLOPE, P_FORCE_LIMIT, P_QUANT, P_NOISE) = range(12)  # fmt: skip
N_PLANT_PARAMS = 12


@njit(cache=True, inline="always", fastmath=_FM)
def sos_step(sos: np.ndarray, z: np.ndarray, x: float) -> float:
    """One sample through a cascade of direct-form-II-transposed biquads (state ``z`` (n, 2))."""
    for i in range(sos.shape[0]):
        y = sos[i, 0] * x + z[i, 0]
        z[i, 0] = sos[i, 1] * x - sos[i, 4] * y + z[i, 1]
        z[i, 1] = sos[i, 2] * x - sos[i, 5] * y
        x = y
    return x


@njit(cache=True, inline="always", fastmath=_FM)
def higs_step(u_prev: float, e: float, omega_h_ts: float, k_h: float) -> float:
    """Projection form ``clip(u_prev + omega_h Ts e, between 0 and k_h e)``."""
    v = u_prev + omega_h_ts * e
    edge = k_h * e
    lo = min(0.0, edge)
    hi = max(0.0, edge)
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@njit(cache=True, inline="always", fastmath=_FM)
def _modal_pair(pv, b, za, zb, f, u, ds, dk):
    """Next ``(z_2b, z_2b+1)`` of mechanics block ``b`` (layout: sim_backend.modal)."""
    o = MECH_BLOCK * b
    return (
        (pv[o] * za + pv[o + 2] * zb)
        + ((pv[o + 4] * f + pv[o + 6] * u) + (pv[o + 8] * ds + pv[o + 10] * dk)),
        (pv[o + 1] * za + pv[o + 3] * zb)
        + ((pv[o + 5] * f + pv[o + 7] * u) + (pv[o + 9] * ds + pv[o + 11] * dk)),
    )


@njit(cache=True, inline="always", fastmath=_FM)
def _mode_row(pv, m, i, q, dq, f, u):
    """Next state ``i`` of structural mode ``m``."""
    o = MODE + 8 * m + 4 * i
    return (pv[o] * q + pv[o + 1] * dq) + (pv[o + 2] * f + pv[o + 3] * u)


@njit(cache=True, fastmath=_FM)
def closed_loop(
    pv: np.ndarray,
    x_init: np.ndarray,
    nlp: np.ndarray,
    r1: np.ndarray,
    ff1: np.ndarray,
    c_ff: np.ndarray,
    w: np.ndarray,
    noise: np.ndarray,
    pre: np.ndarray,
    post: np.ndarray,
    par: np.ndarray,
    use_par: bool,
    nl_kind: int,
    higs_p: np.ndarray,
    ar: np.ndarray,
    br: np.ndarray,
    cr: np.ndarray,
    dr: float,
    arho: np.ndarray,
    trig: np.ndarray,
    use_trig: bool,
    delay: int,
    e_max: float,
    u_max: float,
    r_out: np.ndarray,
    uff_out: np.ndarray,
    y_out: np.ndarray,
    e_out: np.ndarray,
    u_out: np.ndarray,
) -> tuple[int, int]:
    """Run the loop for ``y_out.size`` samples. Returns (status, samples run).

    The reference is ``r1`` repeated back to back; the feedforward is ``c_ff`` applied to the
    repeated ``ff1`` (its state carries over; no sections = pass-through); ``w`` (N), if not
    empty, is added at the plant input; ``noise`` (m) is added to the encoder (generated
    beforehand: inside the loop the generator's rare slow path, a call, costs 8 ns a sample in
    spills, measured). Written per sample: ``r``, ``u_ff``, the measured ``y``,
    ``e = r − y`` and the total plant input command ``u = u_fb + u_ff + w`` (N).

    ``pv`` and ``x_init`` are :class:`sim_backend.modal.KernelPlant`'s vector and state, ``nlp``
    :meth:`Stage.nonlinear_vector`. ``pre``/``post`` may have no sections (identity);
    ``use_par`` False drops the parallel branch. With the all-zero plant
    (``KernelPlant.zero``) ``y`` stays 0, so ``e = r`` and ``u`` is the controller's response to
    the error sequence ``r1`` (``runtime.run_controller``).
    """
    z0, z1, z2, z3, z4, z5, q1, dq1, q2, dq2, f = x_init
    z_pre = np.zeros((pre.shape[0], 2))
    z_post = np.zeros((post.shape[0], 2))
    z_par = np.zeros((par.shape[0], 2))
    z_trig = np.zeros((trig.shape[0], 2))
    z_ff = np.zeros((c_ff.shape[0], 2))
    use_w = w.size > 0
    n1 = r1.size
    j = 0
    u_nl = 0.0
    t_prev = 0.0
    m = ar.shape[0]
    xr = np.zeros(m)
    tmp = np.zeros(m)
    line = np.zeros(max(delay, 1))
    head = 0
    u_prev = 0.0
    u_cap = min(u_max, 1e300)
    fc, kc, kc3 = nlp[P_COULOMB], nlp[P_CABLE], nlp[P_CABLE3]
    inv_vstr = 1.0 / nlp[P_STRIBECK]
    k_pitch = 2.0 * np.pi / nlp[P_PITCH]
    ripple, cog = nlp[P_RIPPLE], nlp[P_COGGING]
    kt0, kslope = nlp[P_STACK_K], nlp[P_STACK_SLOPE]
    fmax, quant = nlp[P_FORCE_LIMIT], nlp[P_QUANT]
    inv_quant = 1.0 / quant if quant > 0.0 else 0.0
    o_x = XST_ROW
    for k in range(y_out.size):
        # relative coordinates of the state at the start of the sample: the encoder and the
        # plant forces (held over the sample) read them; the modal basis makes two of them sums
        xrel = z0 + z2 + z4
        vrel = z1 + z3 + z5
        ym = (xrel + (q1 + q2)) + noise[k]
        if quant > 0.0:
            ym = np.round(ym * inv_quant) * quant
        rk = r1[j]
        uff = sos_step(c_ff, z_ff, ff1[j])
        j += 1
        if j == n1:
            j = 0
        e = rk - ym
        # Controller written out here, not in a helper: numba keeps array arguments of inlined
        # helpers that write to them alive with per-sample reference counting (10x, measured).
        v = sos_step(pre, z_pre, e)
        if nl_kind == NL_HIGS:
            v = higs_step(u_nl, v, higs_p[0], higs_p[1])
            u_nl = v
        elif nl_kind == NL_RESET:
            t = sos_step(trig, z_trig, e) if use_trig else v
            if t * t_prev <= 0.0:
                for i in range(m):
                    acc = 0.0
                    for jj in range(m):
                        acc += arho[i, jj] * xr[jj]
                    tmp[i] = acc
                for i in range(m):
                    xr[i] = tmp[i]
            t_prev = t
            out = dr * v
            for i in range(m):
                out += cr[i] * xr[i]
            for i in range(m):
                acc = br[i] * v
                for jj in range(m):
                    acc += ar[i, jj] * xr[jj]
                tmp[i] = acc
            for i in range(m):
                xr[i] = tmp[i]
            v = out
        u = sos_step(post, z_post, v) + uff
        if use_par:
            u += sos_step(par, z_par, e)
        if use_w:
            u += w[k]
        r_out[k] = rk
        uff_out[k] = uff
        y_out[k] = ym
        e_out[k] = e
        u_out[k] = u
        if not (abs(e) <= e_max and abs(u) <= u_cap):
            # one test on the hot path; NaN fails every comparison, inf exceeds u_cap
            if not (np.isfinite(u) and np.isfinite(ym)):
                return STATUS_NON_FINITE, k + 1
            if abs(e) > e_max:
                return STATUS_ERROR_LIMIT, k + 1
            return STATUS_FORCE_LIMIT, k + 1
        if delay == 1:
            ua = u_prev
            u_prev = u
        elif delay == 0:
            ua = u
        else:
            ua = line[head]
            line[head] = u
            head += 1
            if head == delay:
                head = 0
        ua = min(max(ua, -fmax), fmax)
        # plant forces from the state at the start of the sample (held over the sample)
        xst = ((pv[o_x] * z0 + pv[o_x + 1] * z1) + (pv[o_x + 2] * z2 + pv[o_x + 3] * z3)) + (
            pv[o_x + 4] * z4 + pv[o_x + 5] * z5
        )
        s1, s2 = sin_and_sin2(k_pitch * xrel)
        ds = (-fc * tanh(vrel * inv_vstr) - xrel * (kc + kc3 * xrel * xrel)) + (
            ripple * f * s1 + cog * s2
        )
        dk = kt0 * (kslope * xrel) * (2.0 + kslope * xrel) * xst
        # exact ZOH update in the coordinates of sim_backend.modal
        z0, z1 = _modal_pair(pv, 0, z0, z1, f, ua, ds, dk)
        z2, z3 = _modal_pair(pv, 1, z2, z3, f, ua, ds, dk)
        z4, z5 = _modal_pair(pv, 2, z4, z5, f, ua, ds, dk)
        q1, dq1 = _mode_row(pv, 0, 0, q1, dq1, f, ua), _mode_row(pv, 0, 1, q1, dq1, f, ua)
        q2, dq2 = _mode_row(pv, 1, 0, q2, dq2, f, ua), _mode_row(pv, 1, 1, q2, dq2, f, ua)
        f = pv[CURRENT] * f + pv[CURRENT + 1] * ua
    return STATUS_OK, y_out.size


@njit(cache=True)
def sos_filter(sos: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``scipy.signal.sosfilt(sos, x)`` from zero state, compiled (open-loop feedforward)."""
    z = np.zeros((sos.shape[0], 2))
    out = np.empty(x.size)
    for k in range(x.size):
        out[k] = sos_step(sos, z, x[k])
    return out
