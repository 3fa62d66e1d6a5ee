"""Modified DIRECT global optimiser (seed 000, Algorithm 1) with an ask/tell interface.

Differences from Jones et al. (1993), as in seed 000 §3.2 and DESIGN.md §5.3:

1. Early stop once the best feasible value ``J* <= target`` (``e_b`` in the paper).
2. The size of a hyper-rectangle is its longest side length (Gablonsky's DIRECT-L measure),
   measured in the normalised unit cube.
3. A selected rectangle is sampled at ``c +- d/3 e_q`` and trisected along ONE longest side ``q``.
   All longest sides of a rectangle in the unit cube have been divided equally often inside that
   rectangle, so "the direction with the least number of total subdivisions" is read as the
   direction trisected least often over the whole run (a global counter per dimension); ties go
   to the lowest index. This keeps the dimensions balanced instead of always refining dimension 0.

Potentially optimal rectangles: one representative per size class (lowest value, then lowest
index), then Jones' test -- there is an ``L > 0`` with ``f_j - L d_j <= f_i - L d_i`` for all
``i`` and ``f_j - L d_j <= J* - eps |J*|`` -- which selects the lower-right convex hull.

Infeasible points (no experiment was run) get Gablonsky's surrogate (thesis §3.4.3, as in his
DIRECT 2.0 code ``DIRreplaceInf``): if feasible points lie in the box ``c +- side`` around the
infeasible centre (twice the rectangle), the value is ``m + 1e-6 |m|`` with ``m`` the lowest of
their values; otherwise ``f_max + surrogate_margin * (f_max - f_min)`` over the feasible values
(Gablonsky adds an absolute 1; a margin relative to the spread of values keeps the surrogate
independent of the unit of J, e.g. metres). Surrogates are recomputed every iteration because
rectangles shrink and new feasible points appear; they are never reported as the best value.

The optimiser searches the unit cube; log-scaled dimensions map the unit interval onto
``[log10(lower), log10(upper)]``. ``ask`` always returns points in the original parameter space.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from optimizer import unit_box

__all__ = ["ModifiedDirect", "STOP_TARGET", "STOP_MAX_EVALS", "STOP_MAX_ITERS", "STOP_RESOLUTION"]

STOP_TARGET = "target"
STOP_MAX_EVALS = "max_evals"
STOP_MAX_ITERS = "max_iters"
STOP_RESOLUTION = "resolution"

_STATE_VERSION = 1
# 3**-30 ~ 5e-15 of the range: finer trisection would collide with float64 resolution.
_MAX_LEVEL = 30
_NEIGHBOUR_REL_OFFSET = 1e-6
# Box test slack: neighbouring centres lie exactly on the box edge up to rounding.
_BOX_SLACK = 1e-9
# Collinear hull points must not be dropped by rounding of the slopes.
_SLOPE_RTOL = 1e-12
# Elements of the (infeasible x feasible x d) comparison block per chunk.
_CHUNK_ELEMENTS = 2_000_000


def _as_bounds(name: str, value: ArrayLike) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name}: expected a non-empty 1-D sequence, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is {arr[bad[0]]}: bounds must be finite")
    return arr


class ModifiedDirect:
    """Ask/tell modified DIRECT minimiser.

    Parameters
    ----------
    lower, upper:
        Box bounds in the original parameter space (any unit, per dimension), ``lower < upper``.
    eps:
        Jones' epsilon (dimensionless, > 0): minimum relative improvement over ``J*`` a
        rectangle must promise to be selected.
    max_evals:
        Budget N of evaluations (feasible + infeasible); never exceeded, so the last batch may be
        truncated to the most promising rectangles.
    max_iters:
        Budget M of iterations (batches after the centre point).
    target:
        Early stop once the best feasible value is ``<= target`` (``e_b``); ``None`` disables it.
    log_scale:
        Per dimension, search in log10 space (requires ``lower > 0``); ``None`` = all linear.
    surrogate_margin:
        Fallback surrogate of an infeasible point without feasible neighbours is
        ``f_max + surrogate_margin * (f_max - f_min)`` of the feasible values.
    """

    def __init__(
        self,
        lower: ArrayLike,
        upper: ArrayLike,
        *,
        eps: float = 1e-4,
        max_evals: int = 5000,
        max_iters: int = 5000,
        target: float | None = None,
        log_scale: Sequence[bool] | None = None,
        surrogate_margin: float = 1.0,
    ) -> None:
        lo = _as_bounds("lower", lower)
        hi = _as_bounds("upper", upper)
        if lo.shape != hi.shape:
            raise ValueError(f"upper: length {hi.size} differs from lower length {lo.size}")
        bad = np.flatnonzero(lo >= hi)
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"lower[{i}] = {lo[i]} must be < upper[{i}] = {hi[i]}")
        d = lo.size
        if log_scale is None:
            log_mask = np.zeros(d, dtype=bool)
        else:
            log_mask = np.asarray(log_scale, dtype=bool)
            if log_mask.shape != (d,):
                raise ValueError(f"log_scale: expected {d} flags, got shape {log_mask.shape}")
        bad = np.flatnonzero(log_mask & (lo <= 0.0))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"lower[{i}] = {lo[i]} must be > 0 for a log-scaled dimension")
        if not (np.isfinite(eps) and eps > 0.0):
            raise ValueError(f"eps: must be finite and > 0, got {eps}")
        if isinstance(max_evals, bool) or not isinstance(max_evals, int | np.integer):
            raise ValueError(f"max_evals: must be an integer, got {max_evals!r}")
        if max_evals < 1:
            raise ValueError(f"max_evals: must be >= 1, got {max_evals}")
        if isinstance(max_iters, bool) or not isinstance(max_iters, int | np.integer):
            raise ValueError(f"max_iters: must be an integer, got {max_iters!r}")
        if max_iters < 0:
            raise ValueError(f"max_iters: must be >= 0, got {max_iters}")
        if target is not None and not np.isfinite(target):
            raise ValueError(f"target: must be finite or None, got {target}")
        if not (np.isfinite(surrogate_margin) and surrogate_margin > 0.0):
            raise ValueError(f"surrogate_margin: must be finite and > 0, got {surrogate_margin}")

        self._lower = lo
        self._upper = hi
        self._log = log_mask
        self._eps = float(eps)
        self._max_evals = int(max_evals)
        self._max_iters = int(max_iters)
        self._target = None if target is None else float(target)
        self._margin = float(surrogate_margin)

        self._n = 0
        self._alloc(64)
        self._divisions = np.zeros(d, dtype=np.int64)
        self._iterations = 0
        self._pending: dict[str, Any] | None = None
        self._stop_reason: str | None = None
        self._best_index: int | None = None

    # ------------------------------------------------------------------ storage
    def _alloc(self, capacity: int) -> None:
        d = self._lower.size
        self._centres = np.empty((capacity, d))
        self._levels = np.zeros((capacity, d), dtype=np.int64)
        self._minlev = np.zeros(capacity, dtype=np.int64)
        self._values = np.full(capacity, np.nan)
        self._feasible = np.zeros(capacity, dtype=bool)
        self._neigh_min = np.full(capacity, np.inf)

    def _reserve(self, extra: int) -> None:
        need = self._n + extra
        cap = self._centres.shape[0]
        if need <= cap:
            return
        new_cap = max(need, 2 * cap)
        old = (
            self._centres,
            self._levels,
            self._minlev,
            self._values,
            self._feasible,
            self._neigh_min,
        )
        self._alloc(new_cap)
        n = self._n
        for dst, src in zip(
            (
                self._centres,
                self._levels,
                self._minlev,
                self._values,
                self._feasible,
                self._neigh_min,
            ),
            old,
            strict=True,
        ):
            dst[:n] = src[:n]

    # ------------------------------------------------------------------ public API
    @property
    def dim(self) -> int:
        return int(self._lower.size)

    @property
    def n_evals(self) -> int:
        """Number of told evaluations (feasible and infeasible)."""
        return self._n

    @property
    def n_iters(self) -> int:
        """Number of completed iterations (batches after the centre point)."""
        return self._iterations

    @property
    def done(self) -> bool:
        return self._stop_reason is not None

    @property
    def stop_reason(self) -> str | None:
        """``None`` while running, else one of ``target``, ``max_evals``, ``max_iters``,
        ``resolution`` (every rectangle reached the float64 trisection limit)."""
        return self._stop_reason

    @property
    def best(self) -> tuple[np.ndarray, float] | None:
        """Best feasible point (original space) and its value; ``None`` if none is feasible."""
        if self._best_index is None:
            return None
        i = self._best_index
        return self._to_original(self._centres[i : i + 1])[0], float(self._values[i])

    def history(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All told points ``(n, d)`` in original space, values ``(n,)`` (NaN if infeasible),
        feasibility mask ``(n,)``, in evaluation order."""
        n = self._n
        return (
            self._to_original(self._centres[:n]),
            self._values[:n].copy(),
            self._feasible[:n].copy(),
        )

    def selection_values(self) -> np.ndarray:
        """Values ``(n,)`` the next selection will use, in evaluation order: the measured value of
        feasible points and the current Gablonsky surrogate of infeasible ones (see module doc)."""
        return self._effective_values()[0]

    def ask(self) -> np.ndarray:
        """Next batch of points ``(k, d)`` in the original space.

        Repeated calls without ``tell`` return the same batch. Returns an empty ``(0, d)``
        array once ``done``.
        """
        if self.done:
            return np.empty((0, self.dim))
        if self._pending is None:
            if self._n == 0:
                self._pending = {"kind": "centre"}
            else:
                self._pending = self._plan_split()
                if self._pending is None:
                    return np.empty((0, self.dim))
        return self._to_original(self._pending_unit_points())

    def tell(self, values: ArrayLike | None, feasible: ArrayLike | None = None) -> None:
        """Report the results of the last ``ask`` batch.

        ``values``: cost per point, same order as the batch; entries of infeasible points are
        ignored and may be ``None``/NaN, and ``values`` may be ``None`` when all are infeasible.
        ``feasible``: boolean mask (default all True); infeasible points need no experiment.
        """
        if self._pending is None:
            raise RuntimeError("tell() without a pending ask() batch")
        pts = self._pending_unit_points()
        k = pts.shape[0]
        feas = self._parse_feasible(feasible, k)
        vals = self._parse_values(values, feas, k)

        self._reserve(k)
        n0 = self._n
        new = slice(n0, n0 + k)
        parents = np.empty(0, dtype=np.int64)
        if self._pending["kind"] == "centre":
            self._levels[new] = 0
        else:
            parents = np.asarray(self._pending["rects"], dtype=np.int64)
            dims = np.asarray(self._pending["dims"], dtype=np.int64)
            self._levels[parents, dims] += 1
            self._minlev[parents] = self._levels[parents].min(axis=1)
            self._levels[new] = np.repeat(self._levels[parents], 2, axis=0)
            np.add.at(self._divisions, dims, 1)
            self._iterations += 1
        self._centres[new] = pts
        self._minlev[new] = self._levels[new].min(axis=1)
        self._values[new] = np.where(feas, vals, np.nan)
        self._feasible[new] = feas
        self._neigh_min[new] = np.inf
        self._n = n0 + k
        self._update_neighbours(parents, np.arange(n0, n0 + k))
        self._update_best(np.arange(n0, n0 + k))
        self._pending = None
        self._check_stop()

    # ------------------------------------------------------------------ internals
    def _to_original(self, unit: np.ndarray) -> np.ndarray:
        return unit_box.from_unit(unit, self._lower, self._upper, self._log)

    def _pending_unit_points(self) -> np.ndarray:
        assert self._pending is not None
        if self._pending["kind"] == "centre":
            return np.full((1, self.dim), 0.5)
        rects = np.asarray(self._pending["rects"], dtype=np.int64)
        dims = np.asarray(self._pending["dims"], dtype=np.int64)
        delta = np.power(3.0, -(self._levels[rects, dims] + 1).astype(float))
        pts = np.repeat(self._centres[rects], 2, axis=0)
        rows = np.arange(pts.shape[0])
        sign = np.where(rows % 2 == 0, -1.0, 1.0)
        pts[rows, np.repeat(dims, 2)] += sign * np.repeat(delta, 2)
        return pts

    def _parse_feasible(self, feasible: ArrayLike | None, k: int) -> np.ndarray:
        if feasible is None:
            return np.ones(k, dtype=bool)
        raw = np.asarray(feasible)
        if raw.shape != (k,):
            raise ValueError(f"feasible: expected {k} flags for the batch, got shape {raw.shape}")
        if raw.dtype != bool and not np.all((raw == 0) | (raw == 1)):
            raise ValueError("feasible: entries must be booleans")
        return raw.astype(bool)

    @staticmethod
    def _parse_values(values: ArrayLike | None, feas: np.ndarray, k: int) -> np.ndarray:
        if values is None:
            if feas.any():
                raise ValueError("values: None is only allowed when every point is infeasible")
            return np.full(k, np.nan)
        seq = values if isinstance(values, np.ndarray) else list(values)  # type: ignore[arg-type]
        if len(seq) != k:
            raise ValueError(f"values: expected {k} entries for the batch, got {len(seq)}")
        if isinstance(seq, np.ndarray):
            vals = seq.astype(float).reshape(k)
        else:
            vals = np.array([np.nan if v is None else float(v) for v in seq], dtype=float)
        bad = np.flatnonzero(feas & ~np.isfinite(vals))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"values[{i}] = {vals[i]} is not finite for a feasible point; "
                "mark it infeasible instead"
            )
        return vals

    def _update_best(self, idx: np.ndarray) -> None:
        cand = idx[self._feasible[idx]]
        if cand.size == 0:
            return
        i = int(cand[np.argmin(self._values[cand])])  # argmin: first of equal values
        if self._best_index is None or self._values[i] < self._values[self._best_index]:
            self._best_index = i

    def _check_stop(self) -> None:
        if (
            self._target is not None
            and self._best_index is not None
            and self._values[self._best_index] <= self._target
        ):
            self._stop_reason = STOP_TARGET
        elif self._n + 2 > self._max_evals:
            self._stop_reason = STOP_MAX_EVALS
        elif self._iterations >= self._max_iters:
            self._stop_reason = STOP_MAX_ITERS

    def _neighbour_min(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Lowest value of feasible points ``cols`` inside the box ``c +- side`` of each
        rectangle in ``rows`` (``inf`` where there is none)."""
        out = np.full(rows.size, np.inf)
        if rows.size == 0 or cols.size == 0:
            return out
        fc = self._centres[cols]
        fv = self._values[cols]
        step = max(1, _CHUNK_ELEMENTS // (cols.size * self.dim))
        for s in range(0, rows.size, step):
            r = rows[s : s + step]
            half = np.power(3.0, -self._levels[r].astype(float)) * (1.0 + _BOX_SLACK)
            inside = np.all(
                np.abs(fc[None, :, :] - self._centres[r][:, None, :]) <= half[:, None, :], axis=2
            )
            out[s : s + step] = np.min(np.where(inside, fv[None, :], np.inf), axis=1)
        return out

    def _update_neighbours(self, parents: np.ndarray, new_idx: np.ndarray) -> None:
        n = self._n
        infeasible = ~self._feasible[:n]
        if not infeasible.any():
            return
        changed = np.zeros(n, dtype=bool)
        changed[parents] = True
        changed[new_idx] = True
        all_feas = np.flatnonzero(self._feasible[:n])
        # Shrunk or new infeasible boxes: previous neighbours may have left the box.
        full = np.flatnonzero(infeasible & changed)
        self._neigh_min[full] = self._neighbour_min(full, all_feas)
        # Unchanged boxes only need the newly found feasible points.
        rest = np.flatnonzero(infeasible & ~changed)
        new_feas = new_idx[self._feasible[new_idx]]
        if rest.size and new_feas.size:
            self._neigh_min[rest] = np.minimum(
                self._neigh_min[rest], self._neighbour_min(rest, new_feas)
            )

    def _effective_values(self) -> tuple[np.ndarray, float]:
        """Values used for selection (surrogates for infeasible points) and ``J*``."""
        n = self._n
        f = self._values[:n].copy()
        feas = self._feasible[:n]
        if self._best_index is None:
            # Nothing feasible yet: a constant makes DIRECT fill the space (largest boxes).
            f[:] = 1.0
            return f, 1.0
        fmin = float(self._values[self._best_index])
        inf_idx = np.flatnonzero(~feas)
        if inf_idx.size:
            fmax = float(np.max(f[feas]))
            spread = fmax - fmin
            scale = spread if spread > 0.0 else (abs(fmax) if fmax != 0.0 else 1.0)
            fallback = fmax + self._margin * scale
            nm = self._neigh_min[inf_idx]
            f[inf_idx] = np.where(
                np.isfinite(nm), nm + _NEIGHBOUR_REL_OFFSET * np.abs(nm), fallback
            )
        return f, fmin

    def _potentially_optimal(self) -> np.ndarray:
        """Indices of the potentially optimal rectangles, ordered by value then index."""
        n = self._n
        f, fmin = self._effective_values()
        idx = np.flatnonzero(self._minlev[:n] < _MAX_LEVEL)
        if idx.size == 0:
            return idx
        cls = self._minlev[idx]
        fi = f[idx]
        # Per size class the lowest value, then the lowest index reaching it: two O(n)
        # scatter passes instead of an O(n log n) sort of all rectangles every iteration.
        cmin = np.full(_MAX_LEVEL, np.inf)
        np.minimum.at(cmin, cls, fi)
        at_min = fi == cmin[cls]
        first = np.full(_MAX_LEVEL, np.iinfo(np.int64).max)
        np.minimum.at(first, cls[at_min], idx[at_min])
        rep = first[np.isfinite(cmin)]  # one per size class, largest size first
        size = np.power(3.0, -self._minlev[rep].astype(float))
        fr = f[rep]
        # Row j, column i: slope from j to i. Larger boxes bound L from above, smaller below.
        dd = size[None, :] - size[:, None]
        df = fr[None, :] - fr[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = df / dd
        larger = dd > 0
        smaller = dd < 0
        l_high = np.min(np.where(larger, slope, np.inf), axis=1)
        l_low = np.max(np.where(smaller, slope, -np.inf), axis=1)
        tol = _SLOPE_RTOL * np.maximum(np.abs(l_high), np.abs(l_low))
        tol = np.where(np.isfinite(tol), tol, 0.0)
        hull = (l_high > 0.0) & (l_low <= l_high + tol)
        with np.errstate(invalid="ignore"):
            eps_ok = np.isinf(l_high) | (fr - l_high * size <= fmin - self._eps * abs(fmin))
        sel = rep[hull & eps_ok]
        return sel[np.lexsort((sel, f[sel]))]

    def _plan_split(self) -> dict[str, Any] | None:
        sel = self._potentially_optimal()
        if sel.size == 0:
            self._stop_reason = STOP_RESOLUTION
            return None
        n_pairs = min(sel.size, (self._max_evals - self._n) // 2)
        sel = sel[:n_pairs]
        counts = self._divisions.copy()
        longest = self._levels[sel] == self._minlev[sel][:, None]
        never = np.iinfo(np.int64).max
        dims: list[int] = []
        for row in longest:  # sequential: each choice updates the counts of the next
            q = int(np.argmin(np.where(row, counts, never)))
            counts[q] += 1
            dims.append(q)
        return {"kind": "split", "rects": [int(m) for m in sel], "dims": dims}

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """JSON-compatible snapshot (no NaN/inf) from which ``from_state_dict`` resumes with
        identical subsequent asks."""
        n = self._n

        def opt_floats(a: np.ndarray, ok: np.ndarray) -> list[float | None]:
            return [float(v) if o else None for v, o in zip(a, ok, strict=True)]

        return {
            "version": _STATE_VERSION,
            "lower": self._lower.tolist(),
            "upper": self._upper.tolist(),
            "log_scale": self._log.tolist(),
            "eps": self._eps,
            "max_evals": self._max_evals,
            "max_iters": self._max_iters,
            "target": self._target,
            "surrogate_margin": self._margin,
            "centres": self._centres[:n].tolist(),
            "levels": self._levels[:n].tolist(),
            "values": opt_floats(self._values[:n], self._feasible[:n]),
            "feasible": self._feasible[:n].tolist(),
            "neighbour_min": opt_floats(self._neigh_min[:n], np.isfinite(self._neigh_min[:n])),
            "divisions": self._divisions.tolist(),
            "iterations": self._iterations,
            "pending": None if self._pending is None else dict(self._pending),
            "stop_reason": self._stop_reason,
            "best_index": self._best_index,
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> ModifiedDirect:
        """Rebuild an optimiser from ``state_dict()`` output (possibly via JSON)."""
        if state.get("version") != _STATE_VERSION:
            raise ValueError(
                f"version: unsupported state version {state.get('version')!r}, "
                f"expected {_STATE_VERSION}"
            )
        opt = cls(
            state["lower"],
            state["upper"],
            eps=state["eps"],
            max_evals=int(state["max_evals"]),
            max_iters=int(state["max_iters"]),
            target=state["target"],
            log_scale=state["log_scale"],
            surrogate_margin=state["surrogate_margin"],
        )
        n = len(state["centres"])
        d = opt.dim
        for key in ("levels", "values", "feasible", "neighbour_min"):
            if len(state[key]) != n:
                raise ValueError(f"{key}: expected {n} entries, got {len(state[key])}")
        opt._alloc(max(64, n))
        opt._n = n
        if n:
            centres = np.asarray(state["centres"], dtype=float)
            levels = np.asarray(state["levels"], dtype=np.int64)
            if centres.shape != (n, d) or levels.shape != (n, d):
                raise ValueError(f"centres/levels: expected shape ({n}, {d})")
            opt._centres[:n] = centres
            opt._levels[:n] = levels
            opt._minlev[:n] = levels.min(axis=1)
            opt._feasible[:n] = np.asarray(state["feasible"], dtype=bool)
            opt._values[:n] = [np.nan if v is None else float(v) for v in state["values"]]
            opt._neigh_min[:n] = [np.inf if v is None else float(v) for v in state["neighbour_min"]]
        divisions = np.asarray(state["divisions"], dtype=np.int64)
        if divisions.shape != (d,):
            raise ValueError(f"divisions: expected {d} counts, got shape {divisions.shape}")
        opt._divisions = divisions
        opt._iterations = int(state["iterations"])
        pending = state["pending"]
        if pending is not None and pending.get("kind") not in ("centre", "split"):
            raise ValueError(f"pending: unknown kind {pending.get('kind')!r}")
        opt._pending = None if pending is None else dict(pending)
        opt._stop_reason = state["stop_reason"]
        best = state["best_index"]
        opt._best_index = None if best is None else int(best)
        return opt
