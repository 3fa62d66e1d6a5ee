"""The loop's inlined sin and tanh against numpy."""

import numpy as np
from numba import njit

from sim_backend.inline_math import TANH_SATURATION, sin_and_sin2, tanh


@njit
def _sin2_all(x):
    s, s2 = np.empty_like(x), np.empty_like(x)
    for i in range(x.size):
        s[i], s2[i] = sin_and_sin2(x[i])
    return s, s2


@njit
def _tanh_all(x):
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = tanh(x[i])
    return out


def test_sin_and_sin2_match_numpy_over_the_stroke():
    theta = np.linspace(-30.0, 30.0, 600_001)  # ±0.1 m at a 24 mm pitch is ±26 rad
    s, s2 = _sin2_all(theta)
    np.testing.assert_allclose(s, np.sin(theta), rtol=0, atol=4e-15)
    np.testing.assert_allclose(s2, np.sin(2 * theta), rtol=0, atol=8e-15)
    s, s2 = _sin2_all(np.array([np.nan, np.inf]))
    assert np.all(np.isnan(s)) and np.all(np.isnan(s2))


def test_tanh_matches_numpy_including_saturation_and_specials():
    x = np.concatenate(
        [
            np.linspace(-40.0, 40.0, 400_001),
            np.geomspace(1e-300, 40.0, 20_000),
            -np.geomspace(1e-300, 40.0, 20_000),
            [TANH_SATURATION, np.nextafter(TANH_SATURATION, 0.0), 0.0, -0.0],
        ]
    )
    got = _tanh_all(x)
    want = np.tanh(x)
    assert np.max(np.abs(got - want) / np.maximum(np.abs(want), 1e-300)) < 1e-15
    assert np.array_equal(np.signbit(got), np.signbit(want))
    special = _tanh_all(np.array([np.inf, -np.inf, np.nan]))
    assert special[0] == 1.0 and special[1] == -1.0 and np.isnan(special[2])
