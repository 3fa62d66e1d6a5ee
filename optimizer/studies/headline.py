"""The headline comparison (issue 4): ESC vs FBA vs LS on one machine, PID + low-pass.

Per machine, through an :class:`~optimizer.experiment_client.ExperimentClient`:

1. measure the plant FRF (multisine at the plant input, a low-bandwidth identification PID in the
   loop);
2. the moving mass ``m`` (kg) from the FRF's rigid-body mass line: the median of
   ``1 / (|P| w^2)`` over ``mass_band_hz``; every controller gets acceleration feedforward
   ``a3 = m``, so the comparison is of the feedback alone;
3. DIRECT's box from random feasibility checks (:func:`estimate_search_box`);
4. FBA and LS from the FRF only; ESC by the cascaded tuner within the experiment budget;
5. one validation experiment per controller (same seed): worst-case settling time (ms).

Command (in-process sim axes; ``--pipeline job``, the default, runs the comparison as a job
does it: :func:`optimizer.studies.tuning_problem.job_headline_row`)::

    python -m optimizer.studies.headline --machines wb-ref wb-001 wb-002 wb-003
    python -m optimizer.studies.headline --pipeline first --max-experiments 1500  # issue 4
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hal.messages import (
    ExperimentRequest,
    TrajectoryMsg,
)
from optimizer import metrics
from optimizer.baselines.fba import fba_tune
from optimizer.baselines.loop_shaping import loop_shaping_tune
from optimizer.experiment_client import ExperimentClient, to_controller_msg
from optimizer.families.pid import PidFamily, pid_of
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.identification import estimate_mass, identification_request
from optimizer.settling_tuner import SettlingTuner, TunerCallbacks, TunerConfig
from optimizer.task import VALIDATION_SEED_OFFSET, forward_back_moves
from optimizer.tuning.pid import pid_search_family

__all__ = ["HeadlineConfig", "measure_plant", "run_headline", "forward_back"]


@dataclass(frozen=True)
class HeadlineConfig:
    """Task, bound, budgets and FRF settings of the comparison (SI units, Hz)."""

    distance_m: float = 2e-3
    move_time_s: float = 0.010
    dwell_s: float = 0.100
    validation_dwell_s: float = 0.200
    family: str = "shape"
    e_b_m: float = 1e-6
    max_experiments: int = 1500
    max_experiments_per_tau: int = 400
    max_wall_s: float = math.inf
    tau_lo: int = 0
    tau_hi: int | None = None
    id_mass_guess_kg: float = 1.5
    id_crossover_hz: float = 100.0
    frf_f_min_hz: float = 10.0
    frf_f_max_hz: float = 4000.0
    frf_lines: int = 300
    frf_rms_n: float = 40.0
    mass_band_hz: tuple[float, float] = (40.0, 200.0)
    seed: int = 0
    spec: FeasibilitySpec = field(default_factory=FeasibilitySpec)


def forward_back(cfg: HeadlineConfig) -> TrajectoryMsg:
    """Forward by ``distance_m`` and back: the reference task (DESIGN.md §4)."""
    return forward_back_moves(cfg.distance_m, cfg.move_time_s, cfg.dwell_s)


def measure_plant(client: ExperimentClient, cfg: HeadlineConfig, job: str) -> Frd:
    """Plant FRF (m/N) measured with the identification PID at ``id_crossover_hz``."""
    req = identification_request(
        f"{job}-frf", client.info().fs_hz, cfg.frf_f_min_hz, cfg.frf_f_max_hz, cfg.frf_lines,
        cfg.frf_rms_n, cfg.seed, cfg.id_mass_guess_kg, cfg.id_crossover_hz,
    )  # fmt: skip
    res = client.measure_frf(req)
    if res.status != "ok":
        raise RuntimeError(f"FRF measurement {res.status}: {res.field} {res.reason}")
    return Frd(res.frequencies_hz, res.response, res.variance)


def search_family(plant: Frd, fs: float, mass_kg: float, cfg: HeadlineConfig) -> Any:
    """:func:`~optimizer.tuning.pid.pid_search_family` with the headline's settings."""
    return pid_search_family(plant, fs, mass_kg, cfg.family, cfg.spec, cfg.seed)


