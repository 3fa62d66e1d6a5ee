"""The reset certificate for every plant of the issue-15 set: the closed-form disk minimum against
brute force, and soundness against the measured-FRF certificate on plants drawn from the set."""

from __future__ import annotations

import numpy as np
import pytest

from hal.backends.sim import SimAxis
from optimizer.families.gfbi import GfbiFamily
from optimizer.feasibility.reset_angle import (
    CERTIFIED,
    angle_margin,
    certify_gfbi,
    stability_angles,
)
from optimizer.feasibility.reset_plant_set import certify_gfbi_set, normal_terms
from optimizer.feasibility.uncertainty import UncertaintyOptions, plant_set
from optimizer.frf_data import Frd


@pytest.fixture(scope="module")
def stage():
    axis = SimAxis("wb-001")
    axis.configure()
    f = np.geomspace(2.0, 4900.0, 600)
    p = axis.stage.true_frf(f)
    # a 1 % noise variance per line: disks of 3 % + the 10 % floor without a second FRF
    return Frd(f, p, (0.01 * np.abs(p)) ** 2)


def _candidates(n: int, seed: int) -> tuple[GfbiFamily, np.ndarray]:
    fam = GfbiFamily(10_000.0, "parallel")
    return fam, fam.from_unit(np.random.default_rng(seed).random((n, fam.dim)))


def test_closed_form_disk_minimum_is_the_brute_force_minimum(stage) -> None:
    fam, th = _candidates(6, 1)
    f = stage.frequencies_hz[::40]
    p = stage.response[::40]
    r = 0.2 * np.abs(p)
    den = np.abs(p) ** 2 - r**2
    q0, q_r = np.conj(p) / den, r / den
    parts = fam.parts_response(th, f)
    wr = parts["omega_r"][:, None]
    r_bl = wr / (2j * np.pi * f[None, :] + wr)
    ones, zeros = np.ones(th.shape[0]), np.zeros(th.shape[0])
    terms = normal_terms(q0, q_r, parts["post"], parts["par"], r_bl, zeros, ones)
    # F of seed's H_beta condition for P on the disk boundary (the minimum of Re F lies there)
    t = np.linspace(0, 2 * np.pi, 4001)[:, None, None]
    pp = p[None, None, :] + r[None, None, :] * np.exp(1j * t)
    a = parts["post"] * r_bl + parts["par"]
    for phi in np.radians([10.0, 60.0, 90.0, 135.0, 170.0]):
        beta, rho = np.cos(phi), np.sin(phi)

        def re_f(pp, beta=beta, rho=rho):
            num = beta * parts["post"] * pp + rho * (1 + parts["par"] * pp)
            return np.real(r_bl * num / (1 + a * pp))

        # the coarse minimum, then a fine grid of +-1 coarse step around it
        coarse = t[:, 0, 0][np.argmin(re_f(pp), axis=0)][None]
        fine = coarse + np.linspace(-1, 1, 2001)[:, None, None] * (2 * np.pi / 4000)
        brute = np.min(re_f(p[None, None, :] + r[None, None, :] * np.exp(1j * fine)), axis=0)
        closed = terms.worst(beta, rho)
        ok = ~terms.blocked
        scale = np.max(np.abs(brute[ok]), axis=1, keepdims=True)
        # the closed form is the exact minimum: never above the sampled one, and equal to it
        assert np.all(closed[ok] / scale <= brute[ok] / scale + 1e-9)
        np.testing.assert_allclose(closed[ok] / scale, brute[ok] / scale, atol=1e-6)


def test_set_certified_candidates_are_certified_for_plants_drawn_from_the_set(stage) -> None:
    fam, th = _candidates(200, 2)
    plants = plant_set(stage)
    cert = certify_gfbi_set(fam, th, plants)
    nominal = certify_gfbi(fam, th, stage)
    ok = cert.status == CERTIFIED
    # the set's certificate implies the measured FRF's (the measured plant is in the set)
    assert np.all(nominal.status[ok] == CERTIFIED)
    assert 5 <= ok.sum() < (nominal.status == CERTIFIED).sum()  # informative, and stricter
    # the H_beta normals the set's test admits are admitted by the measured-FRF angle test on any
    # plant of the disks (its arc contains the set's: margin at least the set's grid margin);
    # the base loop's Nyquist test on such a jagged drawn FRF is issue 15's, not checked here
    rng = np.random.default_rng(3)
    f, p, r = stage.frequencies_hz, stage.response, plants.radius
    parts = fam.parts_response(th[ok], f)
    wr = parts["omega_r"][:, None]
    r_bl = wr / (2j * np.pi * f[None, :] + wr)
    n = int(ok.sum())
    for _ in range(20):
        # a plant inside every disk, pushed to the boundary where it hurts most often
        drawn = p + r * rng.uniform(0.9, 1.0, f.size) * np.exp(2j * np.pi * rng.random(f.size))
        ang = stability_angles(drawn[None, :], parts["post"], parts["par"], r_bl, np.zeros(n),
                               np.ones(n))  # fmt: skip
        assert np.all(angle_margin(ang) >= cert.margin_deg[ok] - 1e-9)


def test_wider_disks_certify_fewer(stage) -> None:
    fam, th = _candidates(200, 4)
    counts = [
        int(np.sum(certify_gfbi_set(fam, th, plant_set(stage, options=UncertaintyOptions(
            relative_floor=floor))).status == CERTIFIED))
        for floor in (0.0, 0.1, 0.3)
    ]  # fmt: skip
    assert counts[0] >= counts[1] >= counts[2] and counts[0] > counts[2]
