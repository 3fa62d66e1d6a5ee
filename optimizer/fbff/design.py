"""f1-maximising design of feedback and feedforward together on the plant FRF (seed 004 §3).

Decision variables: the feedback family's ``theta``
(:class:`~optimizer.families.cglp.CglpFamily`: linear part, optionally the CgLp and shaping
filters) and the feedforward's parameters (:class:`FfSpace`: rigid body ``a2, a3, tau``,
optionally the 2nd-order filter). For every candidate, on every FRF line up to Nyquist:

* ``|S_fb|`` from the SIDF (the seed) or the pseudo-sensitivity with HOSIDFs
  (:class:`~optimizer.describing.cglp_loop.CglpLoop`), bounded by ``s_max`` (6 dB, eq. 4);
* ``|S_fb&ff| = |S_fb| |1 - P C_ff|`` against ``W(f, f1)`` (eq. 3,
  :class:`~optimizer.fbff.bound.Bound`): the largest ``f1`` met, ``f1*``;
* stability: the reset certificate (base linear loop by the Nyquist test, H_beta angles;
  :func:`~optimizer.feasibility.cglp_certificate.certify_cglp`).

``f1`` maximised: maximise ``f1*``. ``f1`` fixed by the engineer: minimise the largest ratio
``|S_fb&ff| / W(f, f1)`` (the bound holds when it is <= 1), so the design still has a
preference inside the feasible set. Infeasible candidates get a cost above every feasible one,
graded by how far they miss (so the search is pulled back). The optimiser is scipy's
differential evolution over the unit box (log axes where the family says so), vectorised over
the population, seeded, started with the sequential design in its population.

The sequential design (feedback first, then feedforward): the feedback maximises ``f1`` of
``|S_fb|`` alone (no feedforward), then the feedforward is the FRF fit of
:mod:`~optimizer.fbff.ff_fit`; its ``f1*`` is what the simultaneous design is compared with.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import differential_evolution

from optimizer import unit_box
from optimizer.describing.cglp_loop import CglpLoop
from optimizer.families.cglp import CglpFamily
from optimizer.fbff.bound import Bound
from optimizer.fbff.feedforward import ff_response, filter_sos, rigid_gains
from optimizer.fbff.ff_fit import FfFit
from optimizer.feasibility.cglp_certificate import certify_cglp
from optimizer.frf_data import Frd

__all__ = [
    "FfSpace",
    "FbffProblem",
    "FbffDesign",
    "design_simultaneous",
    "design_sequential",
    "design_at",
]

FF_RIGID_NAMES = ("a2", "a3", "tau")
FF_FILTER_NAMES = ("fz", "zeta_z", "fp", "zeta_p")


@dataclass(frozen=True)
class FfSpace:
    """Feedforward parameters around a fit: ``a2`` (N s/m) +- ``a2_span``, ``a3`` (kg) within
    ``/ x (1 + mass_span)``, ``tau`` (s) in ``[0, 3 x`` the fit's ``]``; with ``filtered`` the
    filter's frequencies (Hz) within ``+-freq_span`` and dampings within ``/ x zeta_factor``
    of the fit's."""

    fit: FfFit
    filtered: bool
    fs: float
    mass_span: float = 0.1
    a2_span: float = 20.0
    freq_span: float = 0.15
    zeta_factor: float = 3.0

    @property
    def names(self) -> tuple[str, ...]:
        return FF_RIGID_NAMES + (FF_FILTER_NAMES if self.filtered else ())

    def box(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(lower, upper, log_scale)``."""
        f = self.fit
        tau_hi = max(3.0 * f.tau_s, 3.0 / self.fs)
        lo = [f.a2 - self.a2_span, f.a3 / (1 + self.mass_span), 0.0]
        hi = [f.a2 + self.a2_span, f.a3 * (1 + self.mass_span), tau_hi]
        log = [False, True, False]
        if self.filtered:
            fz, zz, fp, zp = f.filter_params
            lo += [fz * (1 - self.freq_span), zz / self.zeta_factor,
                   fp * (1 - self.freq_span), zp / self.zeta_factor]  # fmt: skip
            hi += [fz * (1 + self.freq_span), min(zz * self.zeta_factor, 1.0),
                   fp * (1 + self.freq_span), min(zp * self.zeta_factor, 1.0)]  # fmt: skip
            log += [True] * 4
        return np.array(lo), np.array(hi), np.array(log)

    def x_of_fit(self) -> np.ndarray:
        """The fit's own parameters (the sequential design's feedforward)."""
        f = self.fit
        x = [f.a2, f.a3, f.tau_s]
        if self.filtered:
            x += list(f.filter_params)
        lo, hi, _ = self.box()
        return np.clip(np.array(x), lo, hi)

    def gains(self, x: np.ndarray) -> np.ndarray:
        """``a1..a5`` ``(n, 5)`` of parameter rows ``x (n, d_ff)``."""
        return rigid_gains(x[:, 0], x[:, 1], x[:, 2])

    def sos(self, x: np.ndarray) -> np.ndarray | None:
        """``C_ff*`` ``(n, 1, 6)`` or None (rigid body only)."""
        if not self.filtered:
            return None
        return filter_sos(x[:, 3], x[:, 4], x[:, 5], x[:, 6], self.fs)

    def response(self, x: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        """``C_ff`` (N/m) ``(n, n_f)``."""
        return ff_response(self.gains(x), self.sos(x), f_hz, self.fs)


@dataclass
class FbffProblem:
    """Everything a candidate is judged on; see the module docstring. ``f1_fixed_hz`` None:
    maximise ``f1``. ``sensitivity``: ``"hosidf"`` (pseudo-sensitivity) or ``"sidf"``.
    ``also_certify_on``: further FRFs of the axis (e.g. the job's second identification) on
    which the certificate must hold too."""

    family: CglpFamily
    ff: FfSpace
    plant: Frd
    bound: Bound = field(default_factory=Bound)
    sensitivity: str = "hosidf"
    s_max_db: float = 6.0
    f1_fixed_hz: float | None = None
    also_certify_on: tuple[Frd, ...] = ()
    loop: CglpLoop = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.sensitivity not in ("sidf", "hosidf"):
            raise ValueError(f"sensitivity: 'sidf' or 'hosidf', got {self.sensitivity!r}")
        self.loop = CglpLoop(self.family, self.plant)
        flo, fhi, flog = self.ff.box()
        self.lower = np.r_[self.family.lower, flo]
        self.upper = np.r_[self.family.upper, fhi]
        self.log_scale = np.r_[self.family.log_scale, flog]
        self.names = (*self.family.names, *self.ff.names)

    @property
    def n_fb(self) -> int:
        return self.family.dim

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.atleast_2d(np.asarray(x, float))
        return x[:, : self.n_fb], x[:, self.n_fb :]

    def evaluate(
        self, x: np.ndarray, certify: bool = True, feedforward: bool = True
    ) -> dict[str, np.ndarray]:
        """Per candidate row of ``x (n, d)``: ``f1_hz`` (f1*), ``s_fb_peak_db``, ``ratio``
        (largest ``|S_fb&ff| / W(f, f1)`` for the fixed ``f1``, else NaN), ``stable`` (the
        certificate; True everywhere when ``certify`` is False), ``feasible``, ``cost``."""
        fb, ffx = self.split(x)
        # a row with a corner above 0.45 fs is judged on a stand-in row and marked infeasible
        valid = self.family.corner_problems(fb) == 0
        if not np.all(valid):
            fb = fb.copy()
            fam = self.family
            stand_in = np.where(fam.log_scale, np.sqrt(np.abs(fam.lower * fam.upper)), fam.lower)
            fb[~valid] = stand_in
        f = self.loop.f_hz
        s_fb = self.loop.s_fb(fb, self.sensitivity)
        if feedforward:
            ff_res = np.abs(1.0 - self.loop.p[None, :] * self.ff.response(ffx, f))
        else:
            ff_res = np.ones_like(s_fb)
        s_ff = s_fb * ff_res
        f1 = self.bound.max_f1(f, s_ff)
        peak_db = 20 * np.log10(np.max(s_fb, axis=1))
        n = fb.shape[0]
        if certify:
            stable = certify_cglp(self.family, fb, self.plant).certified
            for other in self.also_certify_on:
                stable &= certify_cglp(self.family, fb, other).certified
        else:
            stable = np.ones(n, bool)
        stable &= valid
        s_ok = peak_db <= self.s_max_db
        if self.f1_fixed_hz is None:
            ratio = np.full(n, np.nan)
            ok = s_ok & stable & (f1 > 0)
            cost = np.where(ok, -f1, 0.0)
        else:
            ratio = np.max(s_ff / self.bound.w(f, self.f1_fixed_hz)[None, :], axis=1)
            ok = s_ok & stable & (ratio <= 1.0)
            cost = np.where(s_ok & stable, ratio, 0.0)
        # infeasible: above every feasible cost (<= 0 maximising f1, ratios in the fixed mode),
        # graded by the |S_fb| excess so the search is pulled back
        base = 1.0 if self.f1_fixed_hz is None else 1e3
        penalty = base + np.maximum(peak_db - self.s_max_db, 0.0) + 10.0 * (~stable)
        cost = np.where(s_ok & stable, cost, penalty)
        return {"f1_hz": f1, "s_fb_peak_db": peak_db, "ratio": ratio, "stable": stable,
                "feasible": ok, "cost": cost, "s_fb": s_fb, "s_ff": s_ff}  # fmt: skip


@dataclass(frozen=True)
class FbffDesign:
    """A design: feedback ``theta`` (the family's), feedforward ``x_ff`` (the space's), its
    ``gains`` a1..a5 and filter ``sos``, ``f1_hz``, peak ``|S_fb|`` (dB), whether it is
    ``feasible``, evaluations and wall time of the search."""

    name: str
    theta: np.ndarray
    x_ff: np.ndarray
    gains: np.ndarray
    sos: np.ndarray | None
    f1_hz: float
    s_fb_peak_db: float
    ratio: float
    feasible: bool
    evaluations: int
    wall_s: float

    def report(self, problem: FbffProblem) -> dict[str, Any]:
        """JSON-ready account (parameters by name)."""
        return {
            "f1_hz": round(self.f1_hz, 3),
            "s_fb_peak_db": round(self.s_fb_peak_db, 3),
            "feasible": self.feasible,
            "f1_fixed_ratio": None if not np.isfinite(self.ratio) else round(self.ratio, 4),
            "theta": dict(zip(problem.family.names, map(float, self.theta), strict=True)),
            "feedforward": dict(zip(problem.ff.names, map(float, self.x_ff), strict=True)),
            "ff_gains": [float(g) for g in self.gains],
            "design_evaluations": self.evaluations,
            "design_wall_s": round(self.wall_s, 2),
        }


def design_at(problem: FbffProblem, name: str, x: np.ndarray) -> FbffDesign:
    """The design at full parameters ``x`` (feedback then feedforward), judged on the
    problem (e.g. rebuilt from a job's logged result)."""
    return _design_of(problem, name, np.asarray(x, float), 0, time.perf_counter())


def _design_of(problem: FbffProblem, name: str, x: np.ndarray, evals: int, t0: float) -> FbffDesign:
    ev = problem.evaluate(x[None, :])
    fb, ffx = problem.split(x)
    sos = problem.ff.sos(ffx)
    return FbffDesign(
        name, fb[0], ffx[0], problem.ff.gains(ffx)[0], None if sos is None else sos[0],
        float(ev["f1_hz"][0]), float(ev["s_fb_peak_db"][0]), float(ev["ratio"][0]),
        bool(ev["feasible"][0]), evals, time.perf_counter() - t0,
    )  # fmt: skip


def _search(
    cost_of: Any, lower: np.ndarray, upper: np.ndarray, log: np.ndarray, x0: np.ndarray | None,
    maxiter: int, popsize: int, seed: int,
) -> tuple[np.ndarray, int]:  # fmt: skip
    """Differential evolution on the unit box of ``(lower, upper, log)``; returns the best
    point in parameters and the number of evaluations."""
    d = lower.size
    count = [0]

    def f(u: np.ndarray) -> np.ndarray:  # u: (d, S) as scipy's vectorised call passes it
        x = unit_box.from_unit(np.clip(u.T, 0.0, 1.0), lower, upper, log)
        count[0] += x.shape[0]
        return cost_of(x)

    init: Any = "latinhypercube"
    if x0 is not None:
        starts = np.atleast_2d(np.asarray(x0, float))
        units = unit_box.to_unit(np.clip(starts, lower, upper), lower, upper, log)
        best = units[int(np.argmin(cost_of(starts)))] if len(starts) > 1 else units[0]
        rng = np.random.default_rng(seed)
        pop = rng.random((popsize * d, d))
        pop[: len(units)] = units
        # half the population near the best start point: a good basin to begin with
        near = best + 0.05 * rng.standard_normal((popsize * d // 2, d))
        pop[len(units) : len(units) + near.shape[0]] = np.clip(near, 0.0, 1.0)
        init = np.clip(pop, 0.0, 1.0)
    res = differential_evolution(
        f, [(0.0, 1.0)] * d, maxiter=maxiter, popsize=popsize, init=init, seed=seed,
        vectorized=True, updating="deferred", polish=False, tol=0.0, atol=0.0,
    )  # fmt: skip
    x = unit_box.from_unit(np.clip(res.x, 0.0, 1.0)[None, :], lower, upper, log)[0]
    return x, count[0]


def design_simultaneous(
    problem: FbffProblem, x0: np.ndarray | None = None, maxiter: int = 40, popsize: int = 8,
    seed: int = 0, name: str = "simultaneous",
) -> FbffDesign:  # fmt: skip
    """Feedback and feedforward together (module docstring); ``x0`` start points ``(k, d)``
    or one ``(d,)`` (full parameters, e.g. the sequential design's); the best feasible start
    is returned if the search finds nothing better."""
    t0 = time.perf_counter()
    x, n = _search(lambda x: problem.evaluate(x)["cost"], problem.lower, problem.upper,
                   problem.log_scale, x0, maxiter, popsize, seed)  # fmt: skip
    best = _design_of(problem, name, x, n, t0)
    for x_start in [] if x0 is None else np.atleast_2d(np.asarray(x0, float)):
        lo, hi = problem.lower, problem.upper
        start = _design_of(problem, name, np.clip(x_start, lo, hi), n, t0)
        if start.feasible and (not best.feasible or _better(problem, start, best)):
            best = start
    return best


def _better(problem: FbffProblem, a: FbffDesign, b: FbffDesign) -> bool:
    if problem.f1_fixed_hz is None:
        return a.f1_hz > b.f1_hz
    return a.ratio < b.ratio


def design_sequential(
    problem: FbffProblem, maxiter: int = 40, popsize: int = 8, seed: int = 0,
    name: str = "sequential",
) -> FbffDesign:  # fmt: skip
    """Feedback first (``f1`` of ``|S_fb|`` alone, no feedforward, same constraints), then
    the space's feedforward fit; ``f1*`` of the pair."""
    t0 = time.perf_counter()
    fam = problem.family
    ff_fit = problem.ff.x_of_fit()

    def cost(theta: np.ndarray) -> np.ndarray:
        x = np.concatenate([theta, np.broadcast_to(ff_fit, (theta.shape[0], ff_fit.size))], 1)
        return problem.evaluate(x, feedforward=False)["cost"]

    theta, n = _search(cost, fam.lower, fam.upper, fam.log_scale, None, maxiter, popsize, seed)
    return _design_of(problem, name, np.r_[theta, ff_fit], n, t0)