@dataclass(frozen=True)
class Validation:
    """Worst-case settling time (s) in the validation window; ``censored`` when the error is
    still outside the bound at the end of the window (the value is then a lower bound)."""

    settling_s: float
    censored: bool


def validation_request(
    cfg: HeadlineConfig, ctrl: Any, ff: np.ndarray, eid: str, repetitions: int = 1
) -> ExperimentRequest:
    """The validation experiment of controller message ``ctrl`` with feedforward ``ff``: the
    task's moves with the ``validation_dwell_s`` window (s)."""
    traj = forward_back_moves(cfg.distance_m, cfg.move_time_s, cfg.validation_dwell_s)
    return ExperimentRequest(
        experiment_id=eid, controller=to_controller_msg(ctrl, ff), trajectory=traj,
        repetitions=repetitions, channels=["r", "e", "u"], seed=cfg.seed + VALIDATION_SEED_OFFSET,
    )  # fmt: skip


@dataclass(frozen=True)
class TaskSetup:
    """What every comparison starts from: axis rate ``fs`` (Hz), the tuning trajectory, the
    measured plant FRF, the moving mass (kg) and its acceleration feedforward gains a1..a5."""

    fs: float
    trajectory: TrajectoryMsg
    plant: Frd
    mass_kg: float
    ff: np.ndarray


def setup_task(client: ExperimentClient, cfg: HeadlineConfig, job: str) -> TaskSetup:
    """Measure the FRF on the axis and derive the mass and the rigid-body feedforward."""
    plant = measure_plant(client, cfg, job)
    mass = estimate_mass(plant, cfg.mass_band_hz)
    return TaskSetup(client.info().fs_hz, forward_back(cfg), plant, mass,
                     np.array([0.0, 0.0, mass, 0.0, 0.0]))  # fmt: skip


def _validate(
    client: ExperimentClient, ctrl: Any, ff: np.ndarray, cfg: HeadlineConfig, eid: str
) -> Validation:
    """One validation experiment of ``ctrl`` in the ``validation_dwell_s`` window."""
    res = client.run_experiment(validation_request(cfg, ctrl, ff, eid))
    if res.status != "ok":
        return Validation(math.inf, True)
    return Validation(
        *metrics.censored_worst_settling_time(res.e, res.fs_hz, res.segments, cfg.e_b_m)
    )


