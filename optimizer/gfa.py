"""GFBI feedback autotuner (GFA, seed 002 §4) from the plant FRF, and its linear twin.

One cost for a population of candidates, vectorised (seed §4-4): every violated constraint adds
``1e6 (1 + v)`` with ``v >= 0`` its normalised excess (dB, count or degrees), so several weak
violations outweigh one strong; a feasible candidate costs only the target ``~1``:

    target = mean over the engineer's bands of  S_inf(f) / |S_lin(f)|

the pseudo-sensitivity relative to the reference linear controller's sensitivity (1 = as good as
the reference; the seed's weighting by the linear sensitivity). Constraints (seed §4-2):

* stability: the reset certificate (:mod:`optimizer.feasibility.reset_angle`) — only certified
  candidates are feasible (the seed has none: its §4-4-2 relies on the bounds); for the linear
  family the Nyquist test of the loop;
* open-loop limits on the SIDF loop, ``|L_1| <= max_db`` per band (seed: -12 dB after the first
  resonance, -25 dB near Nyquist);
* control sensitivity ``|C_1 S_1| <= max_db`` (dB re 1 N/m) near Nyquist;
* pseudo-sensitivity bound ``S_inf <= 6 dB`` where the prediction is valid (``f >= f_skip``);
* resets per period: the number of grid frequencies ``>= f_skip`` with ``N_r != 2``;
* tracking (seed §4-2-5, eq. 4-21): ``S_inf <= |S_lin|`` from ``f_skip`` to ``f_track``, the
  lowest frequency where the reference's ``|S_lin|`` reaches 0 dB — the band of the move's
  tracking error, which the settling and bonding stages inherit.

``f_skip`` follows seed eq. 4-6 from ``S_skip``; ``fc`` is set inside every candidate by the
bisection (:func:`optimizer.describing.gfbi_loop.tune_fc`). Search: scipy's
``differential_evolution`` on the unit cube with the whole population per call, then a
Nelder–Mead polish from its best point (:func:`run_gfa`). The linear baseline runs the same cost,
optimiser and budget on :class:`~optimizer.families.industrial.IndustrialFamily` (no resets, the
sensitivity in place of the pseudo-sensitivity).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import differential_evolution, dual_annealing, minimize

from optimizer import unit_box
from optimizer.describing.gfbi_loop import N_PHASE, GfbiLoop, resets_of, tune_fc
from optimizer.describing.hosidf import gfore_hosidf
from optimizer.describing.pseudo_sensitivity import pseudo_sensitivity
from optimizer.direct import ModifiedDirect
from optimizer.families.gfbi import GfbiFamily
from optimizer.families.industrial import IndustrialFamily
from optimizer.feasibility.checkers import check_family
from optimizer.feasibility.low_frequency import LowFrequencyModel
from optimizer.feasibility.nyquist import nyquist_test
from optimizer.feasibility.reset_angle import (
    CERTIFIED,
    REJECTED,
    UNCERTIFIED,
    certify_gfbi,
    low_end,
)
from optimizer.feasibility.reset_plant_set import certify_gfbi_set
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.feasibility.uncertainty import PlantSet
from optimizer.frf_data import Frd

VIOLATION = 1e6
Band = tuple[float, float]
Limit = tuple[float, float, float]


def reference_linear(mass_kg: float, bandwidth_hz: float = 150.0, fi_ratio: float = 0.25):
    """Rule-of-thumb reference controller (``|C P| ~ 1`` at ``bandwidth_hz`` for a rigid
    ``mass_kg``): lead at ``f_b / 3``, lag at ``3 f_b``, integrator at ``fi_ratio f_b``,
    neutral notches (zero = pole). Parameters of :class:`GfbiFamily` without gamma, fc."""
    fb = bandwidth_hz
    kp = mass_kg * (2 * np.pi * fb) ** 2 / 3.0
    return np.array([kp, fi_ratio * fb, fb / 3.0, 3.0 * fb] + [2000.0, 0.3, 2000.0, 0.3] * 2)


@dataclass(frozen=True)
class GfaSpec:
    """Engineer-given bands and constraint values; frequencies in Hz, levels in dB.

    target_bands_hz: where the pseudo-sensitivity is minimised (use case 1 of seed 002: the
    25 Hz base-frame vibration). open_loop_limits_db: ``(f_from, f_to, max_db)`` on ``|L_1|``.
    control_sensitivity_limit_db: ``(f_from, f_to, max_db)`` on ``|C_1 S_1|`` (dB re 1 N/m),
    ``None`` = the reference linear controller's peak there + 3 dB. s_skip_db: seed eq. 4-6.
    tracking_band_hz: ``S_inf <= |S_lin|`` there (``None``: seed eq. 4-21, ``f_skip`` to the
    reference's first 0 dB crossing of ``|S_lin|``; a given band is also cut at ``f_skip``,
    below which the pseudo-sensitivity is not valid). search_factor: the box of the linear
    parameters ``kp, fi, fd, ft`` is the reference's value ``/ f .. x f``.
    """

    target_bands_hz: tuple[Band, ...] = ((15.0, 40.0),)
    pseudo_sensitivity_max_db: float = 6.0
    open_loop_limits_db: tuple[Limit, ...] = ((800.0, 3000.0, -12.0), (3000.0, 4900.0, -25.0))
    control_sensitivity_limit_db: Limit | None = None
    s_skip_db: float = -26.0
    tracking_band_hz: Band | None = None
    search_factor: float = 2.0
    gamma_box: tuple[float, float] = (-0.6, 0.9)
    n_freq: int = 100
    fc_raise_steps: int = 4


@dataclass
class GfaProblem:
    """The cost of one family on one plant; ``reference`` = the reference linear controller's
    ``[kp, fi, fd, ft, notches...]`` (the notches stay fixed, as the engineer placed them).
    ``plants``: the plant set of the measurement (issue 15); with it the stability constraint
    is the certificate for every plant of the set (:mod:`optimizer.feasibility.reset_plant_set`;
    the linear family: Nyquist for every plant), without it on the measured FRF alone."""

    family: GfbiFamily | IndustrialFamily
    plant: Frd
    reference: np.ndarray
    spec: GfaSpec = field(default_factory=GfaSpec)
    plants: PlantSet | None = None
    evaluations: int = 0
    _cert_cache: dict = field(default_factory=dict, repr=False)
    _low: LowFrequencyModel | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        fs = self.family.fs
        lin = self.family.linear if isinstance(self.family, GfbiFamily) else self.family
        fp = self.plant.frequencies_hz
        self.f_hz = np.geomspace(max(2.0, fp[0]), min(4900.0, 0.49 * fs, fp[-1]), self.spec.n_freq)
        gfbi = isinstance(self.family, GfbiFamily)
        self.loop = GfbiLoop(self.family if gfbi else GfbiFamily(fs, n_notches=lin.n_notches),
                             self.plant, self.f_hz)  # fmt: skip
        p1 = self.loop.plant_h[0]
        self.c_ref = lin.frequency_response(self.reference, self.f_hz)[0]
        self.s_ref = np.abs(1.0 / (1.0 + p1 * self.c_ref))
        below = np.flatnonzero(20 * np.log10(self.s_ref) > self.spec.s_skip_db)
        self.f_skip = float(self.f_hz[below[0]]) if below.size else float(self.f_hz[-1])
        self.valid = self.f_hz >= self.f_skip
        self.tracking_band = self.spec.tracking_band_hz or (self.f_skip, _first_0db(self))
        lo, hi = self.tracking_band
        self.in_tracking = self.valid & (self.f_hz >= lo) & (self.f_hz <= hi)
        self.in_target = np.zeros(self.f_hz.size, bool)
        for lo, hi in self.spec.target_bands_hz:
            self.in_target |= (self.f_hz >= lo) & (self.f_hz <= hi)
        if not np.any(self.in_target):
            raise ValueError("target_bands_hz: no grid frequency inside the bands")
        cs = self.spec.control_sensitivity_limit_db
        if cs is None:
            band = (self.f_hz >= 3000.0) & (self.f_hz <= 4900.0)
            peak = np.max(np.abs(self.c_ref * self.s_ref)[band]) if np.any(band) else 1.0
            cs = (3000.0, 4900.0, float(20 * np.log10(peak) + 3.0))
        self.cs_limit = cs
        # search space: kp, fi, fd, ft around the reference (+ gamma for a GFBI)
        ref4 = np.asarray(self.reference, float)[:4]
        k = self.spec.search_factor
        lo, hi = ref4 / k, ref4 * k
        lo = np.maximum(lo, lin.lower[:4])
        hi = np.minimum(hi, lin.upper[:4])
        if gfbi:
            lo = np.r_[lo, self.spec.gamma_box[0]]
            hi = np.r_[hi, self.spec.gamma_box[1]]
        self.lo, self.hi = lo, hi
        self.log = np.r_[np.ones(4, bool), np.zeros(lo.size - 4, bool)]

    @property
    def dim(self) -> int:
        return self.lo.size

    def theta(self, u: np.ndarray) -> np.ndarray:
        """Unit-cube points ``(n, dim)`` -> full family parameters (``fc`` placeholder)."""
        x = unit_box.from_unit(np.atleast_2d(u), self.lo, self.hi, self.log)
        rest = np.broadcast_to(self.reference[4:], (x.shape[0], self.reference.size - 4))
        th = np.concatenate([x[:, :4], rest], axis=1)
        if isinstance(self.family, GfbiFamily):
            th = np.concatenate([th, x[:, 4:5], np.full((x.shape[0], 1), 50.0)], axis=1)
        return th

    def designs(self, u: np.ndarray) -> np.ndarray:
        """Full parameters with ``fc`` tuned (GFBI) for unit-cube points ``(n, dim)``.

        ``fc`` is the bisection's (seed §4-1-3: the most nonlinearity with two resets per
        period above ``f_skip``), then raised by factors of 2 (up to ``fc_raise_steps``
        times) while the reset certificate fails but the base loop is stable: less
        nonlinearity, the same linear parameters — the seed has no certificate to satisfy.
        """
        th = self.theta(u)
        if not isinstance(self.family, GfbiFamily):
            return th
        th, _ = tune_fc(self.loop, th, self.f_skip)
        fam = self.family
        for _ in range(self.spec.fc_raise_steps):
            cert = self._certify(th)
            up = np.flatnonzero((cert[0] == UNCERTIFIED) & (th[:, fam.i_fc] < fam.upper[fam.i_fc]))
            if up.size == 0:
                break
            th[up] = fam.with_fc(th[up], 2.0 * th[up, fam.i_fc])
        return th

    def _certify(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(status, margin_deg) of the reset certificate, remembered per exact theta."""
        keys = [row.tobytes() for row in theta]
        todo = [i for i, k in enumerate(keys) if k not in self._cert_cache]
        if todo:
            if self.plants is not None:
                cert = certify_gfbi_set(self.family, theta[todo], self.plants)
            else:
                if self._low is None:
                    self._low = low_end(self.plant)
                cert = certify_gfbi(self.family, theta[todo], self.plant, low=self._low)
            for j, i in enumerate(todo):
                self._cert_cache[keys[i]] = (str(cert.status[j]), float(cert.margin_deg[j]))
        got = [self._cert_cache[k] for k in keys]
        return np.array([g[0] for g in got]), np.array([g[1] for g in got])

    def linear_stable(self, theta: np.ndarray) -> np.ndarray:
        """Nyquist stability ``(n,)`` of the linear family's loops: for every plant of
        :attr:`plants` when given (stability only, no margin), else on the measured FRF."""
        fam = self.family
        if self.plants is not None:
            spec = FeasibilitySpec(modulus_margin_db=None)
            return check_family(self.plant, fam, theta, spec, self.plants).feasible
        f = self.plant.frequencies_hz
        base = Frd(f, self.plant.response[None, :] * fam.frequency_response(theta, f))
        return nyquist_test(base, 2 + fam.integrators).stable

    def evaluate(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        """Prediction and constraint excesses of full parameters ``theta (n, d)``."""
        fam = self.family
        p1 = self.loop.plant_h[0]
        if isinstance(fam, GfbiFamily):
            s_n = self.loop.sensitivities(theta)
            s_inf = pseudo_sensitivity(s_n, N_PHASE)
            n_bad = np.sum((resets_of(s_n) != 2) & self.valid, axis=1).astype(float)
            c1 = fam.describing_response(theta, self.f_hz)
            status, margin = self._certify(theta)
            stab = np.where(status == CERTIFIED, 0.0, 1.0 + np.maximum(0, -margin) / 10)
            stab = np.where(status == REJECTED, 10.0, stab)
        else:
            c1 = fam.frequency_response(theta, self.f_hz)
            s_inf = np.abs(1.0 / (1.0 + p1 * c1))
            n_bad = np.zeros(theta.shape[0])
            stab = np.where(self.linear_stable(theta), 0.0, 10.0)
        l1 = p1 * c1
        s1 = 1.0 / (1.0 + l1)
        db = lambda x: 20.0 * np.log10(np.maximum(np.abs(x), 1e-300))  # noqa: E731
        s_db = db(s_inf)
        ex = {
            "stability": stab,
            "pseudo_sensitivity": _band_excess(
                s_db, self.valid, self.spec.pseudo_sensitivity_max_db
            ),
            "resets": n_bad,
        }
        ol = np.zeros(theta.shape[0])
        for lo, hi, mx in self.spec.open_loop_limits_db:
            ol += _band_excess(db(l1), (self.f_hz >= lo) & (self.f_hz <= hi), mx)
        ex["open_loop"] = ol
        lo, hi, mx = self.cs_limit
        ex["control_sensitivity"] = _band_excess(
            db(c1 * s1), (self.f_hz >= lo) & (self.f_hz <= hi), mx
        )
        ex["tracking"] = np.max(
            np.where(self.in_tracking, np.maximum(s_db - db(self.s_ref), 0.0), 0.0), axis=1
        )
        target = np.mean((s_inf / self.s_ref)[:, self.in_target], axis=1)
        return {"target": target, "s_inf": s_inf, **{f"excess_{k}": v for k, v in ex.items()}}

    def curves(self, theta: np.ndarray, harmonics: tuple[int, ...] = (1, 3, 5, 7, 9)) -> dict:
        """The seed's frequency-domain figures of one design ``theta (d,)``, for reports and
        plots (dB, on :attr:`f_hz`): the open loop's SIDF and HOSIDFs ``|L_n|`` (seed Fig.
        5-14: ``P(n w) C_post(n w) H_n(w)``, plus ``C_par`` for ``n = 1``; a linear design has
        ``L_1 = P C`` only), the pseudo-sensitivity (``|S|`` for a linear design) and the
        reference linear controller's ``|S_lin|``, and the target bands (Hz)."""
        th = np.atleast_2d(np.asarray(theta, float))
        fam = self.family
        db = lambda x: np.round(20.0 * np.log10(np.maximum(np.abs(x), 1e-300)), 2)  # noqa: E731
        out: dict = {"f_hz": np.round(self.f_hz, 3).tolist(), "bands_hz": self.spec.target_bands_hz}
        if isinstance(fam, GfbiFamily):
            p = fam.parts_response(th, self.loop.grid_hz)
            n_max = max(harmonics)
            h = gfore_hosidf(p["omega_r"], p["gamma"], 2 * np.pi * self.f_hz, n_max)
            l_n = self.loop.plant_h[None, :n_max] * p["post"][:, :n_max] * h
            l_n[:, 0] += self.loop.plant_h[None, 0] * p["par"][:, 0]
            # a harmonic at or above Nyquist is not in the loop (its plant response is 0): None
            out["open_loop_db"] = {
                str(n): [None if v < -1000 else v for v in db(l_n[0, n - 1]).tolist()]
                for n in harmonics
            }
            s = pseudo_sensitivity(self.loop.sensitivities(th), N_PHASE)[0]
        else:
            l1 = self.loop.plant_h[0] * fam.frequency_response(th, self.f_hz)[0]
            out["open_loop_db"] = {"1": db(l1).tolist()}
            s = 1.0 / (1.0 + l1)
        out["sensitivity_db"] = db(s).tolist()
        out["reference_sensitivity_db"] = db(self.s_ref).tolist()
        return out

    def cost(self, theta: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        ev = self.evaluate(theta)
        c = ev["target"].copy()
        for k, v in ev.items():
            if k.startswith("excess_"):
                c += np.where(v > 1e-9, VIOLATION * (1.0 + v), 0.0)
        self.evaluations += theta.shape[0]
        return c, ev

    def unit_cost(self, u: np.ndarray) -> np.ndarray:
        """Cost of unit-cube points ``(n, dim)``."""
        return self.cost(self.designs(u))[0]


def _first_0db(problem: GfaProblem) -> float:
    """``f_track`` (Hz, seed eq. 4-20): the lowest grid frequency at or above ``f_skip`` where
    the reference's ``|S_lin|`` reaches 0 dB (the grid's top if it never does)."""
    up = np.flatnonzero(problem.valid & (problem.s_ref >= 1.0))
    return float(problem.f_hz[up[0]]) if up.size else float(problem.f_hz[-1])


def _band_excess(level_db: np.ndarray, mask: np.ndarray, max_db: float) -> np.ndarray:
    """Largest excess (dB, >= 0) of ``level_db (n, n_f)`` over ``max_db`` where ``mask``."""
    if not np.any(mask):
        return np.zeros(level_db.shape[0])
    return np.maximum(np.max(level_db[:, mask], axis=1) - max_db, 0.0)


@dataclass(frozen=True)
class GfaResult:
    """Best design ``theta`` (full family parameters), its ``cost`` and prediction, the cost
    after the global stage, evaluations and wall time (s) per stage."""

    theta: np.ndarray
    cost: float
    global_cost: float
    evaluations: int
    wall_s: dict[str, float]
    evaluation: dict[str, np.ndarray]

    @property
    def feasible(self) -> bool:
        return self.cost < VIOLATION


GLOBAL_STAGES = ("de", "direct", "dual_annealing")


#: searched parameters of a GFBI (``kp, fi, fd, ft, gamma``): the population of every family
#: is sized for it, so the linear twin (4 parameters) gets the same budget
GFBI_DIM = 5


def population(popsize: int, dim: int) -> tuple[int, int]:
    """``(members, scipy_popsize)`` of a DE generation for ``popsize`` per GFBI parameter:
    ``popsize * GFBI_DIM`` members whatever ``dim``, rounded up to a power of two as scipy's
    Sobol init does. Sized per family (scipy's ``popsize * dim``) the linear family had half
    the GFBI's population at the jobs' former popsize 8 (32 vs 64 members)."""
    per_dim = math.ceil(popsize * GFBI_DIM / dim)
    return 1 << math.ceil(math.log2(per_dim * dim)), per_dim


def _global_stage(
    problem: GfaProblem, stage: str, maxiter: int, popsize: int, seed: int
) -> tuple[np.ndarray, float]:
    """Best unit-cube point and cost of one global stage with the budget of ``maxiter + 1``
    DE generations of :func:`population` candidates (DIRECT and dual annealing get as many
    evaluations), the same for every family."""
    members, per_dim = population(popsize, problem.dim)
    budget = (maxiter + 1) * members
    if stage == "de":
        de = differential_evolution(
            lambda x: problem.unit_cost(x.T), [(0.0, 1.0)] * problem.dim, maxiter=maxiter,
            popsize=per_dim, seed=seed, vectorized=True, updating="deferred", polish=False,
            tol=1e-4, init="sobol",
        )  # fmt: skip
        return de.x, float(de.fun)
    if stage == "direct":
        opt = ModifiedDirect(np.zeros(problem.dim), np.ones(problem.dim), max_evals=budget)
        while not opt.done:
            pts = opt.ask()
            opt.tell(problem.unit_cost(pts))
        best = opt.best
        assert best is not None
        return np.asarray(best[0]), float(best[1])
    if stage == "dual_annealing":
        da = dual_annealing(
            lambda x: float(problem.unit_cost(x[None, :])[0]), [(0.0, 1.0)] * problem.dim,
            maxfun=budget, seed=seed, no_local_search=True,
        )  # fmt: skip
        return da.x, float(da.fun)
    raise ValueError(f"global_stage: one of {GLOBAL_STAGES}, got {stage!r}")


def run_gfa(
    problem: GfaProblem,
    maxiter: int = 25,
    popsize: int = 12,
    local_evals: int = 120,
    seed: int = 0,
    global_stage: str = "de",
) -> GfaResult:
    """A global stage (default differential evolution: population :func:`population`,
    ``maxiter`` generations, whole generations per cost call; or ``"direct"`` / ``"dual_annealing"``
    with as many evaluations) then Nelder–Mead (``local_evals`` evaluations) from its best."""
    t0 = time.perf_counter()
    x0, f0 = _global_stage(problem, global_stage, maxiter, popsize, seed)
    t1 = time.perf_counter()
    loc = minimize(
        lambda x: float(problem.unit_cost(x[None, :])[0]),
        x0,
        method="Nelder-Mead",
        options={"maxfev": local_evals, "initial_simplex": _simplex(x0, 0.05), "xatol": 1e-3},
    )
    t2 = time.perf_counter()
    u = loc.x if loc.fun < f0 else x0
    theta = problem.designs(u[None, :])
    cost, ev = problem.cost(theta)
    return GfaResult(
        theta=theta[0],
        cost=float(cost[0]),
        global_cost=f0,
        evaluations=problem.evaluations,
        wall_s={"global": round(t1 - t0, 2), "local": round(t2 - t1, 2)},
        evaluation={k: v[0] for k, v in ev.items()},
    )


def _simplex(x: np.ndarray, step: float) -> np.ndarray:
    """Nelder–Mead start simplex: ``x`` and one step along every axis, inward from the edges."""
    pts = [x]
    for i in range(x.size):
        y = x.copy()
        y[i] = y[i] + step if y[i] + step <= 1.0 else y[i] - step
        pts.append(y)
    return np.array(pts)
