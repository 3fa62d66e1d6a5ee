"""A controller family added the way a user adds one: this module plus one ``register`` line.

The textbook discrete PID without a low-pass: ``C(z) = kp + ki Ts / (1 - z^-1) + kd (1 - z^-1) /
Ts`` (backward-difference derivative, forward-Euler integrator), ``theta = [kp, ki, kd]`` in N/m,
N/(m s), N s/m. One second-order section, ``[kp + ki Ts + kd/Ts, -kp - 2 kd/Ts, kd/Ts] / [1, -1,
0]``; the integrator is the pole at ``z = 1``. Tuned by ESC against FBA under the LTI
certificate, like the built-in ``pid`` family.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from optimizer.families.base import ControllerFamily
from optimizer.settling_tuner import estimate_search_box
from optimizer.tuning.baselines import FbaMethod
from optimizer.tuning.esc import EscMethod
from optimizer.tuning.method import ControllerSpecBase, FamilyTuning, TuningContext, TuningSetup

NAMES = ("kp", "ki", "kd")
WIDE_LOWER = np.array([1e4, 1e5, 100.0])
WIDE_UPPER = np.array([1e7, 1e9, 4000.0])


class DiscretePidFamily(ControllerFamily):
    """``[kp (N/m), ki (N/(m s)), kd (N s/m)]``, all log-scaled; see the module docstring."""

    names = NAMES
    integrators = 1

    def __init__(self, fs: float, lower: np.ndarray, upper: np.ndarray) -> None:
        super().__init__(fs)
        self._set_box(WIDE_LOWER, WIDE_UPPER, lower, upper)

    def sections(self, theta: np.ndarray) -> np.ndarray:
        ts = 1.0 / self.fs
        kp, ki, kd = theta[:, 0], theta[:, 1], theta[:, 2]
        one, zero = np.ones_like(kp), np.zeros_like(kp)
        sos = np.stack(
            [kp + ki * ts + kd / ts, -kp - 2 * kd / ts, kd / ts, one, -one, zero], axis=-1
        )
        return sos[:, None, :]


class DiscretePidSpec(ControllerSpecBase):
    """``family = "discrete-pid"``: :class:`DiscretePidFamily`; ``lower``/``upper`` its box."""

    family: Literal["discrete-pid"] = "discrete-pid"

    @property
    def n_parameters(self) -> int:
        return 3


class DiscretePidTuning(FamilyTuning):
    family = "discrete-pid"
    spec_model = DiscretePidSpec
    baseline_names = ("fba",)
    default_baselines = ("fba",)

    def setup(self, ctx: TuningContext) -> TuningSetup:
        cert = ctx.lti_certificate()
        box = self.spec.box()
        if box is None:
            box = estimate_search_box(
                lambda a, b: DiscretePidFamily(ctx.fs, a, b), WIDE_LOWER, WIDE_UPPER, ctx.plant,
                ctx.spec, n_samples=4096, seed=ctx.seed,
            )  # fmt: skip
        family = DiscretePidFamily(ctx.fs, *box)
        return TuningSetup(
            family, cert, EscMethod(family, cert), {"fba": (FbaMethod(family, "FBA", "fba"),)}
        )
