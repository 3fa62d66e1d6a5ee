"""HIGS comparison pieces: per-direction settling, settling vs bound, plots, FBA baselines."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer import metrics
from optimizer.families.higs import HigsFamily, LeadLagPiFamily
from optimizer.feasibility.checkers import lti_checker
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.studies.higs_comparison import HigsComparisonConfig, Trace, fba_baselines, plot
from sim_backend.stage_model import load_stage

FS = 10_000.0


def _trace(decays_s: list[float]) -> Trace:
    """Moves alternating forward/backward, each an exponential decay from 5 um."""
    n_move, n_dwell = 100, 400
    e, seg, at = [], [], 0
    for tau in decays_s:
        t = np.arange(n_dwell) / FS
        e += [np.zeros(n_move), 5e-6 * np.exp(-t / tau) * (1 if len(seg) % 2 == 0 else -1)]
        seg.append((at, at + n_move, at + n_move + n_dwell))
        at += n_move + n_dwell
    e_arr, seg_arr = np.concatenate(e), np.array(seg)
    ts = metrics.settling_times(e_arr, FS, seg_arr, 1e-6)
    return Trace(e_arr, seg_arr, FS, ts, "ok")


def test_trace_worst_per_direction_and_vs_bound() -> None:
    taus = [0.004, 0.002, 0.006, 0.001]  # fwd, back, fwd, back
    tr = _trace(taus)
    # |e| = 5 um exp(-t/tau) crosses 1 um at tau ln 5 (interpolated between samples)
    expect = np.array(taus) * np.log(5.0)
    np.testing.assert_allclose(tr.settling_s, expect, atol=1e-4)
    assert tr.worst() == pytest.approx(max(expect), abs=1e-4)
    np.testing.assert_allclose(tr.per_direction(), [expect[2], expect[1]], atol=1e-4)
    bounds = np.array([0.9e-6, 1e-6, 1.1e-6])
    curve = tr.vs_bound(bounds)
    np.testing.assert_allclose(curve[0], 0.006 * np.log(5e-6 / bounds), atol=1e-4)
    np.testing.assert_allclose(curve[1], 0.002 * np.log(5e-6 / bounds), atol=1e-4)
    assert Trace(np.zeros(0), np.zeros((0, 3), int), FS, np.zeros(0), "tripped").worst() == np.inf


def test_plots_are_written(tmp_path) -> None:
    traces = {"ESC-HIGS": _trace([0.002] * 4), "FBA-linear": _trace([0.004] * 4)}
    paths = plot(traces, HigsComparisonConfig(), tmp_path)
    assert [p.name for p in paths] == ["higs_errors.png", "higs_settling_vs_bound.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


def test_fba_baselines_are_feasible_on_their_frf() -> None:
    st = load_stage("wb-ref")
    f = np.geomspace(10.0, 4000.0, 300)
    plant = Frd(f, st.true_frf(f))
    spec = FeasibilitySpec()
    out = fba_baselines(plant, st.fs, spec)
    fam, th = out["FBA-linear"]
    assert isinstance(fam, LeadLagPiFamily)
    assert lti_checker(spec)(plant, fam, th[None]).feasible[0]
    fam, th = out["FBA-HIGS"]
    assert isinstance(fam, HigsFamily) and not fam.lifting
    # feasible on its describing function (the certificate plays no part in that choice)
    assert lti_checker(spec)(plant, fam, th[None]).feasible[0]
