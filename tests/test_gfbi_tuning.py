"""The gfbi family's tuning plan: spec fields, the ESC box family, the setup on a real FRF."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from hal.backends.sim import SimAxis
from optimizer.families.gfbi import GfbiFamily
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.tuning import registry
from optimizer.tuning.gfbi import GfbiBoxFamily, GfbiSpec
from optimizer.tuning.method import TuningContext

THETA = np.array(
    [3e5, 15.0, 50.0, 600.0, 2000.0, 0.3, 2000.0, 0.3, 2000.0, 0.3, 2000.0, 0.3, 0.2, 60.0]
)


def test_spec_fields_and_errors() -> None:
    spec = registry.parse_controller({"family": "gfbi", "sequence": "serial"})
    assert isinstance(spec, GfbiSpec) and spec.gfa_spec().target_bands_hz == ((15.0, 40.0),)
    uc2 = registry.parse_controller({"family": "gfbi", "use_case": "settling"})
    assert uc2.gfa_spec().target_bands_hz == ((18.0, 32.0),)
    given = {"family": "gfbi", "use_case": "settling", "target_bands_hz": [[50.0, 90.0]]}
    assert registry.parse_controller(given).gfa_spec().target_bands_hz == ((50.0, 90.0),)
    with pytest.raises(ValidationError, match="use_case"):
        registry.parse_controller({"family": "gfbi", "use_case": "bonding"})
    with pytest.raises(ValidationError, match="sequence"):
        registry.parse_controller({"family": "gfbi", "sequence": "ring"})
    with pytest.raises(ValidationError, match="target_bands_hz"):
        registry.parse_controller({"family": "gfbi", "target_bands_hz": [[40.0, 15.0]]})
    with pytest.raises(ValidationError, match="lower/upper"):
        registry.parse_controller({"family": "gfbi", "lower": [1] * 6, "upper": [2] * 6})
    # a job (and the demo) compares ESC-GFBI with ESC-linear unless told otherwise
    from services.jobs.spec import JobSpec

    job = JobSpec.model_validate({"axis": {"machine": "wb-ref"}, "controller": {"family": "gfbi"}})
    assert job.baselines == ["gfa", "esc_linear"]


def test_box_family_is_the_gfbi_at_the_design() -> None:
    base = GfbiFamily(10_000.0, "parallel")
    box = GfbiBoxFamily(base, THETA, 1.5)
    centre = np.r_[THETA[:4], THETA[-2:]]
    assert np.all(box.lower < centre) and np.all(centre < box.upper)
    got, want = box.to_description(centre), base.to_description(THETA)
    for name in ("c_pre", "c_post", "c_par"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    for name in ("a", "b", "c", "d", "a_rho"):
        np.testing.assert_array_equal(
            getattr(got.nonlinear.params, name), getattr(want.nonlinear.params, name)
        )
    f = np.geomspace(1, 4000, 50)
    np.testing.assert_array_equal(
        box.frequency_response(centre, f), base.frequency_response(THETA, f)
    )
    assert box.from_unit(box.to_unit(centre)) == pytest.approx(centre)


def _wb_ref_setup(gfa: dict) -> tuple[Frd, TuningContext, object]:
    """wb-ref's true FRF, a job's context on it and the gfbi setup of a GFA of budget ``gfa``."""
    axis = SimAxis("wb-ref")
    axis.configure()
    f = np.geomspace(0.5, 4900.0, 1500)
    plant = Frd(f, axis.stage.true_frf(f))
    ctx = TuningContext(10_000.0, plant, 1.5, np.array([0, 0, 1.5, 0, 0.0]), FeasibilitySpec(), 0)
    spec = registry.parse_controller({"family": "gfbi", **gfa})
    return plant, ctx, registry.tuning_for(spec).setup(ctx)


def test_setup_centres_the_esc_box_on_a_certified_gfa_design() -> None:
    plant, ctx, setup = _wb_ref_setup({"gfa_maxiter": 2, "gfa_popsize": 4, "gfa_local_evals": 4})
    box = setup.search
    names = [m.name for m in setup.baseline_methods()]
    assert names == ["linear", "GFBI-serial", "GFBI-parallel", "ESC-linear"]
    centre = np.r_[box.design[:4], box.design[-2:]]
    assert setup.certificate(plant, box, centre[None, :]).feasible[0]
    assert setup.tuner.name == "ESC-GFBI"


def test_a_coarse_frf_grid_fails_the_setup_naming_frf_lines() -> None:
    """120 log lines over 10-4000 Hz on the 1 Hz bins of a 1 s period (what ``frf.lines = 120``
    measures): every step above 40 Hz is wider than the Nyquist test's 5 %, so no candidate can
    be certified; the error names the field and the step, not the GFA's search."""
    from hal.frf import _log_bins
    from optimizer.feasibility.reset_angle import certify_gfbi
    from optimizer.tuning.gfbi import COARSE_GRID

    axis = SimAxis("wb-ref")
    axis.configure()
    spec = registry.parse_controller(
        {"family": "gfbi", "gfa_maxiter": 1, "gfa_popsize": 4, "gfa_local_evals": 0}
    )
    fam = GfbiFamily(10_000.0, "parallel")
    theta = fam.from_unit(np.random.default_rng(0).random((100, fam.dim)))
    for lines, ok in ((120, False), (300, True)):
        f = _log_bins(10, 4000, lines).astype(float)
        plant = Frd(f, axis.stage.true_frf(f))
        # the grid itself: at 120 lines nothing is certified and the spacing is the first
        # failed check of most candidates (others fail an end condition first), at the default
        # 300 of none
        cert = certify_gfbi(fam, theta, plant)
        coarse = np.array([any(COARSE_GRID in r for r in rs) for rs in cert.reasons])
        if ok:
            assert not np.any(coarse) and np.any(cert.certified)
            continue
        assert np.mean(coarse) > 0.8 and not np.any(cert.certified)
        ctx = TuningContext(10_000.0, plant, 1.5, np.array([0, 0, 1.5, 0, 0.0]),
                            FeasibilitySpec(), 0)  # fmt: skip
        want = r"^frf\.lines: 116 lines over 10-4000 Hz .* allows max\(5 % of f, 2 Hz\)"
        with pytest.raises(ValueError, match=want):
            registry.tuning_for(spec).setup(ctx)


def test_a_certified_design_missing_a_constraint_still_centres_the_esc_box() -> None:
    """Under the seed's tracking constraint a one-generation GFA on wb-ref's true FRF ends at a
    certified parallel design that is worse than the reference somewhere in [f_skip, f_track]:
    the ESC box is centred on it (the certificate, not the GFA cost, gates the axis) and its
    report says it missed a constraint."""
    plant, ctx, setup = _wb_ref_setup({"gfa_maxiter": 1, "gfa_popsize": 4, "gfa_local_evals": 0})
    par = setup.baselines["gfa"][2]
    d = par.design(ctx, None)
    assert d.name == "GFBI-parallel" and d.theta is not None
    assert not d.report["gfa_feasible"] and d.report["gfa_prediction"]["excess_tracking"] > 0.1
    np.testing.assert_array_equal(setup.search.design, d.theta)
    assert d.gate(plant, d.family, d.theta[None, :]).feasible[0]
