"""Parameters → lumped multibody model of the wire-bonder X axis, and its ground truth.

Continuous states (SI)::

    0 xs  stage position (m)          1 vs  stage velocity (m/s)
    2 xt  Y/Z stack position          3 vt  stack velocity
    4 xf  base frame position         5 vf  frame velocity
    6 q1, 7 dq1, 8 q2, 9 dq2          structural modes in encoder metres
    10 f  motor force (N), first-order current loop

Inputs: ``u`` force command (N, after saturation), ``d_s`` force on the stage from the frame
(N; reacts on the frame: friction, cable, ripple), ``d_k`` extra stack-spring force on the stack
(N; reacts on the stage: the position-dependent stack stiffness).
Output: encoder ``y = xs − xf + q1 + q2`` (m), stage relative to the frame that carries the scale.

The linear part is discretised exactly (ZOH) at the axis sample rate; the nonlinear forces are
evaluated once per sample from the state (see :mod:`sim_backend.kernels`). The command computed
at sample k is applied from sample k+1 (one sample computation delay).

The linearisation used as ground truth keeps viscous friction and the stack stiffness at the
given position, and drops Coulomb friction, the cable spring, force ripple and cogging (they are
disturbances that vanish at standstill at x = 0) and the saturation.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from typing import Any

import numpy as np
from scipy.linalg import expm

from sim_backend.controller import ControllerDescription
from sim_backend.lti import controller_ss
from sim_backend.modal import KernelPlant, kernel_plant
from sim_backend.population import spread_parameters

N_STATES = 11
XS, VS, XT, VT, XF, VF, F_STATE = 0, 1, 2, 3, 4, 5, 10


def nominal_parameters(stage: str = "wb_ref") -> dict[str, Any]:
    """The data file ``sim_backend/stages/<stage>.toml`` as a dict."""
    text = resources.files("sim_backend").joinpath("stages", f"{stage}.toml").read_text()
    return tomllib.loads(text)


def _omega(f_hz: float) -> float:
    return 2.0 * np.pi * f_hz


@dataclass(frozen=True)
class Stage:
    """One simulated axis: parameters plus the matrices derived from them."""

    machine_id: str
    params: dict[str, Any]

    # --- scalar facts -------------------------------------------------------------------------
    @property
    def fs(self) -> float:
        """Sample rate in Hz."""
        return float(self.params["axis"]["sample_rate_hz"])

    @property
    def force_limit_n(self) -> float:
        return float(self.params["axis"]["force_limit_n"])

    @property
    def stroke_m(self) -> tuple[float, float]:
        lo, hi = self.params["axis"]["stroke_m"]
        return float(lo), float(hi)

    @property
    def moving_mass_kg(self) -> float:
        """Stage plus stack: what the rigid-body feedforward accelerates (kg)."""
        return float(self.params["stage"]["mass_kg"] + self.params["stack"]["mass_kg"])

    @property
    def max_accel_m_s2(self) -> float:
        """Acceleration the force limit allows the moving mass, with 10 % left for feedback."""
        return 0.9 * self.force_limit_n / self.moving_mass_kg

    @property
    def stack_stiffness_n_per_m(self) -> float:
        """Stack spring at x = 0 from the coupled-mode frequency of the stage-stack pair."""
        ms, mt = self.params["stage"]["mass_kg"], self.params["stack"]["mass_kg"]
        return _omega(self.params["stack"]["frequency_hz"]) ** 2 / (1.0 / ms + 1.0 / mt)

    def stack_stiffness_delta(self, position_m: float) -> float:
        """Extra stack stiffness (N/m) at ``position_m``: the mode frequency moves linearly."""
        slope = self.params["stack"]["frequency_slope_per_m"]
        return self.stack_stiffness_n_per_m * ((1.0 + slope * position_m) ** 2 - 1.0)

    # --- continuous linear model --------------------------------------------------------------
    def continuous(self, position_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C) of the linear part; B has the columns u, d_s, d_k. Units rad/s, SI."""
        p = self.params
        ms, mt, mf = p["stage"]["mass_kg"], p["stack"]["mass_kg"], p["frame"]["mass_kg"]
        kt = self.stack_stiffness_n_per_m + self.stack_stiffness_delta(position_m)
        ct = 2.0 * p["stack"]["damping_ratio"] * np.sqrt(kt * ms * mt / (ms + mt))
        kf = mf * _omega(p["frame"]["isolator_frequency_hz"]) ** 2
        cf = 2.0 * p["frame"]["damping_ratio"] * np.sqrt(kf * mf)
        cv = p["friction"]["viscous_n_s_per_m"]
        wc = _omega(p["axis"]["current_loop_bandwidth_hz"])
        m_tot = ms + mt

        a = np.zeros((N_STATES, N_STATES))
        b = np.zeros((N_STATES, 3))
        a[XS, VS] = a[XT, VT] = a[XF, VF] = 1.0
        # stage: motor force, stack spring/damper, viscous guide friction to the frame
        a[VS, XS], a[VS, XT] = -kt / ms, kt / ms
        a[VS, VS], a[VS, VT], a[VS, VF] = -(ct + cv) / ms, ct / ms, cv / ms
        a[VS, F_STATE] = 1.0 / ms
        # stack
        a[VT, XS], a[VT, XT] = kt / mt, -kt / mt
        a[VT, VS], a[VT, VT] = ct / mt, -ct / mt
        # frame: motor reaction, isolators, guide friction reaction
        a[VF, XF], a[VF, VF] = -kf / mf, -(cf + cv) / mf
        a[VF, VS] = cv / mf
        a[VF, F_STATE] = -1.0 / mf
        # structural modes driven by the motor force, residue relative to the mass line
        for i, mode in enumerate(p["modes"]):
            q, dq = 6 + 2 * i, 7 + 2 * i
            w = _omega(mode["frequency_hz"])
            a[q, dq] = 1.0
            a[dq, q], a[dq, dq] = -(w**2), -2.0 * mode["damping_ratio"] * w
            a[dq, F_STATE] = mode["residue"] / m_tot
        # current loop
        a[F_STATE, F_STATE] = -wc
        b[F_STATE, 0] = wc
        b[VS, 1], b[VF, 1] = 1.0 / ms, -1.0 / mf
        b[VT, 2], b[VS, 2] = 1.0 / mt, -1.0 / ms
        c = np.zeros(N_STATES)
        c[XS], c[XF] = 1.0, -1.0
        c[6] = c[8] = 1.0
        return a, b, c

    def discrete(self, position_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ad, Bd, C): exact ZOH discretisation at ``fs``."""
        a, b, c = self.continuous(position_m)
        n, m = b.shape
        aug = np.zeros((n + m, n + m))
        aug[:n, :n], aug[:n, n:] = a, b
        phi = expm(aug / self.fs)
        return phi[:n, :n], phi[:n, n:], c

    @cached_property
    def zoh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ad, Bd, C) at x = 0, computed once per stage."""
        return self.discrete(0.0)

    # --- ground truth -------------------------------------------------------------------------
    def true_frf(self, f_hz: np.ndarray, position_m: float = 0.0) -> np.ndarray:
        """Exact discrete-time FRF from the command ``u_k`` (N) to the encoder ``y_k`` (m).

        Includes the one-sample computation delay and the ZOH, i.e. what an FRF measured from
        sampled ``u, y`` converges to. ``f_hz`` in Hz (below fs/2).
        """
        ad, bd, c = self.zoh if position_m == 0.0 else self.discrete(position_m)
        z = np.exp(2j * np.pi * np.asarray(f_hz, float) / self.fs)
        eye = np.eye(ad.shape[0])
        g = np.array([c @ np.linalg.solve(zi * eye - ad, bd[:, 0]) for zi in np.ravel(z)])
        delay = self.params["axis"]["delay_samples"]
        return (g * np.ravel(z) ** (-delay)).reshape(np.shape(z))

    def closed_loop_matrix(
        self, desc: ControllerDescription, position_m: float = 0.0
    ) -> np.ndarray:
        """State matrix of the linearised discrete closed loop with an LTI description."""
        ad, bd, c = self.zoh if position_m == 0.0 else self.discrete(position_m)
        ak, bk, ck, dk = controller_ss(desc)
        delay = int(self.params["axis"]["delay_samples"])
        n, nk = ad.shape[0], ak.shape[0]
        # states: plant x, controller xk, delay line of `delay` past commands
        size = n + nk + delay
        m = np.zeros((size, size))
        bu = bd[:, 0]
        # u_k = ck xk - dk c x  (e = -y with r = 0)
        u_row = np.zeros(size)
        u_row[:n] = -dk[0, 0] * c
        u_row[n : n + nk] = ck[0]
        m[:n, :n] = ad
        if delay == 0:
            m[:n] += np.outer(bu, u_row)
        else:
            m[:n, n + nk + delay - 1] = bu
        m[n : n + nk, :n] = -np.outer(bk[:, 0], c)
        m[n : n + nk, n : n + nk] = ak
        if delay > 0:
            m[n + nk] = u_row
            for i in range(1, delay):
                m[n + nk + i, n + nk + i - 1] = 1.0
        return m

    def closed_loop_poles(self, desc: ControllerDescription, position_m: float = 0.0) -> np.ndarray:
        """z-plane eigenvalues of the linearised loop with an LTI controller description."""
        return np.linalg.eigvals(self.closed_loop_matrix(desc, position_m))

    def is_closed_loop_stable(self, desc: ControllerDescription, position_m: float = 0.0) -> bool:
        return bool(np.max(np.abs(self.closed_loop_poles(desc, position_m))) < 1.0)

    # --- what the sample loop needs -----------------------------------------------------------
    @cached_property
    def kernel_plant(self) -> KernelPlant:
        """The ZOH model at x = 0 in the sample loop's coordinates (:mod:`sim_backend.modal`)."""
        return kernel_plant(*self.zoh)

    def nonlinear_vector(self) -> np.ndarray:
        """Packed nonlinear-force parameters for the compiled loop (indices: kernels.P_COULOMB ...);
        a fresh copy the caller may change."""
        return self._nonlinear_vector.copy()

    @cached_property
    def _nonlinear_vector(self) -> np.ndarray:
        p = self.params
        return np.array(
            [
                p["friction"]["coulomb_n"],
                p["friction"]["stribeck_velocity_m_s"],
                p["cable"]["stiffness_n_per_m"],
                p["cable"]["cubic_n_per_m3"],
                p["ripple"]["pitch_m"],
                p["ripple"]["force_ripple_fraction"],
                p["ripple"]["cogging_n"],
                self.stack_stiffness_n_per_m,
                p["stack"]["frequency_slope_per_m"],
                self.force_limit_n,
                p["axis"]["encoder_resolution_m"],
                p["axis"]["noise_rms_m"],
            ]
        )


def load_stage(machine_id: str = "wb-ref", stage: str = "wb_ref") -> Stage:
    """The simulated axis of ``machine_id`` (``wb-ref`` nominal, ``wb-001`` … spread)."""
    return Stage(machine_id, spread_parameters(nominal_parameters(stage), machine_id))
