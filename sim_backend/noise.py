"""Gaussian encoder noise, generated compiled and seeded per experiment.

numpy's ``Generator.normal`` costs ~15 ns per sample here, a third of the simulated stage's
whole per-sample budget (measured, README performance section); numba's ``np.random`` inside a
compiled function is slower still (~50 ns, Box-Muller with ``log``). This is the ziggurat method
(Marsaglia & Tsang 2000, 256 layers, in Doornik's 2005 formulation) on xoshiro256** seeded by
splitmix64: one 64-bit draw, a table look-up and a multiply for ~99 % of the samples.
``tests/test_noise.py`` checks the distribution against scipy's normal (KS test, moments,
tails) and the determinism per seed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import int64, njit, uint64

_LAYERS = 256
_R = 3.6541528853610088  # start of the tail for 256 layers
_V = 0.00492867323399  # area of each layer


def _tables() -> tuple[np.ndarray, np.ndarray]:
    """Layer edges ``x[0..256]`` (``x[0]`` the base strip's width, ``x[256] = 0``) and
    ``x[i+1] / x[i]``, the fraction of layer ``i`` accepted without a density evaluation."""
    x = np.zeros(_LAYERS + 1)
    f = math.exp(-0.5 * _R * _R)
    x[0], x[1] = _V / f, _R
    for i in range(2, _LAYERS):
        x[i] = math.sqrt(-2.0 * math.log(_V / x[i - 1] + math.exp(-0.5 * x[i - 1] ** 2)))
    ratio = x[1:] / x[:-1]
    return x, ratio


ZIG_X, ZIG_RATIO = _tables()
_M1 = uint64(0x9E3779B97F4A7C15)
_M2 = uint64(0xBF58476D1CE4E5B9)
_M3 = uint64(0x94D049BB133111EB)
_MASK = uint64(_LAYERS - 1)
_TO_UNIT = 2.0**-53
# 53 random bits → [-1, 1); through int64, as unsigned-to-float conversion is slow on x86
_TO_SIGNED = 2.0**-52


@njit(cache=True, inline="always")
def _rotl(x: np.uint64, k: int) -> np.uint64:
    return (x << uint64(k)) | (x >> uint64(64 - k))


@njit(cache=True, inline="always")
def _next(s0, s1, s2, s3):
    """xoshiro256** step: (output, new state); the state stays in registers."""
    out = _rotl(s1 * uint64(5), 7) * uint64(9)
    t = s1 << uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = _rotl(s3, 45)
    return out, s0, s1, s2, s3


@njit(cache=True, inline="always")
def _unit(bits: np.uint64) -> float:
    """Uniform on (0, 1] from the top 53 bits."""
    return (float(int64(bits >> uint64(11))) + 1.0) * _TO_UNIT


@njit(cache=True)
def _seed_state(seed: np.uint64) -> np.ndarray:
    """splitmix64 expansion of a 64-bit seed into the xoshiro state (never all zero)."""
    s = np.empty(4, dtype=np.uint64)
    z = seed
    for i in range(4):
        z = z + _M1
        w = z
        w = (w ^ (w >> uint64(30))) * _M2
        w = (w ^ (w >> uint64(27))) * _M3
        s[i] = w ^ (w >> uint64(31))
    return s


@njit(cache=True, inline="always")
def _standard_normal(s0, s1, s2, s3):
    """One N(0, 1) sample and the new generator state: one draw, a table look-up and a multiply
    for ~99 % of the samples. The tables are module globals, which numba freezes into the code
    (array arguments of an inlined function are reference-counted per call: 8x slower,
    measured)."""
    bits, s0, s1, s2, s3 = _next(s0, s1, s2, s3)
    i = int(bits & _MASK)
    u = float(int64(bits >> uint64(11))) * _TO_SIGNED - 1.0
    if abs(u) < ZIG_RATIO[i]:
        return u * ZIG_X[i], s0, s1, s2, s3
    return _outside_core(i, u, s0, s1, s2, s3)


@njit(cache=True)
def _outside_core(i, u, s0, s1, s2, s3):
    """The tail (layer 0) or the wedge test, redrawing until a sample is accepted."""
    xs, ratio = ZIG_X, ZIG_RATIO
    while True:
        if i == 0:
            # the tail beyond _R (Marsaglia 1964)
            while True:
                b1, s0, s1, s2, s3 = _next(s0, s1, s2, s3)
                b2, s0, s1, s2, s3 = _next(s0, s1, s2, s3)
                t = -math.log(_unit(b1)) / _R
                if -2.0 * math.log(_unit(b2)) >= t * t:
                    break
            return (_R + t if u > 0.0 else -_R - t), s0, s1, s2, s3
        x = u * xs[i]
        f0 = math.exp(-0.5 * (xs[i] * xs[i] - x * x))
        f1 = math.exp(-0.5 * (xs[i + 1] * xs[i + 1] - x * x))
        b1, s0, s1, s2, s3 = _next(s0, s1, s2, s3)
        if f1 + _unit(b1) * (f0 - f1) < 1.0:
            return x, s0, s1, s2, s3
        bits, s0, s1, s2, s3 = _next(s0, s1, s2, s3)
        i = int(bits & _MASK)
        u = float(int64(bits >> uint64(11))) * _TO_SIGNED - 1.0
        if abs(u) < ratio[i]:
            return u * xs[i], s0, s1, s2, s3


@njit(cache=True)
def _fill(s: np.ndarray, out: np.ndarray, sigma: float) -> None:
    s0, s1, s2, s3 = s[0], s[1], s[2], s[3]
    for k in range(out.size):
        x, s0, s1, s2, s3 = _standard_normal(s0, s1, s2, s3)
        out[k] = sigma * x


def seed_state(seed: int) -> np.ndarray:
    """The generator state (4,) uint64 for ``seed`` (any int; taken modulo 2^64)."""
    return _seed_state(np.uint64(int(seed) % 2**64))


def gaussian_noise(seed: int, n: int, sigma: float) -> np.ndarray:
    """``n`` independent samples of N(0, sigma^2) (units of ``sigma``), the same for the same
    ``seed`` (any int; taken modulo 2^64)."""
    if n < 0:
        raise ValueError(f"n: must be >= 0, got {n}")
    out = np.empty(int(n))
    _fill(seed_state(seed), out, float(sigma))
    return out
