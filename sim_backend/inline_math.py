"""sin and tanh for the compiled sample loop, inlined: tables plus short series.

A call into libm from the loop (``np.sin``, ``np.tanh``) forces every live floating-point value
to the stack and back (all vector registers are caller-saved): the plant's three nonlinear
forces cost ~50 ns of a ~100 ns sample that way (measured). These are a table of sin/cos with
the angle-addition formulas, and tanh from a table with its addition formula, accurate to a
few 1e-16 (``tests/test_inline_math.py`` against numpy), written as ``inline="always"``
functions so nothing leaves the registers.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: |x| above which tanh(x) rounds to ±1 in double precision
TANH_SATURATION = 19.1


#: nodes per turn of the sin/cos table: the remainder is at most pi/256 rad, where a 5th/6th
#: order series is exact to rounding
SINCOS_NODES = 256
#: ``[sin, cos]`` at ``2 pi i / SINCOS_NODES``
SINCOS_TABLE = np.column_stack(
    [np.sin(2.0 * np.pi * np.arange(SINCOS_NODES) / SINCOS_NODES),
     np.cos(2.0 * np.pi * np.arange(SINCOS_NODES) / SINCOS_NODES)]
)  # fmt: skip
_NODE_STEP = 2.0 * math.pi / SINCOS_NODES
_NODES_PER_RAD = SINCOS_NODES / (2.0 * math.pi)


@njit(cache=True, inline="always")
def sin_and_sin2(theta: float) -> tuple[float, float]:
    """``(sin theta, sin 2 theta)``: the nearest table node plus the angle-addition formulas
    with a short series for the remainder (|theta| below ~1e9 rad; NaN gives NaN). The table
    is a module global, which numba freezes into the code (no per-call reference counting)."""
    table = SINCOS_TABLE
    node = np.round(theta * _NODES_PER_RAD)
    d = theta - node * _NODE_STEP
    i = int(node) & (SINCOS_NODES - 1) if np.isfinite(node) else 0
    d2 = d * d
    sd = d * (1.0 - d2 * ((1.0 / 6.0) - d2 * (1.0 / 120.0)))
    cd = 1.0 - d2 * (0.5 - d2 * ((1.0 / 24.0) - d2 * (1.0 / 720.0)))
    si, ci = table[i, 0], table[i, 1]
    s = si * cd + ci * sd
    c = ci * cd - si * sd
    return s, 2.0 * s * c


#: tanh at ``i / TANH_NODES_PER_UNIT`` up to saturation; the remainder is at most 1/64
TANH_NODES_PER_UNIT = 32
TANH_TABLE = np.tanh(
    np.arange(int(TANH_SATURATION * TANH_NODES_PER_UNIT) + 2) / TANH_NODES_PER_UNIT
)


@njit(cache=True, inline="always")
def tanh(x: float) -> float:
    """tanh x from the nearest node ``a`` of :data:`TANH_TABLE` and the addition
    formula ``(tanh a + tanh d) / (1 + tanh a tanh d)`` with a series for ``|d| <= 1/64``.
    Saturated arguments (all of a move, in the friction law) skip the evaluation."""
    table = TANH_TABLE
    a = abs(x)
    if a > TANH_SATURATION:
        return math.copysign(1.0, x)
    if not a <= TANH_SATURATION:
        return x  # NaN: never index the table with it
    node = np.round(a * TANH_NODES_PER_UNIT)
    d = a - node * (1.0 / TANH_NODES_PER_UNIT)
    d2 = d * d
    td = d * (1.0 - d2 * ((1.0 / 3.0) - d2 * ((2.0 / 15.0) - d2 * (17.0 / 315.0))))
    ta = table[int(node)]
    return math.copysign((ta + td) / (1.0 + ta * td), x)
