"""The sample loop's modal plant: the same linear system as the stage model, to rounding."""

import numpy as np
import pytest

from sim_backend.modal import (
    CURRENT,
    MECH_BLOCK,
    MODE,
    XST_ROW,
    KernelPlant,
    kernel_plant,
    real_block_basis,
)
from sim_backend.stage_model import load_stage


def _modal_matrices(kp: KernelPlant) -> tuple[np.ndarray, np.ndarray]:
    """Rebuild the modal mechanics ``(A (6, 6), B (6, 4))`` from the flat vector."""
    v = kp.vector
    a = np.zeros((6, 6))
    b = np.zeros((6, 4))
    for blk in range(3):
        o = MECH_BLOCK * blk
        s = slice(2 * blk, 2 * blk + 2)
        a[s, s] = v[o : o + 4].reshape(2, 2).T
        b[s] = v[o + 4 : o + 12].reshape(4, 2).T
    return a, b


@pytest.mark.parametrize("machine", ["wb-ref", "wb-001", "wb-042"])
def test_modal_mechanics_is_a_similarity_transform_of_the_zoh_block(machine):
    stage = load_stage(machine)
    ad, bd, _ = stage.zoh
    kp = stage.kernel_plant
    a, b = _modal_matrices(kp)
    t_inv = kp.to_modal
    t = np.linalg.inv(t_inv)
    np.testing.assert_allclose(t @ a @ t_inv, ad[:6, :6], rtol=0, atol=1e-12 * np.abs(ad).max())
    phys_b = np.column_stack([ad[:6, 10], bd[:6, 0], bd[:6, 1], bd[:6, 2]])
    np.testing.assert_allclose(t @ b, phys_b, rtol=0, atol=1e-12 * np.abs(phys_b).max())
    # the modal states are the blocks' shares of x_rel and v_rel; x_st is a plain row
    x = np.random.default_rng(0).standard_normal(6)
    z = t_inv @ x
    assert z[0] + z[2] + z[4] == pytest.approx(x[0] - x[4], abs=1e-12)
    assert z[1] + z[3] + z[5] == pytest.approx(x[1] - x[5], abs=1e-12)
    assert kp.vector[XST_ROW : XST_ROW + 6] @ z == pytest.approx(x[0] - x[2], abs=1e-12)


def test_modes_current_loop_and_rest_state_are_copied_exactly():
    stage = load_stage("wb-ref")
    ad, bd, _ = stage.zoh
    v = stage.kernel_plant.vector
    assert v[MODE : MODE + 4].tolist() == [ad[6, 6], ad[6, 7], ad[6, 10], bd[6, 0]]
    assert v[MODE + 12 : MODE + 16].tolist() == [ad[9, 8], ad[9, 9], ad[9, 10], bd[9, 0]]
    assert v[CURRENT : CURRENT + 2].tolist() == [ad[10, 10], bd[10, 0]]
    x = np.zeros(11)
    x[0] = x[2] = 1.5e-3
    np.testing.assert_allclose(
        stage.kernel_plant.at_rest(1.5e-3), stage.kernel_plant.initial_state(x), atol=1e-18
    )


def test_real_block_basis_pairs_complex_and_real_eigenvalues():
    a = np.zeros((4, 4))
    a[:2, :2] = [[0.9, 0.2], [-0.2, 0.9]]
    a[2:, 2:] = np.diag([0.5, 0.8])
    q = np.linalg.qr(np.random.default_rng(1).standard_normal((4, 4)))[0]
    a = q @ a @ q.T  # hide the blocks
    t = real_block_basis(a)
    lam = np.linalg.inv(t) @ a @ t
    off = lam.copy()
    off[:2, :2] = off[2:, 2:] = 0.0
    assert np.abs(off).max() < 1e-12
    with pytest.raises(ValueError, match="even order"):
        real_block_basis(np.eye(3))


def test_plants_the_loop_cannot_execute_are_refused():
    stage = load_stage("wb-ref")
    ad, bd, c = stage.zoh
    bad = ad.copy()
    bad[6, 0] = 1e-6  # a structural mode driven by the stage position
    with pytest.raises(ValueError, match="block structure"):
        kernel_plant(bad, bd, c)
    c2 = c.copy()
    c2[2] = 1.0
    with pytest.raises(ValueError, match="encoder"):
        kernel_plant(ad, bd, c2)
