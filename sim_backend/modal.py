"""The discrete plant in the coordinates the compiled loop runs fastest in.

The sample loop is bound by the number of coefficients it reads per sample (two loads per
cycle; measured). The ZOH-discretised stage/stack/frame block of
:class:`sim_backend.stage_model.Stage` is a dense 6 x 6 matrix; in real modal coordinates it
is three 2 x 2 blocks (the rigid-body pair, the stack mode, the frame mode). Within each
block's invariant plane the basis is chosen so that the block's two states *are* its shares of
``x_rel = x_s − x_f`` and ``v_rel = v_s − v_f``: the encoder and the friction law then read
``x_rel = z0 + z2 + z4`` and ``v_rel = z1 + z3 + z5`` without a coefficient. It is the same
linear system to rounding (``tests/test_modal.py`` checks it against the physical matrices);
the structural modes (already 2 x 2 blocks) and the current loop stay as they are.

Kernel state: ``z0..z5`` modal mechanics, then the physical ``q1, dq1, q2, dq2, f`` (states
6..10 of the stage model). Mechanics inputs: ``f`` (N), the applied command ``u`` (N),
``d_s``, ``d_k`` (N). All coefficients travel in one flat vector (:data:`PLANT_SIZE` floats,
offsets below) so the loop holds one base pointer instead of six arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MECH = slice(0, 6)

#: block ``b`` of the mechanics at ``12 b``: ``A00 A10 A01 A11`` then the input columns
#: ``f, u, d_s, d_k`` as (row 0, row 1) pairs
MECH_BLOCK = 12
#: the 6 coefficients of ``x_s − x_t`` (the stack spring's extension, m) on ``z0..z5``
XST_ROW = 36
#: structural mode ``m``, row ``i`` at ``MODE + 8 m + 4 i``: ``A_i0 A_i1 B_f B_u``
MODE = 42
#: current loop ``f' = c0 f + c1 u``
CURRENT = 58
PLANT_SIZE = 60

#: the encoder ``y = x_s − x_f + q1 + q2`` the sample loop computes as ``x_rel + q1 + q2``
ENCODER_ROW = np.array([1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0])


@dataclass(frozen=True)
class KernelPlant:
    """The discrete plant for the sample loop (SI, one sample of ``1/fs`` s): ``vector``
    (:data:`PLANT_SIZE`,) at the offsets above, ``to_modal (6, 6)`` physical → modal
    mechanics."""

    vector: np.ndarray
    to_modal: np.ndarray

    def initial_state(self, x_physical: np.ndarray) -> np.ndarray:
        """Kernel state (11,) for a physical stage-model state (11,)."""
        z = np.array(x_physical, dtype=float)
        z[MECH] = self.to_modal @ z[MECH]
        return z

    def at_rest(self, position_m: float) -> np.ndarray:
        """Kernel state (11,) of the axis at rest with stage and stack at ``position_m``."""
        z = np.zeros(11)
        z[MECH] = position_m * (self.to_modal[:, 0] + self.to_modal[:, 2])
        return z

    @classmethod
    def zero(cls) -> KernelPlant:
        """No plant at all: ``y`` stays 0 (for running a controller on a given error)."""
        return cls(np.zeros(PLANT_SIZE), np.eye(6))


def real_block_basis(a: np.ndarray) -> np.ndarray:
    """Columns spanning the 2-D real invariant subspaces of ``a`` (n even): each complex pair
    contributes its eigenvector's real and imaginary parts, real eigenvalues are paired in
    ascending order."""
    n = a.shape[0]
    if n % 2:
        raise ValueError(f"a: need an even order for 2 x 2 blocks, got {n}")
    w, v = np.linalg.eig(a)
    scale = np.maximum(1.0, np.abs(w))
    cols: list[np.ndarray] = []
    for i in np.argsort(-np.abs(w.imag)):
        if w[i].imag > 1e-12 * scale[i]:
            cols += [v[:, i].real, v[:, i].imag]
    cols += [v[:, i].real for i in np.argsort(w.real) if abs(w[i].imag) <= 1e-12 * scale[i]]
    t = np.column_stack(cols)
    if t.shape != (n, n):
        raise ValueError("a: eigenvalues do not pair into real 2 x 2 blocks")
    return t


def kernel_plant(ad: np.ndarray, bd: np.ndarray, c: np.ndarray, tol: float = 1e-9) -> KernelPlant:
    """Pack the stage model's exact ZOH matrices ``ad (11, 11)``, ``bd (11, 3)`` (columns
    ``u, d_s, d_k``) and encoder row ``c (11,)`` for the sample loop. Raises ValueError if the
    mechanics block does not decouple into 2 x 2 blocks to ``tol`` (relative), or if the model
    has couplings (or an encoder row) the loop does not execute."""
    if not np.array_equal(np.asarray(c, float), ENCODER_ROW):
        raise ValueError("c: the sample loop reads the encoder as x_s - x_f + q1 + q2")
    _check_structure(ad, bd)
    am = ad[MECH, MECH]
    t = real_block_basis(am)
    rel = np.zeros((2, 6))
    rel[0, 0], rel[0, 4] = 1.0, -1.0  # x_rel
    rel[1, 1], rel[1, 5] = 1.0, -1.0  # v_rel
    for b in range(3):
        s = slice(2 * b, 2 * b + 2)
        # re-base the block's plane so that its states are its x_rel and v_rel shares
        t[:, s] = t[:, s] @ np.linalg.inv(rel @ t[:, s])
    t_inv = np.linalg.inv(t)
    lam = t_inv @ am @ t
    inputs = t_inv @ np.column_stack([ad[MECH, 10], bd[MECH, 0], bd[MECH, 1], bd[MECH, 2]])
    vec = np.zeros(PLANT_SIZE)
    off = lam.copy()
    for b in range(3):
        s = slice(2 * b, 2 * b + 2)
        o = MECH_BLOCK * b
        vec[o : o + 4] = lam[s, s].T.ravel()  # A00 A10 A01 A11
        vec[o + 4 : o + 12] = inputs[s].T.ravel()  # (row 0, row 1) per input column
        off[s, s] = 0.0
    if np.max(np.abs(off)) > tol * np.max(np.abs(lam)):
        raise ValueError("ad: mechanics block does not decouple into 2 x 2 modal blocks")
    xst = np.zeros(6)
    xst[0], xst[2] = 1.0, -1.0
    vec[XST_ROW : XST_ROW + 6] = xst @ t
    for m in range(2):
        q = 6 + 2 * m
        for i in range(2):
            o = MODE + 8 * m + 4 * i
            vec[o : o + 4] = [ad[q + i, q], ad[q + i, q + 1], ad[q + i, 10], bd[q + i, 0]]
    vec[CURRENT : CURRENT + 2] = [ad[10, 10], bd[10, 0]]
    return KernelPlant(vector=vec, to_modal=t_inv)


def _check_structure(ad: np.ndarray, bd: np.ndarray) -> None:
    """The sample loop skips these entries of the stage model: they must be exactly zero."""
    mask = np.ones_like(ad, dtype=bool)
    mask[MECH, MECH] = False
    mask[MECH, 10] = False
    mask[6:8, 6:8] = mask[8:10, 8:10] = False
    mask[6:10, 10] = False
    mask[10, 10] = False
    if np.any(ad[mask] != 0.0):
        raise ValueError("ad: coupling outside the stage model's block structure")
    bmask = np.zeros_like(bd, dtype=bool)
    bmask[6:, 1:] = True
    if np.any(bd[bmask] != 0.0):
        raise ValueError("bd: d_s/d_k reach states outside the mechanics block")
