"""The HIGS comparison of seed 001 (issue 6): ESC-HIGS vs FBA-linear vs FBA-HIGS on one machine.

Through an :class:`~optimizer.experiment_client.ExperimentClient`, on the headline's task
(forward and back, :func:`optimizer.studies.headline.forward_back`) with ``repetitions``
repetitions per experiment and measurement noise:

1. plant FRF and moving mass as in the headline
   (:func:`~optimizer.studies.headline.measure_plant`,
   :func:`~optimizer.identification.estimate_mass`); every controller gets acceleration
   feedforward ``a3 = m``;
2. FBA-linear: :func:`~optimizer.baselines.fba.fba_tune` on
   :class:`~optimizer.families.higs.LeadLagPiFamily`; FBA-HIGS: the same on
   ``HigsFamily(lifting=False)``, whose ``frequency_response`` is the describing function (the
   time-domain runs use the real HIGS);
3. ESC-HIGS: the cascaded tuner on the HIGS family with the lifting filter and a parallel
   linear lag (``HigsFamily(parallel_lag=True)``) in loop-shape coordinates
   (:class:`~optimizer.families.higs.HigsShapeFamily`), box from random certified samples;
   feasibility = the circle certificate made robust: it must hold for every plant
   ``P (1 + Delta)``, ``|Delta| <= rho = 1/3`` (``plant_uncertainty``;
   :class:`~optimizer.feasibility.circle.CircleOptions`), the multiplicative uncertainty that
   any LTI loop meeting the 6 dB modulus margin of ESC-linear and the FBAs is guaranteed to
   tolerate (``|S| <= 2`` gives ``|T| <= 3``). ESC-HIGS-cert: the same with the certificate
   on the measured plant alone (seed 001: stability, no robustness requirement).
   ``df_robustness`` adds the former requirement, the 6 dB modulus margin on the
   describing-function loop (an approximation, not a guarantee; it cost ~45 %, see README);
4. ESC-linear: the headline's ESC PID (:func:`~optimizer.studies.headline.search_family`)
   tuned on the same task, the reference the HIGS controller must beat;
5. one validation experiment per controller in the ``validation_dwell_s`` window (same seed):
   worst-case settling time over both directions and all repetitions, per direction, and as a
   function of the bound ``0.9 .. 1.1 e_b`` (seed 001 Figs. 4 and 5).

Command (in-process simulated axis; table, JSON and plots)::

    python -m optimizer.studies.higs_comparison --machine wb-ref --out runs/higs
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from optimizer import metrics
from optimizer.experiment_client import ExperimentClient
from optimizer.families.higs import (
    SHAPE_HIGS_LOWER,
    SHAPE_HIGS_UPPER,
    HigsShapeFamily,
)
from optimizer.feasibility.checkers import higs_checker
from optimizer.feasibility.circle import CircleOptions
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.settling_tuner import SettlingTuner, TunerConfig
from optimizer.studies.headline import (
    HeadlineConfig,
    search_family,
    setup_task,
    validation_request,
)
from optimizer.tuning.higs import (
    HIGS_TUNING_BOUND_RATIO,
    PLANT_UNCERTAINTY,
    fba_methods,
    higs_search_family,
)
from optimizer.tuning.method import TuningContext

__all__ = [
    "HigsComparisonConfig",
    "Trace",
    "run_higs_comparison",
    "fba_baselines",
    "CONTROLLERS",
]

CONTROLLERS = ("ESC-HIGS", "ESC-HIGS-cert", "FBA-linear", "FBA-HIGS", "ESC-linear")

#: bound ratios (x e_b) at which the row reports the worst settling time: a controller tuned
#: right at ``e_b`` can jump just below it (seed 001 Fig. 5)
BOUND_PROBES = (0.95, 0.99, 1.0, 1.01, 1.05)


@dataclass(frozen=True)
class HigsComparisonConfig:
    """Task, bound, FRF settings (``task``, a headline config: its dwell is the tuning window),
    repetitions per experiment, budgets of the ESC runs; ESC-HIGS's robustness: the robust
    certificate's ``plant_uncertainty`` (``rho``) and whether the describing-function loop must
    also meet the robustness spec (``df_robustness``); its family: ``parallel_lag`` (the linear
    lag in parallel, :class:`~optimizer.families.higs.HigsFamily`) and the wide box in
    :class:`~optimizer.families.higs.HigsShapeFamily` coordinates."""

    task: HeadlineConfig = field(default_factory=HeadlineConfig)
    repetitions: int = 5
    max_experiments: int = 1500
    max_experiments_per_tau: int = 400
    linear_max_experiments: int = 1500
    plant_uncertainty: float = PLANT_UNCERTAINTY
    df_robustness: bool = False
    parallel_lag: bool = True
    bound_ratios: tuple[float, float, int] = (0.9, 1.1, 41)
    linear_esc: bool = True
    certificate_only_variant: bool = True
    higs_tuning_bound_ratio: float = HIGS_TUNING_BOUND_RATIO
    linear_tuning_bound_ratio: float = 1.0
    wide_lower: tuple[float, ...] = tuple(SHAPE_HIGS_LOWER)
    wide_upper: tuple[float, ...] = tuple(SHAPE_HIGS_UPPER)

    def __post_init__(self) -> None:
        if self.repetitions < 1:
            raise ValueError(f"repetitions: must be >= 1, got {self.repetitions}")
        for name in ("higs_tuning_bound_ratio", "linear_tuning_bound_ratio"):
            if not (0 < getattr(self, name) <= 1):
                raise ValueError(f"{name}: must be in (0, 1], got {getattr(self, name)}")
        lo, hi, n = self.bound_ratios
        if not (0 < lo < hi and n >= 2):
            raise ValueError(f"bound_ratios: need 0 < lo < hi and n >= 2, got {self.bound_ratios}")


@dataclass(frozen=True)
class Trace:
    """One validation experiment: error ``e`` (m), ``segments`` (start, end of motion, end of
    dwell) per move and repetition, ``fs_hz``; ``settling_s`` per move (s), ``status``."""

    e: np.ndarray
    segments: np.ndarray
    fs_hz: float
    settling_s: np.ndarray
    status: str

    def worst(self) -> float:
        return float(np.max(self.settling_s)) if self.status == "ok" else math.inf

    def per_direction(self, n_moves: int = 2) -> list[float]:
        """Worst settling time (s) per move of the task (0 = forward, 1 = backward)."""
        if self.status != "ok":
            return [math.inf] * n_moves
        return [float(np.max(self.settling_s[d::n_moves])) for d in range(n_moves)]

    def vs_bound(self, bounds_m: np.ndarray, n_moves: int = 2) -> np.ndarray:
        """Worst settling time (s) per direction ``(n_moves, n_bounds)`` for each bound (m)."""
        out = np.full((n_moves, bounds_m.size), np.inf)
        if self.status != "ok":
            return out
        for d in range(n_moves):
            rows = [
                metrics.settling_time_vs_bound(self.e, self.fs_hz, int(s[1]), int(s[2]), bounds_m)
                for s in self.segments[d::n_moves]
            ]
            out[d] = np.max(rows, axis=0)
        return out


def validate(
    client: ExperimentClient, ctrl: Any, ff: np.ndarray, cfg: HigsComparisonConfig, eid: str
) -> Trace:
    """The validation experiment of one controller message (``validation_dwell_s`` window)."""
    t = cfg.task
    res = client.run_experiment(validation_request(t, ctrl, ff, eid, cfg.repetitions))
    if res.status != "ok":
        return Trace(np.zeros(0), np.zeros((0, 3), int), res.fs_hz, np.zeros(0), res.status)
    seg = np.asarray(res.segments, int)
    ts = metrics.settling_times(res.e, res.fs_hz, seg, t.e_b_m)
    return Trace(np.asarray(res.e), seg, res.fs_hz, ts, "ok")


def _tuner_config(
    cfg: HigsComparisonConfig, ff: np.ndarray, budget: int, job: str, bound_ratio: float = 1.0
) -> TunerConfig:
    t = cfg.task
    return TunerConfig(
        e_b_m=t.e_b_m * bound_ratio, tau_lo=t.tau_lo, tau_hi=t.tau_hi, max_experiments=budget,
        max_experiments_per_tau=cfg.max_experiments_per_tau, max_wall_s=t.max_wall_s,
        ff_gains=tuple(ff), repetitions=cfg.repetitions, seed=t.seed, job_id=job,
    )  # fmt: skip


def fba_baselines(
    plant: Frd, fs: float, spec: FeasibilitySpec, seed: int = 0
) -> dict[str, tuple[Any, np.ndarray]]:
    """The two FRF-only comparison controllers of seed 001 (:func:`fba_methods`; the study
    runs FBA-HIGS without its certificate gate): ``{"FBA-linear": (family, theta), "FBA-HIGS":
    (family, theta)}``; fs in Hz."""
    ctx = TuningContext(fs, plant, 1.0, np.zeros(5), spec, seed)
    return {m.name: (m.family, m.design(ctx, None).theta) for m in fba_methods(fs, higs_checker())}


def run_higs_comparison(
    client: ExperimentClient, machine_id: str, cfg: HigsComparisonConfig | None = None
) -> tuple[dict[str, Any], dict[str, Trace]]:
    """The comparison on one machine: ``(row, traces)``; settling times in the row in ms."""
    cfg = cfg or HigsComparisonConfig()
    t = cfg.task
    t0 = time.perf_counter()
    job = f"higs-{machine_id}"
    task = setup_task(client, t, job)
    fs, traj, plant, mass, ff = task.fs, task.trajectory, task.plant, task.mass_kg, task.ff

    fba = fba_baselines(plant, fs, t.spec, seed=t.seed)

    descs: dict[str, Any] = {name: fam.to_description(th) for name, (fam, th) in fba.items()}
    esc: dict[str, dict[str, Any]] = {}
    robust = cfg.df_robustness or cfg.plant_uncertainty > 0
    variants = [("ESC-HIGS", robust)]
    if robust and cfg.certificate_only_variant:
        variants.append(("ESC-HIGS-cert", False))
    for name, rob in variants:
        checker = higs_checker(
            t.spec if rob and cfg.df_robustness else None,
            CircleOptions(plant_uncertainty=cfg.plant_uncertainty if rob else 0.0),
        )
        esc_fam = higs_search_family(
            plant, fs, mass, checker, t.seed, "shape", cfg.parallel_lag,
            np.array(cfg.wide_lower), np.array(cfg.wide_upper),
        )  # fmt: skip
        tuner = SettlingTuner(
            client, esc_fam, plant, traj, t.spec,
            _tuner_config(
                cfg, ff, cfg.max_experiments, f"{job}-{name.lower()}",
                cfg.higs_tuning_bound_ratio,
            ),
            checker=checker,
        )  # fmt: skip
        res = tuner.run()
        if res.theta is not None:
            descs[name] = esc_fam.to_description(res.theta)
        esc[name] = _esc_summary(
            res, esc_fam, rob and cfg.df_robustness, cfg.plant_uncertainty if rob else 0.0
        )
    lin_res = None
    if cfg.linear_esc:
        pid_fam = search_family(plant, fs, mass, t)
        lin_tuner = SettlingTuner(
            client, pid_fam, plant, traj, t.spec,
            _tuner_config(
                cfg, ff, cfg.linear_max_experiments, f"{job}-esc-linear",
                cfg.linear_tuning_bound_ratio,
            ),
        )  # fmt: skip
        lin_res = lin_tuner.run()
        if lin_res.theta is not None:
            descs["ESC-linear"] = pid_fam.to_description(lin_res.theta)
    traces = {
        name: validate(client, descs[name], ff, cfg, f"{job}-val-{name.lower()}")
        for name in CONTROLLERS
        if name in descs
    }

    def ms(x: float) -> float | None:
        return None if not math.isfinite(x) else round(1e3 * x, 3)

    worst = {n: traces[n].worst() if n in traces else math.inf for n in CONTROLLERS}

    def below(a: str, b: str) -> float | None:
        x, y = worst[a], worst[b]
        ok = math.isfinite(x) and math.isfinite(y) and y > 0
        return round(100.0 * (1.0 - x / y), 1) if ok else None

    row: dict[str, Any] = {
        "machine": machine_id,
        "worst_ms": {n: ms(worst[n]) for n in CONTROLLERS},
        "per_direction_ms": {
            n: [ms(x) for x in tr.per_direction()] for n, tr in traces.items()
        },
        "worst_ms_vs_bound": {
            n: {f"{r:g}": ms(float(np.max(tr.vs_bound(np.array([r * t.e_b_m])))))
                for r in BOUND_PROBES}
            for n, tr in traces.items()
        },
        "censored": [
            n for n, tr in traces.items()
            if tr.status != "ok" or metrics.unsettled_moves(tr.e, tr.segments, t.e_b_m).size
        ],
        "esc_higs_vs_fba_linear_pct": below("ESC-HIGS", "FBA-linear"),
        "esc_higs_vs_esc_linear_pct": below("ESC-HIGS", "ESC-linear"),
        "esc_higs_cert_vs_fba_linear_pct": below("ESC-HIGS-cert", "FBA-linear"),
        "esc_higs_cert_vs_esc_linear_pct": below("ESC-HIGS-cert", "ESC-linear"),
        "esc_higs": esc,
        "esc_linear": None if lin_res is None else {
            "experiments": lin_res.experiments, "tau_samples": lin_res.tau_samples,
            "stop": lin_res.stop_reason, "tuning_window_ms": ms(lin_res.settling_time_s),
            "wall_s": round(lin_res.wall_s, 1),
            "theta": None if lin_res.theta is None else [float(x) for x in lin_res.theta],
        },
        "fba_linear_theta": [float(x) for x in fba["FBA-linear"][1]],
        "fba_higs_theta": [float(x) for x in fba["FBA-HIGS"][1]],
        "mass_kg": round(mass, 4), "repetitions": cfg.repetitions, "e_b_m": t.e_b_m,
        "dwell_ms": ms(t.dwell_s), "validation_dwell_ms": ms(t.validation_dwell_s),
        "df_robustness": cfg.df_robustness, "plant_uncertainty": cfg.plant_uncertainty,
        "parallel_lag": cfg.parallel_lag, "higs_tuning_bound_ratio": cfg.higs_tuning_bound_ratio,
        "linear_tuning_bound_ratio": cfg.linear_tuning_bound_ratio,
        "wall_s": round(time.perf_counter() - t0, 1),
    }  # fmt: skip
    return row, traces


def _esc_summary(
    res: Any, family: HigsShapeFamily, df_robustness: bool, plant_uncertainty: float
) -> dict[str, Any]:
    """Counts of one ESC-HIGS run: experiments, certificate verdicts, stop, best theta (in the
    family's coordinates and as :class:`HigsFamily` ``theta``)."""
    ts = res.settling_time_s
    return {
        "df_robustness": df_robustness, "plant_uncertainty": round(plant_uncertainty, 4),
        "experiments": res.experiments, "candidates_checked": res.feasibility_checks,
        "certificate": dict(res.status_counts), "infeasible": res.infeasible,
        "trips": res.trips, "tau_samples": res.tau_samples, "stop": res.stop_reason,
        "tuning_window_ms": round(1e3 * ts, 3) if math.isfinite(ts) else None,
        "wall_s": round(res.wall_s, 1),
        "theta": None if res.theta is None else [float(x) for x in res.theta],
        "raw_theta": None if res.theta is None
        else [float(x) for x in family.raw_theta(res.theta)[0]],
        "box_lower": [float(x) for x in family.lower],
        "box_upper": [float(x) for x in family.upper],
    }  # fmt: skip


def table(row: dict[str, Any]) -> str:
    """Plain-text table of one comparison row."""
    lines = [f"{'controller':<14} {'worst ms':>8} {'fwd ms':>8} {'back ms':>8} {'exps':>5}"]
    for n in CONTROLLERS:
        if n not in row["per_direction_ms"]:
            continue
        exps = row["esc_higs"].get(n, {}).get("experiments", 0)
        if n == "ESC-linear":
            exps = row["esc_linear"]["experiments"]
        cells = [row["worst_ms"][n], *row["per_direction_ms"][n], exps]
        lines.append(f"{n:<14} " + " ".join(f"{'-' if c is None else c:>8}" for c in cells))
    for n, key in (("ESC-HIGS", "esc_higs"), ("ESC-HIGS-cert", "esc_higs_cert")):
        if n in row["esc_higs"]:
            e = row["esc_higs"][n]
            lines.append(
                f"{n}: {row[key + '_vs_fba_linear_pct']} % below FBA-linear, "
                f"{row[key + '_vs_esc_linear_pct']} % below ESC-linear; "
                f"{e['candidates_checked']} candidates: {e['certificate']}, "
                f"infeasible {e['infeasible']}"
            )
    return "\n".join(lines)


def plot(traces: dict[str, Trace], cfg: HigsComparisonConfig, out: Path) -> list[Path]:
    """Seed 001 Figs. 4 and 5: errors with settling instants per direction; settling time vs
    the bound. Returns the written files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    e_b = cfg.task.e_b_m
    names = [n for n in ("ESC-HIGS", "ESC-HIGS-cert", "FBA-linear", "FBA-HIGS") if n in traces]
    fig, axes = plt.subplots(len(names), 2, figsize=(11, 2.6 * len(names)), squeeze=False)
    for r, name in enumerate(names):
        tr = traces[name]
        for d in range(2):
            ax = axes[r, d]
            if tr.status == "ok":
                for k, s in enumerate(tr.segments[d::2]):
                    t_ms = 1e3 * (np.arange(s[1], s[2]) - s[1]) / tr.fs_hz
                    ax.plot(t_ms, 1e6 * tr.e[s[1] : s[2]], lw=0.8, color=f"C{k}")
                    ax.axvline(1e3 * tr.settling_s[2 * k + d], color=f"C{k}", ls=":", lw=0.8)
            ax.axhline(1e6 * e_b, color="k", lw=0.6)
            ax.axhline(-1e6 * e_b, color="k", lw=0.6)
            ax.set_ylim(-5e6 * e_b, 5e6 * e_b)
            ax.set_xlim(0, 1e3 * cfg.task.validation_dwell_s / 2)
            ax.set_title(f"{name}, {'forward' if d == 0 else 'backward'}", fontsize=9)
            ax.set_ylabel("e (µm)")
    for ax in axes[-1]:
        ax.set_xlabel("time after end of motion (ms)")
    fig.tight_layout()
    f4 = out / "higs_errors.png"
    fig.savefig(f4, dpi=110)
    plt.close(fig)

    lo, hi, n = cfg.bound_ratios
    ratios = np.linspace(lo, hi, int(n))
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for name in [*names, *(["ESC-linear"] if "ESC-linear" in traces else [])]:
        curve = traces[name].vs_bound(ratios * e_b)
        for d in range(2):
            axes[d].plot(ratios, 1e3 * curve[d], drawstyle="steps-post", label=name)
    for d in range(2):
        axes[d].set_title("forward" if d == 0 else "backward")
        axes[d].set_xlabel("error bound / e_b")
        axes[d].grid(alpha=0.3)
    axes[0].set_ylabel("worst settling time (ms)")
    axes[0].legend()
    fig.tight_layout()
    f5 = out / "higs_settling_vs_bound.png"
    fig.savefig(f5, dpi=110)
    plt.close(fig)
    return [f4, f5]


def main(argv: list[str] | None = None) -> None:
    """Run the comparison on an in-process simulated axis: table, JSON line, plots."""
    from hal.backends.sim import SimAxis
    from optimizer.experiment_client import AxisClient

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machine", default="wb-ref")
    ap.add_argument("--out", type=Path, default=Path("runs/higs"), help="plot directory")
    ap.add_argument("--max-experiments", type=int, default=HigsComparisonConfig.max_experiments)
    ap.add_argument("--per-tau", type=int, default=HigsComparisonConfig.max_experiments_per_tau)
    ap.add_argument(
        "--linear-max-experiments", type=int, default=HigsComparisonConfig.linear_max_experiments
    )
    ap.add_argument("--repetitions", type=int, default=HigsComparisonConfig.repetitions)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--plant-uncertainty",
        type=float,
        default=PLANT_UNCERTAINTY,
        help="ESC-HIGS: rho of the robust certificate (0 = certificate only)",
    )
    ap.add_argument(
        "--df-robustness",
        action="store_true",
        help="ESC-HIGS: also the 6 dB margin on the describing-function loop",
    )
    ap.add_argument("--no-parallel-lag", action="store_true",
                    help="ESC-HIGS: seed 001's structure, no parallel lag")  # fmt: skip
    ap.add_argument("--no-linear-esc", action="store_true", help="skip the ESC-linear reference")
    ap.add_argument("--no-cert-variant", action="store_true",
                    help="skip the certificate-only ESC-HIGS run (ESC-HIGS-cert)")  # fmt: skip
    ap.add_argument("--higs-tuning-bound-ratio", type=float, default=HIGS_TUNING_BOUND_RATIO,
                    help="the ESC-HIGS runs tune for this x e_b (validation: e_b)")  # fmt: skip
    ap.add_argument("--linear-tuning-bound-ratio", type=float, default=1.0,
                    help="the ESC-linear run tunes for this x e_b (validation: e_b)")  # fmt: skip
    args = ap.parse_args(argv)
    cfg = HigsComparisonConfig(
        task=HeadlineConfig(seed=args.seed),
        repetitions=args.repetitions,
        max_experiments=args.max_experiments,
        max_experiments_per_tau=args.per_tau,
        linear_max_experiments=args.linear_max_experiments,
        plant_uncertainty=args.plant_uncertainty,
        df_robustness=args.df_robustness,
        parallel_lag=not args.no_parallel_lag,
        linear_esc=not args.no_linear_esc,
        certificate_only_variant=not args.no_cert_variant,
        higs_tuning_bound_ratio=args.higs_tuning_bound_ratio,
        linear_tuning_bound_ratio=args.linear_tuning_bound_ratio,
    )
    axis = SimAxis(args.machine)
    axis.configure()
    axis.activate()
    try:
        row, traces = run_higs_comparison(AxisClient(axis), args.machine, cfg)
    finally:
        axis.shutdown()
    row["plots"] = [str(p) for p in plot(traces, cfg, args.out)]
    print(table(row))
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
