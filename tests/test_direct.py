"""Tests of the modified DIRECT optimiser (optimizer/direct.py) and its scipy comparison."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from optimizer.direct import (
    STOP_MAX_EVALS,
    STOP_MAX_ITERS,
    STOP_TARGET,
    ModifiedDirect,
)
from optimizer.studies.direct_comparison import (
    compare_with_scipy,
    format_table,
    measure_overhead_us_per_eval,
)
from optimizer.studies.test_functions import STANDARD_FUNCTIONS, branin

REL_TOL = 1e-4


def _run(opt: ModifiedDirect, func, constraint=None, max_batches: int | None = None) -> list:
    """Drive ask/tell; returns the list of asked batches."""
    batches = []
    while not opt.done and (max_batches is None or len(batches) < max_batches):
        batch = opt.ask()
        if batch.shape[0] == 0:
            break
        batches.append(batch)
        feas = (
            np.ones(len(batch), bool)
            if constraint is None
            else np.array([constraint(x) for x in batch])
        )
        values = [func(x) if ok else None for x, ok in zip(batch, feas, strict=True)]
        opt.tell(values, feasible=feas)
    return batches


# ---------------------------------------------------------------- test functions themselves
@pytest.mark.parametrize("tf", STANDARD_FUNCTIONS, ids=lambda t: t.name)
def test_test_function_minimum_is_a_local_minimum_with_the_stated_value(tf):
    assert tf.func(tf.x_min) == pytest.approx(tf.f_min, rel=1e-7)
    polished = minimize(tf.func, tf.x_min, method="Nelder-Mead", options={"xatol": 1e-10})
    assert polished.fun >= tf.f_min - 1e-9 * abs(tf.f_min)


# ---------------------------------------------------------------- known minima
@pytest.mark.parametrize("tf", STANDARD_FUNCTIONS, ids=lambda t: t.name)
def test_finds_known_minimum_within_budget(tf):
    target = tf.f_min + REL_TOL * abs(tf.f_min)
    opt = ModifiedDirect(tf.lower, tf.upper, max_evals=2000, target=target)
    _run(opt, tf.func)
    assert opt.stop_reason == STOP_TARGET
    x, value = opt.best
    assert value <= target
    assert tf.func(x) == value  # best is reported in the original space
    assert np.all((x >= tf.lower) & (x <= tf.upper))
    assert opt.n_evals < 2000


def _parents_and_dims(tf, batch: np.ndarray, centres: np.ndarray):
    """Parent box (index into the unit-cube ``centres``) and split dimension of each pair."""
    unit = (batch - tf.lower) / (tf.upper - tf.lower)
    mids = 0.5 * (unit[0::2] + unit[1::2])
    parents = [int(np.argmin(np.abs(centres - m).sum(axis=1))) for m in mids]
    dims = [int(np.argmax(np.abs(b - a))) for a, b in zip(unit[0::2], unit[1::2], strict=True)]
    return parents, dims


@pytest.mark.parametrize("tf", STANDARD_FUNCTIONS[:4], ids=lambda t: t.name)
def test_split_along_least_divided_longest_side(tf):
    """Each selected box is split along a longest side, the one divided least often so far over
    the run, counting earlier splits of the same batch (ties: lowest index)."""
    opt = ModifiedDirect(tf.lower, tf.upper, max_evals=1500)
    _run(opt, tf.func, max_batches=1)
    while not opt.done:
        state = opt.state_dict()
        levels = np.asarray(state["levels"])
        batch = opt.ask()
        parents, dims = _parents_and_dims(tf, batch, np.asarray(state["centres"]))
        counts = list(state["divisions"])
        for parent, q in zip(parents, dims, strict=True):
            longest = np.flatnonzero(levels[parent] == levels[parent].min())
            q_expected = min(longest, key=lambda k: (counts[k], k))
            counts[q_expected] += 1
            assert q == q_expected
        opt.tell([tf.func(x) for x in batch])


@pytest.mark.parametrize("eps", [1e-4, 0.05])
def test_batches_match_brute_force_potentially_optimal_set(eps):
    """The parents of the pairs in a batch are exactly Jones' potentially optimal rectangles (one
    per size class), computed here by a plain double loop over all rectangles."""
    tf = STANDARD_FUNCTIONS[3]  # hartmann6: many size classes
    opt = ModifiedDirect(tf.lower, tf.upper, eps=eps, max_evals=5000)
    n_eps_excluded = 0
    for _ in range(25):
        _run(opt, tf.func, max_batches=1)
        state = opt.state_dict()
        centres = np.asarray(state["centres"])
        levels = np.asarray(state["levels"])
        size = 3.0 ** -np.min(levels, axis=1)
        f = np.asarray(state["values"], dtype=float)
        fmin = f.min()
        expected = set()
        by_class: dict[float, int] = {}
        for j in range(len(f)):
            same = size == size[j]
            if np.any(f[same] < f[j]) or by_class.get(size[j]) is not None:
                continue
            lo = [(f[j] - f[i]) / (size[j] - size[i]) for i in range(len(f)) if size[i] < size[j]]
            hi = [(f[i] - f[j]) / (size[i] - size[j]) for i in range(len(f)) if size[i] > size[j]]
            l_low = max(lo, default=-math.inf)
            l_high = min(hi, default=math.inf)
            by_class[size[j]] = j
            if l_high <= 0 or l_low > l_high * (1 + 1e-12):
                continue
            if math.isinf(l_high) or f[j] - l_high * size[j] <= fmin - eps * abs(fmin):
                expected.add(j)
            else:
                n_eps_excluded += 1
        parents, _ = _parents_and_dims(tf, opt.ask(), centres)
        assert set(parents) == expected
    if eps > 1e-3:
        assert n_eps_excluded > 0  # the epsilon condition was exercised


def test_each_batch_trisects_one_longest_side_of_an_evaluated_point():
    tf = STANDARD_FUNCTIONS[4]  # shekel5, 4-D
    opt = ModifiedDirect(tf.lower, tf.upper, max_evals=400)
    batches = _run(opt, tf.func)
    span = tf.upper - tf.lower
    assert np.allclose(batches[0], [0.5 * (tf.lower + tf.upper)])
    # Root box is a cube, no dimension divided yet: first split along dimension 0.
    np.testing.assert_allclose(batches[1][:, 0], tf.lower[0] + span[0] * np.array([1, 5]) / 6)
    seen = [batches[0][0]]
    for batch in batches[1:]:
        assert batch.shape[0] % 2 == 0
        for a, b in zip(batch[0::2], batch[1::2], strict=True):
            differs = np.flatnonzero(~np.isclose(a, b, rtol=0, atol=1e-12))
            assert differs.size == 1
            mid = 0.5 * (a + b)
            assert min(np.abs(s - mid).max() for s in seen) < 1e-9
            # Offset is a third of a side: a power of 1/3 of the range.
            k = -math.log((b - a)[differs[0]] / 2 / span[differs[0]], 3)
            assert abs(k - round(k)) < 1e-9
        seen.extend(batch)
    pts = np.asarray(seen)
    assert len(np.unique(np.round(pts, 12), axis=0)) == len(pts)


# ---------------------------------------------------------------- scipy comparison
def test_comparison_with_scipy_direct():
    rows = compare_with_scipy(rel_tol=REL_TOL, max_evals=5000)
    assert [r["function"] for r in rows] == [t.name for t in STANDARD_FUNCTIONS]
    for row in rows:
        # both reach the tolerance on every function (measured: 85..295 evaluations)
        assert row["ours_evals"] is not None and row["scipy_evals"] is not None, row
        assert row["ours_rel_error"] <= REL_TOL
        assert row["scipy_rel_error"] <= REL_TOL
        assert row["ours_evals"] <= 3 * row["scipy_evals"]
        assert row["ours_evals"] <= row["ours_total_evals"]
    table = format_table(rows)
    assert table.count("\n") == len(rows) + 1


def test_comparison_counts_agree_with_scipy_nfev():
    from scipy.optimize import direct

    tf = STANDARD_FUNCTIONS[0]
    (row,) = compare_with_scipy([tf], rel_tol=REL_TOL, max_evals=5000)
    res = direct(
        tf.func,
        list(zip(tf.lower, tf.upper, strict=True)),
        eps=1e-4,
        maxfun=5000,
        maxiter=5000,
        locally_biased=True,
        f_min=tf.f_min,
        f_min_rtol=REL_TOL,
    )
    assert row["scipy_total_evals"] == res.nfev
    assert row["scipy_rel_error"] == pytest.approx(abs(res.fun - tf.f_min) / abs(tf.f_min))


def test_overhead_measurement_is_small():
    us = measure_overhead_us_per_eval(n_evals=2000, dim=4, repeats=1)
    assert 0.0 < us < 1000.0  # measured ~50 us on the dev box; 20x headroom for shared CI


# ---------------------------------------------------------------- stopping
def test_stops_at_max_evals_without_exceeding_it():
    tf = STANDARD_FUNCTIONS[3]
    opt = ModifiedDirect(tf.lower, tf.upper, max_evals=101)
    _run(opt, tf.func)
    assert opt.stop_reason == STOP_MAX_EVALS
    assert 100 <= opt.n_evals <= 101
    assert opt.ask().shape == (0, tf.dim)


def test_stops_at_max_iters():
    tf = STANDARD_FUNCTIONS[0]
    opt = ModifiedDirect(tf.lower, tf.upper, max_iters=7)
    batches = _run(opt, tf.func)
    assert opt.stop_reason == STOP_MAX_ITERS
    assert opt.n_iters == 7
    assert len(batches) == 8  # centre + 7 iterations


def test_early_stop_on_target_uses_fewer_evaluations():
    tf = STANDARD_FUNCTIONS[0]
    loose = ModifiedDirect(tf.lower, tf.upper, max_evals=3000, target=1.0)
    _run(loose, tf.func)
    tight = ModifiedDirect(tf.lower, tf.upper, max_evals=3000, target=tf.f_min + 1e-6)
    _run(tight, tf.func)
    assert loose.stop_reason == STOP_TARGET and loose.best[1] <= 1.0
    assert loose.n_evals < tight.n_evals


# ---------------------------------------------------------------- infeasible points
def test_infeasible_region_is_never_best_and_values_are_ignored():
    # Branin restricted to x2 >= 5: two of its three minima are infeasible; the remaining one
    # (-pi, 12.275) keeps the unconstrained optimal value.
    tf = STANDARD_FUNCTIONS[0]
    opt = ModifiedDirect(tf.lower, tf.upper, max_evals=1500, target=tf.f_min * (1 + REL_TOL))
    while not opt.done:
        batch = opt.ask()
        feas = batch[:, 1] >= 5.0
        # Infeasible entries carry a tempting value that must be ignored.
        values = np.where(feas, [branin(x) for x in batch], -1e9)
        opt.tell(values, feasible=feas)
        x, value = opt.best
        assert x[1] >= 5.0 and value > 0.0
    assert opt.stop_reason == STOP_TARGET
    assert opt.best[0] == pytest.approx([-math.pi, 12.275], abs=0.05)
    pts, vals, feas = opt.history()
    assert np.all(np.isnan(vals[~feas])) and (~feas).sum() > 0


def test_constrained_optimum_on_the_boundary_is_approached():
    opt = ModifiedDirect([0.0, 0.0], [1.0, 1.0], max_evals=500)
    _run(opt, lambda x: float(x.sum()), constraint=lambda x: x.sum() >= 0.5)
    assert 0.5 <= opt.best[1] < 0.5 + 1e-3


def test_infeasible_points_need_no_value():
    opt = ModifiedDirect([-1.0, -1.0], [1.0, 1.0], max_evals=200)
    assert np.allclose(opt.ask(), [[0.0, 0.0]])
    opt.tell(None, feasible=[False])  # centre infeasible, no experiment, no value
    assert opt.best is None
    batch = opt.ask()
    opt.tell([None, 2.0], feasible=[False, True])
    assert opt.best[1] == 2.0
    assert np.allclose(opt.best[0], batch[1])
    batch = opt.ask()
    with pytest.raises(ValueError, match="values"):
        opt.tell(None, feasible=np.ones(len(batch), bool))


def test_surrogate_values_follow_gablonsky_rule():
    def feasible(x):
        return np.hypot(x[0] - 0.2, x[1] - 0.7) > 0.35

    margin = 0.5
    opt = ModifiedDirect([0.0, 0.0], [1.0, 1.0], max_evals=300, surrogate_margin=margin)
    _run(opt, lambda x: float((x[0] - 0.3) ** 2 + (x[1] - 0.6) ** 2), constraint=feasible)
    state = opt.state_dict()
    c = np.asarray(state["centres"])
    side = 3.0 ** -np.asarray(state["levels"], dtype=float)
    _, vals, feas = opt.history()
    sel = opt.selection_values()
    np.testing.assert_array_equal(sel[feas], vals[feas])
    fmax, fmin = vals[feas].max(), vals[feas].min()
    n_with, n_without = 0, 0
    for i in np.flatnonzero(~feas):
        box = np.all(np.abs(c[feas] - c[i]) <= side[i] * (1 + 1e-9), axis=1)
        if box.any():
            m = vals[feas][box].min()
            assert sel[i] == pytest.approx(m + 1e-6 * abs(m), rel=1e-12)
            n_with += 1
        else:
            assert sel[i] == pytest.approx(fmax + margin * (fmax - fmin), rel=1e-12)
            n_without += 1
    assert n_with > 0 and n_without > 0


# ---------------------------------------------------------------- state and determinism
def _mixed_problem() -> tuple[ModifiedDirect, object, object]:
    opt = ModifiedDirect(
        [1e-3, -2.0, 0.5],
        [1e2, 3.0, 4.0],
        max_evals=600,
        log_scale=[True, False, False],
        target=-1e9,
    )

    def func(x):
        return float((np.log10(x[0]) - 0.4) ** 2 + np.sin(3 * x[1]) + (x[2] - 1.1) ** 2)

    def constraint(x):
        return x[1] + x[2] < 4.0

    return opt, func, constraint


def test_same_inputs_give_same_asks():
    a, func, cons = _mixed_problem()
    b, _, _ = _mixed_problem()
    for x, y in zip(_run(a, func, cons), _run(b, func, cons), strict=True):
        np.testing.assert_array_equal(x, y)


def test_state_round_trip_through_json_gives_identical_continuation():
    ref, func, cons = _mixed_problem()
    reference = _run(ref, func, cons)

    opt, _, _ = _mixed_problem()
    first = _run(opt, func, cons, max_batches=12)
    assert (~opt.history()[2]).any()  # the snapshot contains infeasible points
    resumed = ModifiedDirect.from_state_dict(json.loads(json.dumps(opt.state_dict())))
    rest = _run(resumed, func, cons)
    assert len(first) + len(rest) == len(reference)
    for x, y in zip(first + rest, reference, strict=True):
        np.testing.assert_array_equal(x, y)
    assert resumed.stop_reason == ref.stop_reason
    np.testing.assert_array_equal(resumed.best[0], ref.best[0])
    assert resumed.best[1] == ref.best[1]


def test_resume_between_ask_and_tell_repeats_the_pending_batch():
    opt, func, cons = _mixed_problem()
    _run(opt, func, cons, max_batches=6)
    pending = opt.ask()
    np.testing.assert_array_equal(opt.ask(), pending)  # ask is idempotent until tell
    resumed = ModifiedDirect.from_state_dict(json.loads(json.dumps(opt.state_dict())))
    np.testing.assert_array_equal(resumed.ask(), pending)


# ---------------------------------------------------------------- log scale
def test_log_scaled_dimension_is_searched_in_decades():
    opt = ModifiedDirect([1e-3, 0.0], [1e3, 1.0], log_scale=[True, False], max_evals=400)
    np.testing.assert_allclose(opt.ask(), [[1.0, 0.5]])
    opt.tell([0.0])
    np.testing.assert_allclose(opt.ask()[:, 0], [1e-2, 1e2])  # 10**(0 -+ 6/3)
    opt = ModifiedDirect([1e-3, 0.0], [1e3, 1.0], log_scale=[True, False], max_evals=400)
    batches = _run(opt, lambda x: float((np.log10(x[0]) - 1.7) ** 2 + (x[1] - 0.2) ** 2))
    pts = np.concatenate(batches)
    assert np.all((pts[:, 0] >= 1e-3) & (pts[:, 0] <= 1e3))
    assert opt.best[0][0] == pytest.approx(10**1.7, rel=1e-2)


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("lower", "upper", "kwargs", "match"),
    [
        ([0.0, 1.0], [1.0, 1.0], {}, r"lower\[1\].*upper\[1\]"),
        ([0.0, 2.0], [1.0, 1.0], {}, r"lower\[1\]"),
        ([np.nan, 0.0], [1.0, 1.0], {}, r"lower\[0\]"),
        ([0.0, 0.0], [1.0, np.nan], {}, r"upper\[1\]"),
        ([0.0, 0.0], [1.0, 1.0, 1.0], {}, "upper"),
        ([0.0], [1.0], {"log_scale": [True]}, r"lower\[0\].*log"),
        ([0.0], [1.0], {"eps": 0.0}, "eps"),
        ([0.0], [1.0], {"max_evals": 0}, "max_evals"),
        ([0.0], [1.0], {"log_scale": [True, False]}, "log_scale"),
    ],
)
def test_bad_construction_raises_value_error_naming_argument(lower, upper, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ModifiedDirect(lower, upper, **kwargs)


def test_bad_tell_raises():
    opt = ModifiedDirect([0.0, 0.0], [1.0, 1.0])
    with pytest.raises(RuntimeError):
        opt.tell([1.0])
    opt.ask()
    opt.tell([1.0])
    assert opt.ask().shape == (2, 2)
    with pytest.raises(ValueError, match="values"):
        opt.tell([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="feasible"):
        opt.tell([1.0, 2.0], feasible=[True])
    with pytest.raises(ValueError, match=r"values\[1\]"):
        opt.tell([1.0, float("nan")])
    opt.tell([1.0, 2.0])  # the batch is still pending after the rejected tells
    assert opt.n_evals == 3