def run_headline(
    client: ExperimentClient,
    machine_id: str,
    cfg: HeadlineConfig | None = None,
    callbacks: TunerCallbacks | None = None,
) -> dict[str, Any]:
    """The comparison on one machine; returns one table row (settling times in ms)."""
    cfg = cfg or HeadlineConfig()
    t0 = time.perf_counter()
    job = f"headline-{machine_id}"
    task = setup_task(client, cfg, job)
    fs, traj, plant, mass, ff = task.fs, task.trajectory, task.plant, task.mass_kg, task.ff
    family = search_family(plant, fs, mass, cfg)
    fba = fba_tune(family, plant, cfg.spec, seed=cfg.seed)
    ls = loop_shaping_tune(PidFamily.wide(fs), plant, cfg.spec)
    v_fba = _validate(client, family.to_description(fba.theta), ff, cfg, f"{job}-val-fba")
    v_ls = _validate(client, PidFamily.wide(fs).to_description(ls.theta), ff, cfg, f"{job}-val-ls")
    tuner_cfg = TunerConfig(
        e_b_m=cfg.e_b_m, tau_lo=cfg.tau_lo, tau_hi=cfg.tau_hi,
        max_experiments=cfg.max_experiments, max_experiments_per_tau=cfg.max_experiments_per_tau,
        max_wall_s=cfg.max_wall_s, ff_gains=tuple(ff), seed=cfg.seed, job_id=f"{job}-esc",
    )  # fmt: skip
    t_tune = time.perf_counter()
    tuner = SettlingTuner(client, family, plant, traj, cfg.spec, tuner_cfg, callbacks)
    res = tuner.run()
    tune_s = time.perf_counter() - t_tune
    if res.theta is None:
        v_esc = Validation(math.inf, True)
    else:
        v_esc = _validate(client, family.to_description(res.theta), ff, cfg, f"{job}-val-esc")
    t_esc, t_fba, t_ls = v_esc.settling_s, v_fba.settling_s, v_ls.settling_s

    def ms(x: float) -> float | None:
        return None if not math.isfinite(x) else round(1e3 * x, 3)

    def pct(a: float, b: float) -> float | None:
        return (
            None
            if not (math.isfinite(a) and math.isfinite(b) and b > 0)
            else round(100.0 * (1.0 - a / b), 1)
        )

    return {
        "machine": machine_id,
        "esc_ms": ms(t_esc), "fba_ms": ms(t_fba), "ls_ms": ms(t_ls),
        "esc_vs_fba_pct": pct(t_esc, t_fba), "esc_vs_ls_pct": pct(t_esc, t_ls),
        "censored": [n for n, v in (("esc", v_esc), ("fba", v_fba), ("ls", v_ls)) if v.censored],
        "esc_tuning_window_ms": ms(res.settling_time_s),
        "experiments": res.experiments, "feasibility_checks": res.feasibility_checks,
        "feasibility_rejections": res.infeasible, "trips": res.trips,
        "tau_samples": res.tau_samples, "stop": res.stop_reason,
        "tune_wall_s": round(tune_s, 1), "wall_s": round(time.perf_counter() - t0, 1),
        "mass_kg": round(mass, 4), "ls_crossover_hz": ls.crossover_hz,
        "family": cfg.family, "dwell_ms": ms(cfg.dwell_s),
        "validation_dwell_ms": ms(cfg.validation_dwell_s),
        "pid_esc": None if res.theta is None else pid_of(family, res.theta),
        "pid_fba": pid_of(family, fba.theta), "pid_ls": [float(x) for x in ls.theta],
        "box_lower": [float(x) for x in family.lower],
        "box_upper": [float(x) for x in family.upper],
    }  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    """Run the comparison on in-process simulated axes and print one JSON row per machine."""
    from hal.backends.sim import SimAxis
    from optimizer.experiment_client import AxisClient

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machines", nargs="+", default=["wb-ref"])
    ap.add_argument("--max-experiments", type=int, default=None)
    ap.add_argument("--per-tau", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dwell-s", type=float, default=HeadlineConfig.dwell_s, help="dwell (s)")
    ap.add_argument(
        "--validation-dwell-s", type=float, default=HeadlineConfig.validation_dwell_s,
        help="dwell of the validation experiments (s)",
    )  # fmt: skip
    ap.add_argument("--family", choices=["shape", "pid"], default=HeadlineConfig.family)
    ap.add_argument(
        "--pipeline", choices=["job", "first"], default="job",
        help="job (default): as a job tunes (two identifications, the robust certificate, the "
        "pid plan's ESC, --max-experiments default the pid demo's budget, 200 per tau); first: "
        "this module's issue-4 pipeline (one FRF, DIRECT inside every tau)",
    )  # fmt: skip
    args = ap.parse_args(argv)
    if args.pipeline == "job":
        from optimizer.studies.tuning_problem import job_headline_row
        from optimizer.tuning.pid import PidTuning

        budget = PidTuning.demo_budget if args.max_experiments is None else args.max_experiments
        per_tau = 200 if args.per_tau is None else args.per_tau
        for machine in args.machines:
            print(json.dumps(job_headline_row(machine, args.seed, budget, per_tau)), flush=True)
        return
    if args.max_experiments is None:
        args.max_experiments = 1500
    if args.per_tau is None:
        args.per_tau = 400
    cfg = HeadlineConfig(
        max_experiments=args.max_experiments,
        max_experiments_per_tau=args.per_tau,
        seed=args.seed,
        dwell_s=args.dwell_s,
        validation_dwell_s=args.validation_dwell_s,
        family=args.family,
    )
    for machine in args.machines:
        axis = SimAxis(machine)
        axis.configure()
        axis.activate()
        row = run_headline(AxisClient(axis), machine, cfg)
        print(json.dumps(row), flush=True)
        axis.shutdown()


if __name__ == "__main__":
    main()
