"""Trace metrics against traces whose answers are known in closed form."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal as sps

from optimizer import metrics as m

FS = 10_000.0
H = 1.0 / FS
EB = 1e-6


def _move_trace(window: np.ndarray, motion: int = 50, junk: float = 5e-4) -> np.ndarray:
    """A big error during the motion (must be ignored) followed by ``window``."""
    return np.concatenate([np.full(motion, junk), window])


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("tau_c", [3e-4, 1.7e-3])
def test_exponential_decay_settles_at_T_ln_A_over_eb(sign: float, tau_c: float) -> None:
    a = 20e-6
    t = np.arange(400) * H
    e = _move_trace(sign * a * np.exp(-t / tau_c))
    t_s = m.settling_time(e, FS, 50, e.size, EB)
    exact = tau_c * np.log(a / EB)
    # |e| is convex, so the chord crosses late by at most h^2 e^{h/T} / (8 T).
    assert 0.0 <= t_s - exact <= H**2 * np.exp(H / tau_c) / (8 * tau_c) + 1e-15


def test_piecewise_linear_crossing_is_exact_including_sign_change() -> None:
    # Knots on samples: the sampled trace is the continuous signal, so linear interpolation
    # must reproduce its last bound crossing; the last outside segment changes sign.
    knots = np.array([8.0, -6.0, 4.0, -2.5, 3.0, -0.5, 0.3, -0.2, 0.0, 0.1]) * EB
    e = _move_trace(np.concatenate([knots, np.zeros(20)]))
    t_s = m.settling_time(e, FS, 50, e.size, EB)
    # Independent answer: dense evaluation of the continuous signal.
    td = np.linspace(0.0, knots.size - 1, 200_001)
    ed = np.interp(td, np.arange(knots.size), knots)
    last_out = td[np.abs(ed) > EB][-1]
    assert t_s == pytest.approx(last_out * H, abs=1e-4 * H)
    # Segment 4 -> 5 goes from +3 e_b to -0.5 e_b: crossing +e_b at 4 + 2/3.5 samples.
    assert t_s == pytest.approx((4 + 2 / 3.5) * H, rel=1e-12)


def test_never_leaving_bound_is_zero_and_bound_itself_is_inside() -> None:
    w = EB * np.cos(np.arange(200) * 0.3)  # touches +-e_b exactly at sample 0
    e = _move_trace(w)
    assert m.settling_time(e, FS, 50, e.size, EB) == 0.0
    assert m.settled(e, 50, e.size, EB)


def test_never_settling_returns_window_length_and_is_flagged() -> None:
    w = 3 * EB * np.ones(120)
    e = _move_trace(w)
    assert m.settling_time(e, FS, 50, e.size, EB) == pytest.approx(120 * H)
    assert not m.settled(e, 50, e.size, EB)
    seg = np.array([[0, 50, e.size]])
    assert m.unsettled_moves(e, seg, EB).tolist() == [0]
    assert np.isnan(m.rms_after_settling(e, FS, seg, EB)[0])
    # a validation's verdict: the window's length, but only as a lower bound
    assert m.censored_worst_settling_time(e, FS, seg, EB) == (pytest.approx(120 * H), True)
    decayed = _move_trace(3 * EB * np.exp(-np.arange(120) / 10.0))
    ts, censored = m.censored_worst_settling_time(decayed, FS, seg, EB)
    assert not censored and ts == pytest.approx(10 * H * np.log(3), abs=H)


def test_settling_time_vs_bound_matches_per_bound_and_closed_form() -> None:
    a, tau_c = 30e-6, 8e-4
    t = np.arange(600) * H
    rng = np.random.default_rng(1)
    w = a * np.exp(-t / tau_c) * np.cos(2 * np.pi * 900 * t) + 0.05e-6 * rng.standard_normal(600)
    e = _move_trace(w)
    bounds = np.linspace(0.2e-6, 40e-6, 97)
    vec = m.settling_time_vs_bound(e, FS, 50, e.size, bounds)
    loop = np.array([m.settling_time(e, FS, 50, e.size, b) for b in bounds])
    np.testing.assert_array_equal(vec, loop)
    assert np.all(np.diff(vec) <= 0.0)  # a looser bound never settles later
    assert vec[-1] == 0.0  # 40 um is above the peak
    # Pure exponential: every bound at once follows T ln(A / b).
    e2 = _move_trace(a * np.exp(-t / tau_c))
    b2 = np.geomspace(0.1e-6, 20e-6, 11)
    got = m.settling_time_vs_bound(e2, FS, 50, e2.size, b2)
    np.testing.assert_allclose(got, tau_c * np.log(a / b2), atol=H**2 / tau_c)


def test_worst_case_over_moves_and_repetitions() -> None:
    t = np.arange(300) * H
    blocks, segs, k = [], [], 0
    for amp in (5e-6, 40e-6, 12e-6, 40e-6 * 0.9):  # two moves x two repetitions
        blk = _move_trace(amp * np.exp(-t / 5e-4))
        blocks.append(blk)
        segs.append((k, k + 50, k + blk.size))
        k += blk.size
    e, seg = np.concatenate(blocks), np.array(segs)
    ts = m.settling_times(e, FS, seg, EB)
    chord = H**2 * np.exp(H / 5e-4) / (8 * 5e-4)  # interpolation bound, see exponential test
    assert ts == pytest.approx(5e-4 * np.log(np.array([5, 40, 12, 36])), abs=chord)
    assert m.worst_settling_time(e, FS, seg, EB) == ts[1]
    wc = m.worst_settling_time_vs_bound(e, FS, seg, np.array([EB, 2 * EB]))
    assert wc[0] == ts[1] and wc[1] < wc[0]


def test_peak_after_decaying_cosine_at_peaks() -> None:
    # Period 20 samples: |cos| = 1 on every 10th sample, and |e| <= envelope elsewhere, so
    # J(tau) at tau = 10 k is exactly the envelope there.
    tau_c = 2e-3
    n = np.arange(400)
    amps = (10e-6, 25e-6)
    blocks = [_move_trace(a * np.exp(-n * H / tau_c) * np.cos(2 * np.pi * n / 20)) for a in amps]
    e = np.concatenate(blocks)
    seg = np.array([[0, 50, 450], [450, 500, 900]])
    taus = np.arange(0, 400, 10)
    j = m.peak_after(e, seg, taus)
    np.testing.assert_allclose(j, max(amps) * np.exp(-taus * H / tau_c), rtol=1e-12)
    per = m.peak_after_per_move(e, seg, taus)
    np.testing.assert_allclose(per[0], amps[0] * np.exp(-taus * H / tau_c), rtol=1e-12)
    # Against brute force on arbitrary (non-integer, out-of-window) taus.
    t_odd = np.array([0.0, 0.5, 3.2, 37.0, 399.0, 399.5, 1e4])
    brute = []
    for tau in t_odd:
        k0 = int(np.ceil(tau))
        vals = [np.abs(e[s[1] + k0 : s[2]]).max() for s in seg if s[1] + k0 < s[2]]
        brute.append(max(vals) if vals else 0.0)
    np.testing.assert_array_equal(m.peak_after(e, seg, t_odd), brute)


def test_iae_constant_error_and_constraint() -> None:
    w1 = np.concatenate([np.full(30, 2e-6), np.full(70, 0.5e-6)])
    e = np.concatenate([_move_trace(w1), _move_trace(-w1)])
    seg = np.array([[0, 50, 150], [150, 200, 300]])
    taus = np.array([0, 10, 30, 60, 100, 500])
    v, ok = m.iae_cost(e, FS, seg, taus, EB)
    per_move = np.array([0, 10 * 2e-6, 30 * 2e-6, 30 * 2e-6 + 30 * 0.5e-6, 30 * 2e-6 + 35e-6])
    per_move = np.append(per_move, per_move[-1]) / FS
    np.testing.assert_allclose(v, 2 * per_move, rtol=1e-12)
    assert ok.tolist() == [False, False, True, True, True, True]


def test_rms_after_settling_whole_periods() -> None:
    # Outside until sample 9, then a sine of 0.5 e_b over whole periods: RMS = 0.5 e_b / sqrt 2.
    w = np.concatenate([np.full(10, 5 * EB), 0.5 * EB * np.sin(2 * np.pi * np.arange(200) / 25)])
    e = _move_trace(w)
    seg = np.array([[0, 50, e.size]])
    assert m.settling_times(e, FS, seg, EB)[0] == pytest.approx((9 + 4 / 5) * H)
    assert m.rms_after_settling(e, FS, seg, EB)[0] == pytest.approx(0.5 * EB / np.sqrt(2))


@pytest.mark.parametrize(
    ("method", "kw"),
    [("periodogram", {"nfft": 3 * 1000}), ("periodogram", {}), ("welch", {"nperseg": 256})],
)
def test_psd_of_sinusoid_parseval_and_peak(method: str, kw: dict) -> None:
    f0, amp = 25.0 * 13, 0.7e-6  # 325 Hz
    t = np.arange(1200) * H
    rng = np.random.default_rng(3)
    e = amp * np.sin(2 * np.pi * f0 * t + 0.3) + 0.02e-6 * rng.standard_normal(t.size)
    f, p = m.window_psd(e, FS, 200, 1200, method=method, **kw)
    assert f[-1] == pytest.approx(FS / 2)  # one-sided
    cum = m.cumulative_psd(f, p)
    x = e[200:1200]
    assert cum[-1] == pytest.approx(np.var(x), rel=0.01)
    assert abs(f[np.argmax(p)] - f0) <= 2 * (f[1] - f[0])
    assert np.all(np.diff(cum) >= 0)


def test_psd_matches_scipy_directly() -> None:
    rng = np.random.default_rng(5)
    e = rng.standard_normal(2000) * 1e-7
    f, p = m.window_psd(e, FS, 500, 1500, method="welch", nperseg=128)
    f2, p2 = sps.welch(e[500:1500], fs=FS, nperseg=128)
    np.testing.assert_allclose(f, f2)
    np.testing.assert_allclose(p, p2)


def test_bad_input_names_the_field() -> None:
    e = np.zeros(100)
    with pytest.raises(m.MetricsError, match="segments"):
        m.settling_times(e, FS, np.array([[0, 60, 50]]), EB)
    with pytest.raises(m.MetricsError, match="e_b"):
        m.settling_time(e, FS, 10, 100, -1.0)
    with pytest.raises(m.MetricsError, match="fs"):
        m.settling_time(e, 0.0, 10, 100, EB)
    with pytest.raises(m.MetricsError, match="end_index"):
        m.settling_time(e, FS, 10, 101, EB)
    with pytest.raises(m.MetricsError, match="tau_samples"):
        m.peak_after(e, np.array([[0, 10, 100]]), np.array([-1.0]))
    e[5] = np.nan
    with pytest.raises(m.MetricsError, match="^e:"):
        m.settling_time(e, FS, 10, 100, EB)
    with pytest.raises(m.MetricsError, match="method"):
        m.window_psd(np.zeros(100), FS, 0, 100, method="fft")
