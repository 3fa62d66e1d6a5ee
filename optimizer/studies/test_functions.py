"""Standard global-optimisation test functions with known minima.

Used to check the modified DIRECT optimiser (``optimizer/direct.py``) against
``scipy.optimize.direct``. Definitions and constants follow Dixon & Szegö (1978) and the
Simon Fraser University "Virtual Library of Simulation Experiments". All quantities are
dimensionless.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "TestFunction",
    "branin",
    "goldstein_price",
    "hartmann3",
    "hartmann6",
    "shekel5",
    "STANDARD_FUNCTIONS",
]


@dataclass(frozen=True)
class TestFunction:
    """A box-bounded test problem.

    ``func`` maps a point ``x`` of shape ``(d,)`` to a float; ``f_min`` is the known global
    minimum value and ``x_min`` one known global minimiser.
    """

    name: str
    func: Callable[[np.ndarray], float]
    lower: np.ndarray
    upper: np.ndarray
    f_min: float
    x_min: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.lower.size)


def branin(x: np.ndarray) -> float:
    """Branin-Hoo on [-5, 10] x [0, 15]; three global minima with value 5/(4 pi)."""
    x1, x2 = float(x[0]), float(x[1])
    b = 5.1 / (4.0 * np.pi**2)
    c = 5.0 / np.pi
    t = 1.0 / (8.0 * np.pi)
    return (x2 - b * x1**2 + c * x1 - 6.0) ** 2 + 10.0 * (1.0 - t) * np.cos(x1) + 10.0


def goldstein_price(x: np.ndarray) -> float:
    """Goldstein-Price on [-2, 2]^2; global minimum 3 at (0, -1)."""
    x1, x2 = float(x[0]), float(x[1])
    a = 1.0 + (x1 + x2 + 1.0) ** 2 * (
        19.0 - 14.0 * x1 + 3.0 * x1**2 - 14.0 * x2 + 6.0 * x1 * x2 + 3.0 * x2**2
    )
    b = 30.0 + (2.0 * x1 - 3.0 * x2) ** 2 * (
        18.0 - 32.0 * x1 + 12.0 * x1**2 + 48.0 * x2 - 36.0 * x1 * x2 + 27.0 * x2**2
    )
    return a * b


_H_ALPHA = np.array([1.0, 1.2, 3.0, 3.2])
_H3_A = np.array([[3.0, 10.0, 30.0], [0.1, 10.0, 35.0], [3.0, 10.0, 30.0], [0.1, 10.0, 35.0]])
_H3_P = 1e-4 * np.array(
    [
        [3689.0, 1170.0, 2673.0],
        [4699.0, 4387.0, 7470.0],
        [1091.0, 8732.0, 5547.0],
        [381.0, 5743.0, 8828.0],
    ]
)
_H6_A = np.array(
    [
        [10.0, 3.0, 17.0, 3.5, 1.7, 8.0],
        [0.05, 10.0, 17.0, 0.1, 8.0, 14.0],
        [3.0, 3.5, 1.7, 10.0, 17.0, 8.0],
        [17.0, 8.0, 0.05, 10.0, 0.1, 14.0],
    ]
)
_H6_P = 1e-4 * np.array(
    [
        [1312.0, 1696.0, 5569.0, 124.0, 8283.0, 5886.0],
        [2329.0, 4135.0, 8307.0, 3736.0, 1004.0, 9991.0],
        [2348.0, 1451.0, 3522.0, 2883.0, 3047.0, 6650.0],
        [4047.0, 8828.0, 8732.0, 5743.0, 1091.0, 381.0],
    ]
)


def _hartmann(x: np.ndarray, a: np.ndarray, p: np.ndarray) -> float:
    inner = np.sum(a * (np.asarray(x, dtype=float) - p) ** 2, axis=1)
    return float(-np.sum(_H_ALPHA * np.exp(-inner)))


def hartmann3(x: np.ndarray) -> float:
    """Hartmann 3 on [0, 1]^3; global minimum about -3.86278."""
    return _hartmann(x, _H3_A, _H3_P)


def hartmann6(x: np.ndarray) -> float:
    """Hartmann 6 on [0, 1]^6; global minimum about -3.32237."""
    return _hartmann(x, _H6_A, _H6_P)


_SHEKEL_BETA = 0.1 * np.array([1.0, 2.0, 2.0, 4.0, 4.0])
_SHEKEL_C = np.array(
    [
        [4.0, 4.0, 4.0, 4.0],
        [1.0, 1.0, 1.0, 1.0],
        [8.0, 8.0, 8.0, 8.0],
        [6.0, 6.0, 6.0, 6.0],
        [3.0, 7.0, 3.0, 7.0],
    ]
)


def shekel5(x: np.ndarray) -> float:
    """Shekel with m = 5 on [0, 10]^4; global minimum about -10.1532 near (4, 4, 4, 4)."""
    d2 = np.sum((np.asarray(x, dtype=float) - _SHEKEL_C) ** 2, axis=1)
    return float(-np.sum(1.0 / (d2 + _SHEKEL_BETA)))


STANDARD_FUNCTIONS: tuple[TestFunction, ...] = (
    TestFunction(
        "branin",
        branin,
        np.array([-5.0, 0.0]),
        np.array([10.0, 15.0]),
        5.0 / (4.0 * np.pi),
        np.array([np.pi, 2.275]),
    ),
    TestFunction(
        "goldstein_price",
        goldstein_price,
        np.array([-2.0, -2.0]),
        np.array([2.0, 2.0]),
        3.0,
        np.array([0.0, -1.0]),
    ),
    TestFunction(
        "hartmann3",
        hartmann3,
        np.zeros(3),
        np.ones(3),
        # The often quoted -3.86278214782076 belongs to slightly different constants; this is
        # the minimum of the function as defined here (Nelder-Mead polish, 1e-13 tolerance).
        -3.862779787332663,
        np.array([0.11458888, 0.5556489, 0.85254698]),
    ),
    TestFunction(
        "hartmann6",
        hartmann6,
        np.zeros(6),
        np.ones(6),
        -3.32236801141551,
        np.array([0.20169, 0.150011, 0.476874, 0.275332, 0.311652, 0.6573]),
    ),
    TestFunction(
        "shekel5",
        shekel5,
        np.zeros(4),
        np.full(4, 10.0),
        -10.1531996790582,
        np.array([4.00003715, 4.00013327, 4.00003715, 4.00013327]),
    ),
)
