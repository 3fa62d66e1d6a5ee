"""The cascaded settling-time tuner (seed 000 Algorithm 2, DESIGN.md §5.4).

Outer loop: bisection on ``tau`` (samples after the end of motion ``t_m``) in
``[tau_lo, tau_hi]`` down to ``tau_tol`` samples. Inner loop, for each ``tau``: a
:class:`~optimizer.direct.ModifiedDirect` run minimises
``J(tau, theta) = max over moves and repetitions of max_{t in [t_m + tau, T]} |e(t)|`` (m) and
stops early once ``J* <= e_b``. ``J* <= e_b`` → the bound is reachable at ``tau``: ``tau_hi = tau``;
otherwise ``tau_lo = tau``.

Every candidate goes through the FRF feasibility check first (vectorised over the batch; by default
Nyquist + robustness, :func:`optimizer.feasibility.checkers.lti_checker`; pluggable, e.g. the HIGS
circle certificate :func:`~optimizer.feasibility.checkers.higs_checker`); an infeasible one gets
DIRECT's surrogate and never reaches the axis.
One experiment yields the whole trace, so the profile ``J(tau, theta)`` for every ``tau`` is kept
per measured ``theta`` (keyed by the exact bytes of the float64 parameter vector): a point
asked again — the centre and the first trisections of every new DIRECT run are the same points —
is answered from this cache without an experiment. Before a new ``tau`` is searched, a cached
``theta`` with ``J(tau, theta) <= e_b`` already proves ``J*(tau) <= e_b`` (``J*`` is a minimum),
so that step costs no experiment at all. A tripped or rejected experiment counts as infeasible.

The stored profiles also steer the bisection (``tau_probe_ratio``):

- after every step ``tau_hi`` drops to the smallest ``tau`` at which a measured trace already has
  ``J(tau, theta) <= e_b`` (a proof by measurement, like the cache step above), so a DIRECT run
  that reached its ``tau`` early with a trace settled long before it is not followed by probes of
  ``tau`` the cache already answers;
- the next ``tau`` is the bisection midpoint unless the best measured ``J`` there is more than
  ``tau_probe_ratio * e_b``: then the probe moves up to the smallest ``tau`` whose best measured
  ``J`` is within that ratio. Far below every trace measured so far a DIRECT run almost surely
  spends its whole per-tau budget and only raises ``tau_lo``; the probe still lies strictly
  inside ``(tau_lo, tau_hi)``, so the interval shrinks every step. ``inf`` = plain bisection
  (the default: on wb-ref the good settling region is narrow, and probing only where earlier
  traces were close to the bound kept the search away from it).

Inner search (``inner``): seed 000's modified DIRECT (``"direct"``, the default of the config)
or the model-based level of issue 18 (``"model"``, :meth:`SettlingTuner.search_model`, what
the ``pid`` family's plan uses): a Gaussian process of ``log J(tau, theta)`` fitted to every
trace proposes the certified candidate most likely to reach ``e_b`` inside a trust region
around the level's best trace, and the level ends as ``converged`` once that region has
collapsed — a decided outcome after ~20 experiments, where a DIRECT level spends its budget.

A level that did not reach ``e_b`` proves nothing (budget, or a model's judgement), so when a
trace measured later reaches ``e_b`` at or below ``tau_lo``, ``tau_hi`` drops to it and
``tau_lo`` falls back to the highest failed level below it (before issue 18 such a trace was
ignored until the interval had converged, and the tuner then restarted from ``tau_lo = 0``).
``tau_rel_tol`` ends the job once the interval is within that fraction of ``tau_hi``.

A ``tau`` whose DIRECT run only ran out of a budget (experiments per tau, DIRECT evaluations or
iterations) is not proven unreachable. When the
interval has converged onto such a ``tau_lo`` (``retry_starved_tau``), DIRECT runs there again with
one more of each budget: being deterministic it asks the earlier points first, which the cache
answers, so the rerun continues the earlier search instead of repeating it.

The result is the measured controller with the smallest worst-case settling time
(:func:`optimizer.metrics.worst_settling_time`, the quantity of interest) among all measured
ones; the bisection only steers the search.

Budgets: ``max_experiments`` in total, ``max_experiments_per_tau`` per inner run (a run out of it
counts as ``J* > e_b``), ``max_wall_s``. Determinism: with the same FRF, family, config and a
deterministic axis, the same sequence of experiment ids and controllers is asked.

Resume (replay, not a state snapshot): run a fresh tuner with the same inputs against
:class:`optimizer.experiment_client.ReplayingClient` holding the logged experiment results in
order; it reproduces the state reached and continues live. (The wall-time budget is the only
non-deterministic stop; a run resumed after it stopped simply continues.)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.special import ndtr

from hal.messages import ExperimentRequest, ExperimentResult, SafetyLimits, TrajectoryMsg
from optimizer import metrics, unit_box
from optimizer.direct import STOP_MAX_EVALS, STOP_MAX_ITERS, ModifiedDirect
from optimizer.experiment_client import ExperimentClient, to_controller_msg
from optimizer.feasibility.checkers import Checker, Verdicts, lti_checker
from optimizer.feasibility.nyquist import COARSE_GRID, grid_spacing
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd

__all__ = ["TunerConfig", "TunerCallbacks", "Measurement", "TunerResult", "SettlingTuner"]


def _noop(*_: Any) -> None:
    return None


@dataclass(frozen=True)
class TunerConfig:
    """Settings of one tuning job.

    e_b_m: error bound (m). tau_lo / tau_hi / tau_tol: bisection interval and tolerance in
    samples after ``t_m``; ``tau_hi=None`` = dwell length - 1 (the last sample of the window).
    ff_gains: feedforward a1..a5 applied to every candidate (e.g. ``[0, 0, m, 0, 0]``).
    repetitions, seed, noise, limits: passed to every experiment (seed + experiment index).
    direct_*: the inner DIRECT's budgets and epsilon (seed 000: N = M = 5000).
    tau_hi_from_cache: lower ``tau_hi`` to the smallest ``tau`` a measured trace proves.
    retry_starved_tau: once the interval has converged onto a ``tau_lo`` whose DIRECT run only ran
    out of budget, rerun it there with one more per-tau budget (its earlier points come from
    the cache), until it reaches ``e_b`` or the total budget ends.
    tau_probe_ratio: how far above ``e_b`` the best measured ``J(tau)`` may be at a probed ``tau``
    (dimensionless, >= 1; ``inf`` = plain bisection); see the module docstring.
    tau_probe_step: when no trace is within ``tau_probe_ratio`` of the bound below ``tau_hi``,
    probe this fraction of ``tau_hi`` below it instead of the midpoint (0 = the midpoint).
    inner: the search inside a tau level: ``"model"`` (a Gaussian process of ``log J(tau, .)``
    fitted to every measured trace proposes the candidate most likely to reach ``e_b``; the
    level ends once no candidate is likely to, see :meth:`SettlingTuner.search_model`) or
    ``"direct"`` (seed 000's modified DIRECT).
    model_initial: space-filling experiments before the first model fit (``"model"`` only).
    model_trust_region / model_trust_region_min / model_failures: the ``"model"`` level's trust
    region: initial and smallest side (fractions of the unit cube) and the experiments without
    improvement that halve it (see :meth:`SettlingTuner.search_model`).
    model_face_reach: the trust region's candidates also include copies of some of its points
    with one coordinate moved onto the box face nearer to the region's centre, for every
    coordinate whose centre lies within this distance of that face (a fraction of the unit
    cube; 0 = none): the settling optimum of a tuning box often lies on a face (wb-ref's fast
    loops have the low-pass ratio at its upper bound), which a region around a prior design
    inside the box does not reach.
    model_restarts / model_restarts_per_level: trust regions that collapsed without reaching
    ``e_b`` restart elsewhere this many times a job / a level; with restarts left, a failed
    level below a converged interval is rerun once, starting with a restart.
    confirm_top / confirm_repeats: once the search ends, the ``confirm_top`` measured
    controllers that settled soonest (inside the window) are measured ``confirm_repeats``
    more times each (new experiments: other noise), soonest first and only while one could
    still beat the best confirmed; the result is the controller whose worst measurement is
    the smallest, with that worst as its settling time (0 = no confirmation). Once a
    controller has settled, the search leaves ``confirm_top x confirm_repeats`` experiments of
    ``max_experiments`` for them (at most a fifth of it; before that the search may use them:
    there is nothing to confirm). A loop whose error tail ripples just under the bound
    settles a ripple later in another noise realisation: a wb-ref loop measured 12.16 ms in 5
    of 12 realisations and 25.3-25.5 ms in the other 7 (README, issue 18).
    tau_rel_tol: the job stops once the bisection interval is within this fraction of
    ``tau_hi`` (the settling time cannot improve by more; ``tau_tol`` is the absolute floor),
    and a level that only ran out of budget is not retried then.
    """

    e_b_m: float = 1e-6
    tau_lo: int = 0
    tau_hi: int | None = None
    tau_tol: int = 1
    max_experiments: int = 1500
    max_experiments_per_tau: int = 400
    max_wall_s: float = math.inf
    direct_max_evals: int = 5000
    direct_max_iters: int = 5000
    direct_eps: float = 1e-4
    tau_probe_ratio: float = math.inf
    tau_probe_step: float = 0.0
    tau_hi_from_cache: bool = True
    retry_starved_tau: bool = True
    inner: str = "direct"
    model_initial: int = 10
    model_trust_region: float = 0.2
    model_trust_region_min: float = 0.01
    model_failures: int = 4
    model_face_reach: float = 0.0
    confirm_top: int = 0
    confirm_repeats: int = 1
    model_restarts: int = 0
    model_restarts_per_level: int = 1
    tau_rel_tol: float = 0.0
    ff_gains: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    repetitions: int = 1
    seed: int = 0
    noise: bool = True
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    job_id: str = "tune"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.e_b_m) and self.e_b_m > 0):
            raise ValueError(f"e_b_m: must be finite and > 0 m, got {self.e_b_m}")
        if self.tau_lo < 0:
            raise ValueError(f"tau_lo: must be >= 0 samples, got {self.tau_lo}")
        if self.tau_hi is not None and self.tau_hi <= self.tau_lo:
            raise ValueError(f"tau_hi: must be > tau_lo = {self.tau_lo}, got {self.tau_hi}")
        if self.tau_tol < 1:
            raise ValueError(f"tau_tol: must be >= 1 sample, got {self.tau_tol}")
        for name in ("max_experiments", "max_experiments_per_tau", "direct_max_evals"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1")
        if not self.max_wall_s > 0:
            raise ValueError(f"max_wall_s: must be > 0 s, got {self.max_wall_s}")
        if not 0.0 <= self.tau_probe_step < 1.0:
            raise ValueError(f"tau_probe_step: must be in [0, 1), got {self.tau_probe_step}")
        if not self.tau_probe_ratio >= 1.0:
            raise ValueError(f"tau_probe_ratio: must be >= 1, got {self.tau_probe_ratio}")
        if self.inner not in ("model", "direct"):
            raise ValueError(f"inner: expected 'model' or 'direct', got {self.inner!r}")
        if self.model_initial < 2:
            raise ValueError(f"model_initial: must be >= 2 experiments, got {self.model_initial}")
        if not 0.0 < self.model_trust_region_min < self.model_trust_region <= 1.0:
            raise ValueError(
                "model_trust_region / model_trust_region_min: expected 0 < min < initial <= 1, "
                f"got {self.model_trust_region_min} / {self.model_trust_region}"
            )
        if not 0.0 <= self.model_face_reach <= 0.5:
            raise ValueError(
                "model_face_reach: must be in [0, 0.5] of the unit cube, got "
                f"{self.model_face_reach}"
            )
        if self.model_failures < 1:
            raise ValueError(f"model_failures: must be >= 1, got {self.model_failures}")
        for name in ("model_restarts", "model_restarts_per_level", "confirm_top"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.confirm_repeats < 1:
            raise ValueError(f"confirm_repeats: must be >= 1, got {self.confirm_repeats}")
        if not 0.0 <= self.tau_rel_tol < 1.0:
            raise ValueError(f"tau_rel_tol: must be in [0, 1), got {self.tau_rel_tol}")
        if len(self.ff_gains) != 5:
            raise ValueError("ff_gains: expected 5 gains a1..a5")


@dataclass
class TunerCallbacks:
    """Hooks for the job runner (log, stream); each gets one dict. Exceptions propagate.

    on_feasibility: after each feasibility check of a batch (``theta``, ``feasible``, ``reasons``,
    ``status``: the checker's per-candidate labels or ``None``).
    on_experiment: after each experiment (``request``, ``result``, ``measurement``).
    on_iteration: after each DIRECT batch is told (``tau``, ``j_best``, counts).
    on_tau_step: after each bisection decision (``tau``, ``j_star``, ``decision``, interval).
    """

    on_feasibility: Callable[[dict], None] = _noop
    on_experiment: Callable[[dict], None] = _noop
    on_iteration: Callable[[dict], None] = _noop
    on_tau_step: Callable[[dict], None] = _noop


@dataclass(frozen=True)
class Measurement:
    """What one experiment of ``theta`` says: ``j_profile[tau]`` (m) for tau = 0..window - 1,
    the worst-case settling time (s), status. ``j_profile`` is ``inf`` when not ``ok``."""

    theta: np.ndarray
    experiment_id: str
    status: str
    j_profile: np.ndarray
    settling_time_s: float

    def j(self, tau: int) -> float:
        return float(self.j_profile[min(tau, self.j_profile.size - 1)])

    def settled(self, e_b_m: float) -> bool:
        """Every move inside ``e_b_m`` (m) before the window's end (the profile is the peak
        from tau on, so its last value is the latest)."""
        return bool(self.j_profile[-1] <= e_b_m)


@dataclass
class TunerResult:
    """Outcome: best measured controller by worst-case settling time, and the bisection's.

    feasibility_checks: distinct candidates checked on the FRF; infeasible: of which rejected
    there (no experiment); rejections / trips: experiments the axis refused / that tripped;
    status_counts: distinct candidates per checker label (empty for the LTI check).
    priors_measured: prior designs measured before the first level (each one experiment).
    settling_times_s: the search's experiments' worst-case settling times (s), in order.
    confirmations: per confirmed controller ``theta`` and the ``settling_times_s`` of its
    search experiment and its repeats (``TunerConfig.confirm_top``); ``settling_time_s`` is
    then the chosen one's worst.
    """

    theta: np.ndarray | None
    settling_time_s: float
    tau_samples: int | None
    tau_interval: tuple[int, int]
    experiments: int
    feasibility_checks: int
    infeasible: int
    rejections: int
    trips: int
    cache_hits: int
    wall_s: float
    stop_reason: str
    history: list[dict]
    status_counts: dict[str, int] = field(default_factory=dict)
    settling_times_s: list[float] = field(default_factory=list)
    priors_measured: int = 0
    confirmations: list[dict] = field(default_factory=list)


# inner stops that say "not found within the budget", not "converged without reaching e_b"
_STARVED = ("max_experiments_per_tau", STOP_MAX_EVALS, STOP_MAX_ITERS)

# the model-based level search (search_model): global candidates and the candidates screened
# per call, points the hyperparameters are fitted to (the lowest J: the fit costs O(n^3 d)) and
# how often they are refitted. Ordered candidates are screened (the checker's cheap sound
# rejections) in calls of 32, 64, 128, 128 ..., since a call has a fixed cost: the first
# feasible lies anywhere from the first few to ~250 deep (median 127 and 158 on wb-ref and
# wb-003: the model's favourites lie past the certified set's edge; from 8 up, five calls
# reached the median, from 32 three, ~15 % less screen CPU), and a trust region with none
# costs a few large calls instead of many small ones; the rows the screen leaves get the full
# check one by one, in order, until one passes (about one per experiment; the same verdicts
# and experiments either way)
_POOL_SIZE = 4096
_CERTIFY_FIRST = 32
_CERTIFY_MAX = 128
# trust region: uniform and Gaussian candidates per experiment, largest side (unit cube), the
# improving experiments in a row that double it, the relative decrease of J that counts
_TR_UNIFORM = 256
_TR_GAUSSIAN = 64
# points of each kind (uniform, Gaussian) copied onto a box face (``model_face_reach``)
_TR_FACE = 64
_TR_MAX = 0.8
_TR_WINS = 3
_IMPROVEMENT = 1e-3
_FIT_POINTS = 120
_REFIT_EVERY = 10
# log J of a trace that is exactly zero after tau (the bound's floor is far above it)
_J_FLOOR_M = 1e-12


def _refit_posterior(gp: Any, x: np.ndarray, y: np.ndarray) -> Any:
    """The posterior of ``gp``'s hyperparameters conditioned on all of ``(x, y)``."""
    from optimizer.gaussian_process import condition

    return condition(gp, x, y)


def _prior_rows(priors: np.ndarray | None, d: int) -> np.ndarray:
    """``priors`` as ``(k, d)`` finite rows (one vector: one row; None or empty: none)."""
    p = np.empty((0, d)) if priors is None else np.asarray(priors, float)
    if p.size == 0:
        return np.empty((0, d))
    p = p[None, :] if p.ndim == 1 else p
    if p.ndim != 2 or p.shape[1] != d or not np.all(np.isfinite(p)):
        raise ValueError(f"priors: expected finite rows of {d} parameters, got shape {p.shape}")
    return p


class _BudgetExhausted(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class SettlingTuner:
    """Cascaded ESC tuner of one controller family on one axis.

    family: a :class:`~optimizer.families.base.ControllerFamily` (its ``lower``/``upper``/
    ``log_scale`` define DIRECT's box). plant: measured FRF ``u -> y`` (m/N) on which the
    feasibility check runs. trajectory: the motion task of every experiment.
    checker: ``checker(plant, family, thetas) -> Verdicts`` (see
    :mod:`optimizer.feasibility.checkers`); default ``lti_checker(spec)``.
    priors: designs already known for this axis, ``(k, d)`` in ``family``'s coordinates (e.g.
    the FRF-only baselines' controllers): :meth:`run` measures each that lies in the box and
    passes the certificate before the first level, so the cascade starts from them (they
    are traces like any other: cache, ``tau_hi``, the model's data, a region's centre).
    """

    def __init__(
        self,
        client: ExperimentClient,
        family: Any,
        plant: Frd,
        trajectory: TrajectoryMsg,
        spec: FeasibilitySpec | None = None,
        config: TunerConfig | None = None,
        callbacks: TunerCallbacks | None = None,
        checker: Checker | None = None,
        priors: np.ndarray | None = None,
    ) -> None:
        self.client = client
        self.family = family
        self.plant = plant
        self.trajectory = trajectory
        self.spec = spec or FeasibilitySpec()
        self.config = config or TunerConfig()
        self.callbacks = callbacks or TunerCallbacks()
        self.checker = checker or lti_checker(self.spec)
        fs = float(family.fs)
        dwell = min(m.dwell_s for m in trajectory.moves)
        self.window = max(int(round(dwell * fs)), 1)
        self.tau_hi = self.window - 1 if self.config.tau_hi is None else int(self.config.tau_hi)
        if self.tau_hi > self.window - 1:
            raise ValueError(
                f"tau_hi: {self.tau_hi} samples is past the shortest dwell ({self.window} samples)"
            )
        if self.tau_hi <= self.config.tau_lo:
            raise ValueError(f"tau_hi: {self.tau_hi} must be > tau_lo = {self.config.tau_lo}")
        self.priors = _prior_rows(priors, len(family.lower))
        self.measured: dict[bytes, Measurement] = {}
        self.order: list[bytes] = []
        self._feasible_cache: dict[bytes, bool] = {}
        # checker label -> distinct candidates (e.g. certified / uncertified / rejected)
        self.status_counts: dict[str, int] = {}
        self.experiments = 0
        # experiments the search leaves for the confirmation (TunerConfig.confirm_top)
        cfg = self.config
        self._reserved = min(cfg.confirm_top * cfg.confirm_repeats, cfg.max_experiments // 5)
        self.confirmations: list[dict] = []
        self._settled_any = False
        self.feasibility_checks = 0
        self.infeasible = 0
        self.rejections = 0
        self.trips = 0
        self.cache_hits = 0
        self.history: list[dict] = []
        # measure() outside run() (a general-purpose tuner's objective) checks max_wall_s too
        self._t0 = time.perf_counter()
        self._pool_unit: np.ndarray | None = None
        self._gp: Any = None
        self._gp_fitted_at = 0
        self._gp_tau = -1
        # (centre in the unit cube, tau) of every model trust region that collapsed at tau
        # without reaching e_b; restarts of search_model keep away from them
        self.converged_regions: list[tuple[np.ndarray, int]] = []
        self.restarts = 0
        self.priors_measured = 0

    # ------------------------------------------------------------------ evaluation
    @staticmethod
    def key(theta: np.ndarray) -> bytes:
        """Cache key: the exact bytes of the float64 parameter vector."""
        return np.ascontiguousarray(theta, dtype=np.float64).tobytes()

    def feasible(self, thetas: np.ndarray, screened: bool = False) -> np.ndarray:
        """FRF feasibility of a batch ``(n, d)``; verdicts cached by :meth:`key`. screened: the
        rows passed the checker's screen already (:meth:`_undecided`), so only its full check
        runs on them."""
        keys = [self.key(t) for t in thetas]
        todo = [i for i, k in enumerate(keys) if k not in self._feasible_cache]
        if todo:
            check = getattr(self.checker, "screened", self.checker) if screened else self.checker
            v = check(self.plant, self.family, thetas[todo])
            self._record(thetas[todo], [keys[i] for i in todo], v)
        return np.array([self._feasible_cache[k] for k in keys], dtype=bool)

    def _record(self, batch: np.ndarray, keys: list[bytes], v: Verdicts) -> None:
        """Cache, count and report the checker's verdicts on ``batch``."""
        feasible = np.asarray(v.feasible, dtype=bool)
        if feasible.shape != (len(keys),):
            raise ValueError(f"checker: expected {len(keys)} verdicts, got {feasible.shape}")
        self.feasibility_checks += len(keys)
        self.infeasible += int(np.count_nonzero(~feasible))
        for j, k in enumerate(keys):
            self._feasible_cache[k] = bool(feasible[j])
            if v.status is not None:
                st = str(v.status[j])
                self.status_counts[st] = self.status_counts.get(st, 0) + 1
        self.callbacks.on_feasibility(
            {"theta": batch, "feasible": feasible.copy(), "reasons": v.reasons,
             "status": None if v.status is None else np.asarray(v.status).copy()}
        )  # fmt: skip

    def _undecided(self, thetas: np.ndarray) -> np.ndarray:
        """Rows of ``thetas`` not known to be infeasible, in order: the cached verdicts, and
        for the others the checker's screen when it has one (:class:`~optimizer.feasibility.
        checkers.ScreenedChecker`; its rejections are the checker's verdicts: cached, counted
        and reported), else the checker itself."""
        screen = getattr(self.checker, "screen", None)
        if screen is None:
            return np.flatnonzero(self.feasible(thetas))
        keys = [self.key(t) for t in thetas]
        todo = [i for i, k in enumerate(keys) if k not in self._feasible_cache]
        if todo:
            v = screen(self.plant, self.family, thetas[todo])
            out = np.flatnonzero(~np.asarray(v.feasible, dtype=bool))
            if out.size:
                reasons = [v.reasons[j] for j in out]
                status = None if v.status is None else np.asarray(v.status)[out]
                rejected = Verdicts(np.zeros(out.size, dtype=bool), reasons, status)
                self._record(thetas[todo][out], [keys[todo[j]] for j in out], rejected)
        return np.array([i for i, k in enumerate(keys) if self._feasible_cache.get(k, True)], int)

    def _check_budget(self) -> None:
        # until a controller has settled there is nothing to confirm: the reserve is the search's
        reserved = self._reserved if self._settled_any else 0
        if self.experiments >= self.config.max_experiments - reserved:
            raise _BudgetExhausted("max_experiments")
        if time.perf_counter() - self._t0 >= self.config.max_wall_s:
            raise _BudgetExhausted("max_wall_s")

    def measure(self, theta: np.ndarray) -> Measurement:
        """The cached measurement of ``theta`` or one new experiment (budget permitting).

        Raises ``ValueError`` for a ``theta`` the feasibility check rejects: no path puts an
        unchecked controller on the axis (the search only asks for feasible points anyway)."""
        k = self.key(theta)
        hit = self.measured.get(k)
        if hit is not None:
            self.cache_hits += 1
            return hit
        if not self.feasible(np.asarray(theta, float)[None, :])[0]:
            raise ValueError("theta: rejected by the FRF feasibility check, not run on the axis")
        m = self._experiment(theta)
        self.measured[k] = m
        self.order.append(k)
        return m

    def _experiment(self, theta: np.ndarray) -> Measurement:
        """One new experiment of a certified ``theta`` (budget permitting), reported."""
        self._check_budget()
        cfg = self.config
        index = self.experiments
        desc = self.family.to_description(np.asarray(theta, float))
        req = ExperimentRequest(
            experiment_id=f"{cfg.job_id}-e{index:05d}",
            controller=to_controller_msg(desc, np.asarray(cfg.ff_gains, float)),
            trajectory=self.trajectory,
            repetitions=cfg.repetitions,
            channels=["r", "e", "u"],
            limits=cfg.limits,
            seed=cfg.seed + index,
            noise=cfg.noise,
        )
        result = self.client.run_experiment(req)
        self.experiments += 1
        m = self._measurement(np.array(theta, float), result)
        self._settled_any = self._settled_any or m.settled(cfg.e_b_m)
        self.callbacks.on_experiment({"request": req, "result": result, "measurement": m})
        return m

    def confirm(self) -> None:
        """The confirmation experiments of ``TunerConfig.confirm_top`` (none at 0; recorded in
        :attr:`confirmations`, read by :meth:`best_measured`); the search's reserve is theirs."""
        cfg = self.config
        self._reserved = 0
        # a move still outside the bound at the window's end has no settling time to confirm
        ranked = sorted(
            (k for k in self.order if self.measured[k].settled(cfg.e_b_m)),
            key=lambda k: self.measured[k].settling_time_s,
        )[: cfg.confirm_top]
        best = math.inf
        for k in ranked:
            first = self.measured[k]
            if first.settling_time_s >= best:
                break  # its worst is at least this: it cannot beat the best confirmed
            times = [first.settling_time_s]
            for _ in range(cfg.confirm_repeats):
                try:
                    times.append(self._experiment(first.theta).settling_time_s)
                except _BudgetExhausted:
                    break
            if len(times) > 1:  # a controller without a repeat is not confirmed
                self.confirmations.append({"theta": first.theta, "settling_times_s": times})
                best = min(best, max(times))
            if len(times) <= cfg.confirm_repeats:
                break  # the budget ran out

    def _measurement(self, theta: np.ndarray, result: ExperimentResult) -> Measurement:
        if result.status != "ok" or result.e.size == 0 or not np.all(np.isfinite(result.e)):
            if result.status == "rejected":
                self.rejections += 1
            else:
                self.trips += 1
            prof = np.full(self.window, np.inf)
            return Measurement(theta, result.experiment_id, result.status, prof, math.inf)
        taus = np.arange(self.window)
        prof = metrics.peak_after(result.e, result.segments, taus)
        ts = metrics.worst_settling_time(result.e, result.fs_hz, result.segments, self.config.e_b_m)
        return Measurement(theta, result.experiment_id, "ok", prof, float(ts))

    # ------------------------------------------------------------------ inner loop
    def search(self, tau: int, budget: int | None = None) -> tuple[float, np.ndarray | None, str]:
        """Minimise ``J(tau, .)`` with modified DIRECT; returns ``(J*, theta*, stop reason)``.

        budget: new experiments this run may use (default ``max_experiments_per_tau``); points
        measured before are free, so a rerun at the same ``tau`` replays the earlier run from
        the cache and continues where it stopped.
        """
        fam = self.family
        cfg = self.config
        budget = cfg.max_experiments_per_tau if budget is None else int(budget)
        # DIRECT's own budgets grow with the experiment budget, so a rerun gets further too
        scale = max(1, budget // cfg.max_experiments_per_tau)
        opt = ModifiedDirect(
            fam.lower, fam.upper, eps=cfg.direct_eps, max_evals=scale * cfg.direct_max_evals,
            max_iters=scale * cfg.direct_max_iters, target=cfg.e_b_m, log_scale=fam.log_scale,
        )  # fmt: skip
        start = self.experiments
        while not opt.done:
            pts = opt.ask()
            if pts.shape[0] == 0:
                break
            feas = self.feasible(pts)
            vals = np.full(pts.shape[0], np.nan)
            for i in np.flatnonzero(feas):
                if self.experiments - start >= budget and (self.key(pts[i]) not in self.measured):
                    best = opt.best
                    j_best = math.inf if best is None else best[1]
                    return j_best, None if best is None else best[0], "max_experiments_per_tau"
                m = self.measure(pts[i])
                if m.status == "ok":
                    vals[i] = m.j(tau)
                else:
                    feas[i] = False
            opt.tell(vals, feas)
            best = opt.best
            self.callbacks.on_iteration(
                {
                    "tau": tau, "iteration": opt.n_iters, "evals": opt.n_evals,
                    "j_best": None if best is None else best[1],
                    "experiments": self.experiments, "feasible_in_batch": int(feas.sum()),
                    "batch": int(pts.shape[0]),
                }
            )  # fmt: skip
        best = opt.best
        if best is None:
            return math.inf, None, opt.stop_reason or "empty"
        return best[1], best[0], opt.stop_reason or "empty"

    # ------------------------------------------------------------------ model-based level
    def _unit(self, theta: np.ndarray) -> np.ndarray:
        fam = self.family
        return unit_box.to_unit(theta, fam.lower, fam.upper, np.asarray(fam.log_scale, bool))

    def _theta(self, unit: np.ndarray) -> np.ndarray:
        fam = self.family
        return unit_box.from_unit(unit, fam.lower, fam.upper, np.asarray(fam.log_scale, bool))

    def _pool(self) -> np.ndarray:
        """The global candidates (unit cube): the points of a scrambled Sobol sequence over the
        box seeded by the job's seed, in sequence order. Not certified here: every use takes
        the first certified point of an ordering (:meth:`_first_feasible`), which is the first
        point of the certified pool in that ordering, so only the points a search reaches are
        checked (certifying all 4096 was ~30 % of a 60-experiment job's CPU)."""
        if self._pool_unit is None:
            from scipy.stats import qmc

            d = len(self.family.lower)
            self._pool_unit = qmc.Sobol(d, scramble=True, seed=self.config.seed).random(_POOL_SIZE)
        return self._pool_unit

    def _first_feasible(self, thetas: np.ndarray, skip_measured: bool = True) -> int | None:
        """Index of the first feasible, not yet measured row of ``thetas`` (screened in growing
        chunks, in order, and the rows the screen leaves certified one by one in order, so only
        what is needed is checked and logged; the same row whatever is checked on the way)."""
        s, size = 0, _CERTIFY_FIRST
        while s < thetas.shape[0]:
            chunk = thetas[s : s + size]
            for i in self._undecided(chunk):
                if skip_measured and self.key(chunk[i]) in self.measured:
                    continue
                if self.feasible(chunk[i : i + 1], screened=True)[0]:
                    return s + int(i)
            s, size = s + size, min(2 * size, _CERTIFY_MAX)
        return None

    def _model_data(self, tau: int) -> tuple[np.ndarray, np.ndarray, list[bytes]]:
        """Unit-cube points and ``log J(tau)`` (log m) of every ``ok`` measurement."""
        keys = [k for k in self.order if self.measured[k].status == "ok"]
        if not keys:
            return np.empty((0, len(self.family.lower))), np.empty(0), keys
        x = self._unit(np.array([self.measured[k].theta for k in keys]))
        j = np.array([self.measured[k].j(tau) for k in keys])
        return x, np.log(np.maximum(j, _J_FLOOR_M)), keys

    @staticmethod
    def _model_target(y: np.ndarray) -> np.ndarray:
        """``log J`` clipped at its median: the model is wanted where ``J`` is low, and the
        far-off traces (loops that settle late) would otherwise set its scale."""
        return np.minimum(y, np.median(y))

    def _trust_candidates(self, centre: np.ndarray, side: float) -> np.ndarray:
        """Candidates (unit cube) in the trust region, the box of ``side`` around ``centre``
        clipped to the cube: uniform points and Gaussian perturbations of the centre; the
        generator is seeded by the job's seed and the experiment count (deterministic)."""
        rng = np.random.default_rng([self.config.seed, self.experiments])
        d = centre.size
        lo = np.clip(centre - side / 2.0, 0.0, 1.0)
        hi = np.clip(centre + side / 2.0, 0.0, 1.0)
        box = lo + (hi - lo) * rng.random((_TR_UNIFORM, d))
        near = centre + (side / 4.0) * rng.standard_normal((_TR_GAUSSIAN, d))
        pool = self._pool()
        inside = pool[np.all(np.abs(pool - centre) <= side / 2.0, axis=1)]
        faces = self._face_copies(centre, np.concatenate([box[:_TR_FACE], near[:_TR_FACE]]), rng)
        return np.clip(np.concatenate([inside, box, near, faces]), 0.0, 1.0)

    def _face_copies(
        self, centre: np.ndarray, points: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """``points`` (unit cube) each with one random coordinate moved onto the face nearer to
        ``centre``; only the copies whose coordinate's face lies within ``model_face_reach``
        of the centre are kept (none at reach 0)."""
        reach = self.config.model_face_reach
        if reach <= 0.0 or points.shape[0] == 0:
            return np.empty((0, centre.size))
        k = rng.integers(0, centre.size, points.shape[0])
        face = np.where(centre[k] >= 0.5, 1.0, 0.0)
        keep = np.abs(centre[k] - face) <= reach
        out = points[keep].copy()
        out[np.arange(out.shape[0]), k[keep]] = face[keep]
        return out

    def search_model(
        self, tau: int, budget: int | None = None, restart: bool = False
    ) -> tuple[float, np.ndarray | None, str]:
        """Minimise ``J(tau, .)`` by a surrogate in a trust region; returns ``(J*, theta*,
        stop reason)``.

        Every measured trace gives ``J(tau, theta)`` at every ``tau``, so a level starts with
        all experiments so far: a Gaussian process of ``log J(tau, theta)`` over the unit cube
        (:mod:`optimizer.gaussian_process`) is fitted to them, and the next experiment is the
        candidate with the highest probability of ``J <= e_b`` that passes the certificate
        (candidates are certified in that order: a rejected one costs a check, no experiment).
        Candidates lie in a trust region around the level's best trace (TuRBO, Eriksson et al.
        2019): a box of side ``model_trust_region`` of the unit cube, doubled after 3 improving
        experiments in a row, halved after ``model_failures`` experiments without improvement;
        with ``model_face_reach`` some of its candidates are copied onto the box faces near it.
        When the region is smaller than ``model_trust_region_min`` its basin cannot reach
        ``e_b``; while the job has restarts left (``model_restarts``, at most
        ``model_restarts_per_level`` per level) a new region of the initial side starts at
        :meth:`_restart_centre`, away from every region that collapsed at this ``tau`` or
        above, and is centred on its own best trace. The level ends: ``target`` once a trace
        reaches ``e_b``; ``converged`` when a region has collapsed and no restart is left;
        ``restart``: the level's first region is taken as collapsed (a rerun of a level that
        failed: it starts with a restart);
        ``max_experiments_per_tau`` when its budget is spent. Before the first fit,
        ``model_initial`` space-filling experiments (the certified Sobol pool in order)."""
        from optimizer.gaussian_process import fit_gp, log_hyperparameters

        cfg = self.config
        budget = cfg.max_experiments_per_tau if budget is None else int(budget)
        start = self.experiments
        log_eb = math.log(cfg.e_b_m)
        side = 0.0 if restart else cfg.model_trust_region
        wins = losses = 0
        # the measurements of a restarted region (None: the first region, on the best trace)
        region: list[bytes] | None = None
        restarts = 0
        while True:
            x, y, keys = self._model_data(tau)
            best = (math.inf, None)
            if y.size:
                m = self.measured[keys[int(np.argmin(y))]]
                best = (m.j(tau), m.theta)
            if best[0] <= cfg.e_b_m:
                return best[0], best[1], "target"
            if self.experiments - start >= budget:
                return best[0], best[1], "max_experiments_per_tau"
            if y.size < cfg.model_initial:
                pool = self._theta(self._pool())
                i = self._first_feasible(pool)
                if i is None:
                    return best[0], best[1], "empty"
                self._tell_level(tau, self.measure(pool[i]))
                continue
            yc = self._model_target(y)
            stale = self._gp_tau != tau or self._gp_fitted_at + _REFIT_EVERY <= y.size
            if self._gp is None or stale:
                start_p = None if self._gp is None else log_hyperparameters(self._gp)
                sub = np.argsort(yc, kind="stable")[:_FIT_POINTS]
                self._gp = fit_gp(x[sub], yc[sub], start_p)
                self._gp_fitted_at, self._gp_tau = y.size, tau
            gp = _refit_posterior(self._gp, x, yc)
            if region is None:
                c_i = int(np.argmin(y))
            else:
                pos = {k: i for i, k in enumerate(keys)}
                mine = [pos[k] for k in region if k in pos]
                c_i = mine[int(np.argmin(y[mine]))] if mine else int(np.argmin(y))
            centre, ref = x[c_i], float(np.exp(y[c_i]))
            if side < cfg.model_trust_region_min:
                self.converged_regions.append((centre.copy(), tau))
                if restarts >= cfg.model_restarts_per_level or self.restarts >= cfg.model_restarts:
                    return best[0], best[1], "converged"
                u = self._restart_centre(tau, gp, x, log_eb)
                if u is None:
                    return best[0], best[1], "converged"
                restarts += 1
                self.restarts += 1
                m = self.measure(self._theta(u))
                self._tell_level(tau, m)
                region = [self.key(m.theta)]
                side, wins, losses = cfg.model_trust_region, 0, 0
                continue
            cand_u = self._trust_candidates(centre, side)
            mu, sd = gp.predict(cand_u)
            prob = ndtr((log_eb - mu) / sd)
            # ties (all far from the bound): the lower predicted J first
            order = np.lexsort((mu, -prob))
            cand = self._theta(cand_u[order])
            i = self._first_feasible(cand)
            if i is None:
                side /= 2.0
                continue
            m = self.measure(cand[i])
            self._tell_level(tau, m)
            if region is not None:
                region.append(self.key(m.theta))
            if m.status == "ok" and m.j(tau) < ref * (1.0 - _IMPROVEMENT):
                wins, losses = wins + 1, 0
            else:
                wins, losses = 0, losses + 1
            if wins >= _TR_WINS:
                side, wins = min(2.0 * side, _TR_MAX), 0
            if losses >= cfg.model_failures:
                side, losses = side / 2.0, 0

    def _restart_centre(
        self, tau: int, gp: Any, measured_u: np.ndarray, log_eb: float
    ) -> np.ndarray | None:
        """Where a restarted trust region starts (unit cube): of the certified pool and the
        measured points farther than half the initial region side (max-norm) from the centre
        of every region that collapsed at ``tau`` or above (a basin that cannot reach ``e_b``
        at a tau cannot at a smaller one: ``J`` is non-increasing in tau), the one the model
        gives the highest probability of ``J(tau) <= e_b`` (ties: the lower predicted
        ``J``). None when every candidate is that close to one."""
        centres = [c for c, t in self.converged_regions if t >= tau]
        cand = np.concatenate([self._pool(), measured_u])
        if centres:
            dist = np.max(np.abs(cand[:, None, :] - np.array(centres)[None, :, :]), axis=2)
            cand = cand[np.all(dist > self.config.model_trust_region / 2.0, axis=1)]
        if cand.shape[0] == 0:
            return None
        mu, sd = gp.predict(cand)
        order = np.lexsort((mu, -ndtr((log_eb - mu) / sd)))
        i = self._first_feasible(self._theta(cand[order]), skip_measured=False)
        return None if i is None else cand[order[i]]

    def _tell_level(self, tau: int, m: Measurement) -> None:
        self.callbacks.on_iteration(
            {
                "tau": tau, "iteration": self.experiments, "evals": self.feasibility_checks,
                "j_best": self._from_cache(tau)[0] if self.order else None,
                "experiments": self.experiments, "feasible_in_batch": 1, "batch": 1,
            }
        )  # fmt: skip

    def _from_cache(self, tau: int) -> tuple[float, np.ndarray | None]:
        """Lowest ``J(tau, theta)`` over the measured thetas (first measured wins ties)."""
        best, arg = math.inf, None
        for k in self.order:
            m = self.measured[k]
            if m.j(tau) < best:
                best, arg = m.j(tau), m.theta
        return best, arg

    def _best_profile(self) -> np.ndarray:
        """Pointwise lowest ``J(tau)`` (m) over the measured thetas, tau = 0..window - 1."""
        if not self.order:
            return np.full(self.window, np.inf)
        return np.min([self.measured[k].j_profile for k in self.order], axis=0)

    def _next_tau(self, lo: int, hi: int) -> int:
        """Bisection midpoint, moved up past ``tau`` the measured traces call hopeless."""
        mid = (lo + hi) // 2
        ratio = self.config.tau_probe_ratio
        if not math.isfinite(ratio):
            return mid
        near = np.flatnonzero(self._best_profile()[:hi] <= ratio * self.config.e_b_m)
        if near.size == 0:
            step = self.config.tau_probe_step
            if step > 0.0:
                # no trace is near the bound below tau_hi (its best profile steps down at tau_hi):
                # a small step below it, not the midpoint, where a level would only fail
                return int(max(mid, hi - max(self.config.tau_tol, math.ceil(step * hi))))
            return mid
        return int(min(max(mid, int(near[0])), hi - 1))

    def _settled_by_cache(self) -> int | None:
        """Smallest tau with a measured ``J(tau, theta) <= e_b`` (profiles are non-increasing)."""
        ok = np.flatnonzero(self._best_profile() <= self.config.e_b_m)
        return int(ok[0]) if ok.size else None

    def measure_priors(self) -> None:
        """One experiment of every prior design inside the box that passes the certificate,
        in the given order (an earlier session's or a baseline's controller is a trace like
        any other; one outside the box or uncertified is skipped, never run). :meth:`run`
        starts with it; a general-purpose tuner's objective may too."""
        fam = self.family
        if self.priors.shape[0] == 0:
            return
        inside = np.all((self.priors >= fam.lower) & (self.priors <= fam.upper), axis=1)
        cand = self.priors[inside]
        if cand.shape[0] == 0:
            return
        for theta, ok in zip(cand, self.feasible(cand), strict=True):
            if ok and self.key(theta) not in self.measured:
                self.measure(theta)
                self.priors_measured += 1

    # ------------------------------------------------------------------ outer loop
    def run(self) -> TunerResult:
        """Bisection on tau with an inner search per tau; stops at the tolerance or a budget."""
        cfg = self.config
        self._t0 = time.perf_counter()
        lo, hi = cfg.tau_lo, self.tau_hi
        hi_ok: int | None = None
        stop = "tau_tol"
        # taus rerun with a restart once the interval had converged onto them
        rerun: set[int] = set()
        restart_next = False
        # tau -> number of inner runs there that ran out of their per-tau budget
        starved: dict[int, int] = {}
        # every tau a level did not reach (none is a proof: a trace measured later may reach it)
        failed: set[int] = set()
        try:
            self.measure_priors()
            # The interval's upper end is itself a hypothesis: certify it first.
            tau = hi
            while True:
                j_cached, _ = self._from_cache(tau)
                if j_cached <= cfg.e_b_m:
                    j_star, source, inner = j_cached, "cache", "cache"
                else:
                    runs = 1 + starved.get(tau, 0)
                    budget = runs * cfg.max_experiments_per_tau
                    if cfg.inner == "model":
                        j_star, _, inner = self.search_model(tau, budget, restart_next)
                    else:
                        j_star, _, inner = self.search(tau, budget)
                    restart_next = False
                    source = cfg.inner
                    if inner in _STARVED:
                        starved[tau] = runs
                    else:
                        starved.pop(tau, None)
                ok = j_star <= cfg.e_b_m
                if ok:
                    hi, hi_ok = tau, tau
                    failed.discard(tau)
                    if tau <= lo:  # a rerun reached its failed level: open down to the next
                        lo = max((t for t in failed if t < tau), default=cfg.tau_lo)
                elif tau == self.tau_hi:
                    stop = "tau_hi_unreachable"
                else:
                    lo = tau
                    failed.add(tau)
                proved = self._settled_by_cache()
                if cfg.tau_hi_from_cache and proved is not None and proved < hi:
                    hi = hi_ok = proved
                    if proved <= lo:
                        # a trace reached a tau a level had given up on: that level was only
                        # out of budget or unlucky, so the interval opens down to the next one
                        failed = {t for t in failed if t < proved}
                        lo = max(failed, default=cfg.tau_lo)
                step = {
                    "tau": tau, "j_star": j_star, "reached": ok, "source": source,
                    "inner_stop": inner, "tau_lo": lo, "tau_hi": hi,
                    "experiments": self.experiments,
                }  # fmt: skip
                self.history.append(step)
                self.callbacks.on_tau_step(step)
                if stop == "tau_hi_unreachable":
                    break
                gap = hi - lo
                if gap <= max(cfg.tau_tol, cfg.tau_rel_tol * hi):
                    # within the tolerance a rerun of a starved lo gains at most the tolerance
                    if (
                        cfg.inner == "model" and lo in failed and lo not in rerun
                        and lo not in starved and self.restarts < cfg.model_restarts
                    ):  # fmt: skip
                        # the failed level below the converged interval ended in a basin that
                        # could not reach e_b: with restarts left, it is searched once more
                        # away from every collapsed region before the job ends
                        tau, restart_next = lo, True
                        rerun.add(lo)
                        continue
                    if gap > cfg.tau_tol or not (cfg.retry_starved_tau and lo in starved):
                        stop = "tau_tol" if gap <= cfg.tau_tol else "tau_rel_tol"
                        break
                    # lo only says "not found within the budget": give it more, from the cache on
                    tau = lo
                    lo = max((t for t in starved if t < tau), default=cfg.tau_lo)
                    continue
                tau = self._next_tau(lo, hi)
        except _BudgetExhausted as exc:
            stop = exc.reason
        self.confirm()
        return self._result(lo, hi, hi_ok, stop)

    def best_measured(self) -> tuple[np.ndarray | None, float]:
        """The measured theta with the smallest worst-case settling time (s); after
        :meth:`confirm`, the confirmed one whose worst measurement is the smallest."""
        if self.confirmations:
            c = min(self.confirmations, key=lambda c: max(c["settling_times_s"]))
            return c["theta"], max(c["settling_times_s"])
        best, arg = math.inf, None
        for k in self.order:
            m = self.measured[k]
            if m.settling_time_s < best:
                best, arg = m.settling_time_s, m.theta
        return arg, best

    def _result(self, lo: int, hi: int, hi_ok: int | None, stop: str) -> TunerResult:
        theta, ts = self.best_measured()
        return TunerResult(
            theta=theta, settling_time_s=ts, tau_samples=hi_ok, tau_interval=(lo, hi),
            experiments=self.experiments, feasibility_checks=self.feasibility_checks,
            infeasible=self.infeasible, rejections=self.rejections, trips=self.trips,
            cache_hits=self.cache_hits,
            wall_s=time.perf_counter() - self._t0, stop_reason=stop, history=self.history,
            status_counts=dict(self.status_counts),
            settling_times_s=[self.measured[k].settling_time_s for k in self.order],
            priors_measured=self.priors_measured,
            confirmations=self.confirmed(),
        )  # fmt: skip

    def confirmed(self) -> list[dict]:
        """:attr:`confirmations` as a result reports them (theta a list)."""
        return [
            {"theta": c["theta"].tolist(), "settling_times_s": c["settling_times_s"]}
            for c in self.confirmations
        ]


def estimate_search_box(
    family_factory: Callable[[np.ndarray, np.ndarray], Any],
    wide_lower: np.ndarray,
    wide_upper: np.ndarray,
    plant: Frd,
    spec: FeasibilitySpec | None = None,
    n_samples: int = 16384,
    widen: float = 1.5,
    seed: int = 0,
    checker: Checker | None = None,
    batch: int = 1024,
) -> tuple[np.ndarray, np.ndarray]:
    """DIRECT's box from random feasibility checks (seed 000 §4).

    Draws ``n_samples`` log-uniform (scrambled Sobol, ``seed``) points in the wide box
    ``family_factory(wide_lower, wide_upper)``, keeps the FRF-feasible ones and returns their
    per-parameter ``[min, max]`` widened by the factor ``widen`` on each side (log scale), clipped
    to the wide box, so that the a-priori estimate of the feasible set lies inside the box.
    ``family_factory(lower, upper)`` builds the family with those bounds (all parameters > 0).
    checker: the feasibility check (default ``lti_checker(spec)``), e.g. the HIGS certificate.
    batch: candidates per check call (bounds the memory of the vectorised check).
    """
    from scipy.stats import qmc

    if batch < 1:
        raise ValueError(f"batch: must be >= 1 candidate, got {batch}")

    check = checker or lti_checker(spec or FeasibilitySpec())
    lo, hi = np.asarray(wide_lower, float), np.asarray(wide_upper, float)
    fam = family_factory(lo, hi)
    u = qmc.Sobol(lo.size, scramble=True, seed=seed).random(n_samples)
    theta = 10.0 ** (np.log10(lo) + u * (np.log10(hi) - np.log10(lo)))
    # In batches: one check holds several (candidates x frequencies) complex arrays, ~660 MB
    # for all 16384 candidates on a 260-point FRF at once; ~40 MB per batch of 1024.
    verdicts = [check(plant, fam, theta[i : i + batch]) for i in range(0, n_samples, batch)]
    feasible = np.concatenate([np.asarray(v.feasible, dtype=bool) for v in verdicts])
    ok = theta[feasible]
    if ok.shape[0] < 2:
        # a grid too coarse to certify any loop is the FRF's fault, not the box's: say which
        if any(COARSE_GRID in r for v in verdicts for rs in v.reasons for r in rs):
            opts = (spec or FeasibilitySpec()).nyquist
            raise ValueError(f"frf.lines: {grid_spacing(plant, opts)}")
        raise ValueError(
            f"wide_lower/wide_upper: {ok.shape[0]} of {n_samples} samples of the wide box pass "
            "the feasibility check, 2 are needed to estimate the search box"
        )
    new_lo = np.maximum(ok.min(axis=0) / widen, lo)
    new_hi = np.minimum(ok.max(axis=0) * widen, hi)
    return new_lo, new_hi
