"""Seed 002's two use cases on the simulated population: GFBI (serial, parallel) vs an equally
well tuned linear controller, per machine, with the serial/parallel verdict (issue 11).

Per machine, as a job does it (:mod:`optimizer.tuning.gfbi`), through the HAL's simulated axis:
two identifications (the job's multisine, 40 N RMS and half of it), the plant set, then per use
case the GFA (:mod:`optimizer.gfa`, the job's budget) on the linear reference controller, the
serial and the parallel GFBI, all under the certificate for every plant of the set, and one
validation experiment of each design on the task's forward/back moves (2 mm in 10 ms, 200 ms at
rest, noise on, the rigid-body feedforward; for use case 2 once more with the job task's 100 ms
at rest, ``task_settling_ms``: after the shorter rest a slow tail carries into the next move,
README, the dwell carry-over):

* use case 1 (``vibration``, seed Fig. 5-2 with the base-frame vibration in the error): GFA
  target 15-40 Hz; judged by the RMS error at rest (settling + bonding stages), nm;
* use case 2 (``settling``): GFA target at the dominant vibration of the error's decay; judged
  by the worst settling time into ``e_b = 1 um``, ms.

Reductions are ``100 (1 - GFBI / linear)`` percent; the summary gives every machine, the median
per sequence and which sequence is better (the seed: parallel, median -16.2 % RMS, -9.8 %
settling time). Every design also gets seed 002's own RMSE (from each move's settling instant,
``rmse_settled_nm``), and the GFA's reference linear controller (the rule of thumb whose
sensitivity weights the target) is validated too, with every design's reduction against it
(``reduction_vs_reference_<metric>_<name>``): the seed compares its GFBI designs with its
reference controller, the issue with an equally tuned linear one. Run::

    nice -n 10 .venv/bin/python -m optimizer.studies.gfbi_population --out runs/gfbi_population
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from hal.messages import ExperimentRequest, FrfResult, MoveMsg, TrajectoryMsg
from optimizer import metrics
from optimizer.experiment_client import to_controller_msg
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.identification import estimate_mass, identification_request
from optimizer.task import VALIDATION_SEED_OFFSET
from optimizer.tuning.gfbi import GfbiSpec, GfbiTuning
from optimizer.tuning.method import TuningContext

__all__ = ["MACHINES", "USE_CASES", "machine_row", "rescore", "rms_after_settling", "summarise",
           "main"]  # fmt: skip

MACHINES = ("wb-ref", *(f"wb-{i:03d}" for i in range(1, 10)))
#: use case -> (metric of the validation, its result key)
USE_CASES = {"vibration": "rmse_nm", "settling": "worst_settling_ms"}
CONTROLLERS = ("linear", "GFBI-serial", "GFBI-parallel")
E_B_M = 1e-6


def _frd(res: FrfResult) -> Frd:
    if res.status != "ok":
        raise RuntimeError(f"frf: {res.status} {res.field} {res.reason}")
    return Frd(res.frequencies_hz, res.response, res.variance if res.variance.size else None)


#: time at rest after each move (s): the validation's, and the job task's own (``dwell_s``)
VALIDATION_DWELL_S, TASK_DWELL_S = 0.2, 0.1


def _trajectory(dwell_s: float = VALIDATION_DWELL_S) -> TrajectoryMsg:
    mv = {"move_time_s": 0.010, "dwell_s": dwell_s}
    return TrajectoryMsg(moves=[MoveMsg(distance_m=2e-3, **mv), MoveMsg(distance_m=-2e-3, **mv)])


def _context(machine: str, seed: int) -> tuple[Any, TuningContext]:
    """The simulated axis and the job's tuning context on it (two identifications)."""
    from hal.backends.sim import SimAxis  # the study drives a simulated axis through the HAL

    axis = SimAxis(machine)
    axis.configure()
    axis.activate()
    fs = axis.info().fs_hz
    frf = [
        _frd(axis.measure_frf(identification_request(
            f"{machine}-frf{i}", fs, 10.0, 4000.0, 300, rms, seed + i, 1.5, 100.0
        )))
        for i, rms in enumerate((40.0, 20.0))
    ]  # fmt: skip
    mass = estimate_mass(frf[0], (40.0, 200.0))
    ff = np.array([0.0, 0.0, mass, 0.0, 0.0])
    return axis, TuningContext(fs, frf[0], mass, ff, FeasibilitySpec(), seed, frf[1])


def rms_after_settling(e: np.ndarray, fs: float, segments: np.ndarray, e_b: float) -> float:
    """Seed 002's RMSE (its Table 5-3): the error from each move's settling instant into
    ``e_b`` (m) to the end of its time at rest, all moves together (m)."""
    ts = metrics.settling_times(e, fs, segments, e_b)
    parts = [e[min(int(np.ceil(s[1] + t * fs)), s[2] - 1) : s[2]] for s, t in
             zip(np.asarray(segments), ts, strict=True)]  # fmt: skip
    return float(np.sqrt(sum(float(p @ p) for p in parts) / sum(p.size for p in parts)))


def _run(axis: Any, ctx: TuningContext, eid: str, ctrl: Any, seed: int, dwell_s: float) -> Any:
    """The forward/back moves with ``dwell_s`` (s) at rest under a controller description,
    the validation's noise seed; the experiment's result."""
    req = ExperimentRequest(
        experiment_id=eid, controller=to_controller_msg(ctrl, ctx.ff),
        trajectory=_trajectory(dwell_s), channels=["e"], seed=seed + VALIDATION_SEED_OFFSET,
    )  # fmt: skip
    return axis.run_experiment(req)


def _validate(axis: Any, ctx: TuningContext, eid: str, ctrl: Any, seed: int) -> dict[str, Any]:
    """One validation experiment of a controller description on the task: its worst settling
    time (ms), RMS at rest and seed 002's RMSE after settling (nm)."""
    res = _run(axis, ctx, eid, ctrl, seed, VALIDATION_DWELL_S)
    out: dict[str, Any] = {"status": res.status}
    if res.status == "ok":
        fs = ctx.fs
        ts = metrics.worst_settling_time(res.e, fs, res.segments, E_B_M)
        out["worst_settling_ms"] = round(1e3 * ts, 3) if math.isfinite(ts) else None
        out["rmse_nm"] = round(1e9 * metrics.rms_at_rest(res.e, res.segments), 2)
        out["rmse_settled_nm"] = round(1e9 * rms_after_settling(res.e, fs, res.segments, E_B_M), 2)
    return out


def _validate_task(axis: Any, ctx: TuningContext, eid: str, ctrl: Any, seed: int) -> dict:
    """The same controller on the job task's own dwell (``TASK_DWELL_S``), the validation's
    noise seed: ``task_settling_ms`` and ``task_censored`` (a move still outside ``e_b`` when
    its rest ended: the time is then a lower bound)."""
    res = _run(axis, ctx, f"{eid}-task", ctrl, seed, TASK_DWELL_S)
    if res.status != "ok":
        return {"task_settling_ms": None, "task_censored": True}
    ts, censored = metrics.censored_worst_settling_time(res.e, ctx.fs, res.segments, E_B_M)
    return {"task_settling_ms": round(1e3 * ts, 3), "task_censored": censored}


def _reductions(out: dict[str, Any], key: str) -> None:
    ref = out["linear"].get(key)
    for seq in ("serial", "parallel"):
        got = out[f"GFBI-{seq}"].get(key)
        red = None if ref is None or got is None else round(100.0 * (1.0 - got / ref), 2)
        out[f"reduction_{seq}" if key in USE_CASES.values() else f"reduction_{key}_{seq}"] = red


def machine_row(machine: str, seed: int = 0, spec: dict[str, Any] | None = None) -> dict:
    """Both use cases on one machine: per use case and controller the design's GFA cost,
    certificate, ``rmse_nm`` and ``worst_settling_ms``; the reductions vs linear (percent)."""
    axis, ctx = _context(machine, seed)
    row: dict[str, Any] = {"machine": machine, "mass_kg": round(ctx.mass_kg, 4)}
    for use_case in USE_CASES:
        gspec = GfbiSpec.model_validate({"family": "gfbi", "use_case": use_case, **(spec or {})})
        setup = GfbiTuning(gspec).setup(ctx)
        out: dict[str, Any] = {}
        for method in setup.baselines["gfa"]:
            d = method.design(ctx, None)
            entry: dict[str, Any] = {
                "gfa_cost": d.report["gfa_cost"], "gfa_wall_s": d.report["gfa_wall_s"],
                "gfa_feasible": d.report["gfa_feasible"], "theta": d.report["theta"],
                "target": d.report["gfa_prediction"]["target"],
            }  # fmt: skip
            # a design that misses a performance constraint (the GFA's best, cost >= 1e6) is
            # still validated when it passes the gate: where one family cannot meet the
            # constraints, the comparison is with the best design the same search found
            th = np.asarray(d.report["theta"], float)
            entry["certified"] = bool(d.gate(ctx.plant, d.family, th[None, :]).feasible[0])
            if entry["certified"]:
                eid = f"{machine}-{use_case}-{d.name}"
                desc = d.family.to_description(th)
                entry.update(_validate(axis, ctx, eid, desc, seed))
                if use_case == "settling":
                    entry.update(_validate_task(axis, ctx, eid, desc, seed))
            out[d.name] = entry
        out["reference"] = _reference(axis, ctx, gspec, f"{machine}-{use_case}-reference", seed)
        _reductions(out, USE_CASES[use_case])
        _reductions(out, "rmse_settled_nm")
        if use_case == "settling":
            _reductions(out, "task_settling_ms")
        _reference_reductions(out)
        row[use_case] = out
    return row


def _reference(axis: Any, ctx: TuningContext, gspec: GfbiSpec, eid: str, seed: int) -> dict:
    """The GFA's reference linear controller itself (the rule of thumb on the measured mass
    whose sensitivity weights the target; the seed's comparison is against its reference,
    not an equally tuned one), validated like the designs when stable for the plant set."""
    from optimizer.families.industrial import IndustrialFamily
    from optimizer.gfa import reference_linear
    from optimizer.tuning.gfbi import stability_checker

    fam = IndustrialFamily(ctx.fs, 2)
    th = reference_linear(ctx.mass_kg, gspec.reference_bandwidth_hz, 0.1)
    ok = bool(stability_checker(ctx)(ctx.plant, fam, th[None, :]).feasible[0])
    entry: dict[str, Any] = {"theta": [float(x) for x in th], "certified": ok}
    if ok:
        entry.update(_validate(axis, ctx, eid, fam.to_description(th), seed))
    return entry


def _reference_reductions(out: dict[str, Any]) -> None:
    """``reduction_vs_reference_<metric>_<name>`` (percent) of the linear, serial and parallel
    designs against the reference linear controller, for both RMS metrics."""
    for key in ("rmse_nm", "rmse_settled_nm"):
        ref = out["reference"].get(key)
        for name in CONTROLLERS:
            got = out[name].get(key)
            red = None if ref is None or got is None else round(100.0 * (1.0 - got / ref), 2)
            out[f"reduction_vs_reference_{key}_{name}"] = red


def rescore(rows: list[dict], seed: int = 0) -> list[dict]:
    """The logged designs of ``rows`` validated again (the same experiments: the same
    ``rmse_nm`` and settling time, checked) with seed 002's RMSE after settling added
    (``rmse_settled_nm``, its reductions ``reduction_rmse_settled_nm_<seq>``)."""
    from optimizer.families.gfbi import GfbiFamily
    from optimizer.families.industrial import IndustrialFamily

    out = []
    for row in rows:
        axis, ctx = _context(row["machine"], seed)
        fams = {"linear": IndustrialFamily(ctx.fs, 2), "GFBI-serial": GfbiFamily(ctx.fs, "serial"),
                "GFBI-parallel": GfbiFamily(ctx.fs, "parallel")}  # fmt: skip
        new = dict(row)
        for use_case in USE_CASES:
            uc = {k: dict(v) if isinstance(v, dict) else v for k, v in row[use_case].items()}
            for name, fam in fams.items():
                e = uc[name]
                if not e.get("certified"):
                    continue
                th = np.asarray(e["theta"], float)
                got = _validate(axis, ctx, f"{row['machine']}-{use_case}-{name}",
                                fam.to_description(th), seed)  # fmt: skip
                for k in ("rmse_nm", "worst_settling_ms"):
                    if got.get(k) != e.get(k):
                        raise RuntimeError(f"{row['machine']} {use_case} {name}: {k} "
                                           f"{got.get(k)} != logged {e.get(k)}")  # fmt: skip
                e.update(got)
            _reductions(uc, "rmse_settled_nm")
            new[use_case] = uc
        out.append(new)
    return out


def summarise(rows: list[dict]) -> dict:
    """Medians of the reductions per use case and sequence over the machines that have both
    figures, the better sequence per use case (by median), and the goal check (issue 11:
    median >= 16 % use case 1, >= 10 % use case 2, of the better sequence)."""
    goal = {"vibration": 16.0, "settling": 10.0}
    out: dict[str, Any] = {}
    for use_case in USE_CASES:
        med = {}
        for seq in ("serial", "parallel"):
            v = [r[use_case][f"reduction_{seq}"] for r in rows]
            v = [x for x in v if x is not None]
            med[seq] = {"median": float(np.median(v)) if v else None, "machines": len(v),
                        "better_than_linear": int(sum(x > 0 for x in v))}  # fmt: skip
        for name in CONTROLLERS:  # designs that met every GFA constraint (cost < 1e6)
            med[f"gfa_feasible_{name}"] = int(sum(bool(r[use_case][name].get("gfa_feasible"))
                                                  for r in rows))  # fmt: skip
        extra = {}
        for k in [f"reduction_{m}_{q}" for m in ("rmse_settled_nm", "task_settling_ms")
                  for q in ("serial", "parallel")] + [
            f"reduction_vs_reference_{m}_{n}" for m in ("rmse_nm", "rmse_settled_nm")
            for n in CONTROLLERS
        ]:  # fmt: skip
            v = [r[use_case].get(k) for r in rows]
            v = [x for x in v if x is not None]
            extra[k] = float(np.median(v)) if v else None
        med["other_medians"] = extra  # type: ignore[assignment]
        ok = {s: med[s]["median"] for s in ("serial", "parallel") if med[s]["median"] is not None}
        best = max(ok, key=ok.get) if ok else None
        out[use_case] = {
            **med, "better_sequence": best,
            "goal_pct": goal[use_case],
            "goal_met": bool(best is not None and ok[best] >= goal[use_case]),
        }  # fmt: skip
    return out


def plot(rows: list[dict], summary: dict, path: Path) -> Path:
    """Per-machine reductions of both sequences in both use cases, with the medians."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=False)
    names = [r["machine"] for r in rows]
    x = np.arange(len(rows))
    titles = {"vibration": "use case 1: RMS error at rest", "settling": "use case 2: settling time"}
    for ax, use_case in zip(axes, USE_CASES, strict=True):
        for k, (seq, colour) in enumerate((("serial", "tab:blue"), ("parallel", "tab:orange"))):
            v = [r[use_case][f"reduction_{seq}"] for r in rows]
            med = summary[use_case][seq]["median"]
            label = f"{seq} (median {'-' if med is None else f'{med:.2f}'} %)"
            ax.bar(x + (k - 0.5) * 0.38, [np.nan if a is None else a for a in v], 0.38,
                   color=colour, label=label)  # fmt: skip
        ax.axhline(summary[use_case]["goal_pct"], color="k", ls=":", lw=1, label="goal")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xticks(x, names, rotation=45, fontsize=8)
        ax.set_ylabel("reduction vs equally tuned linear (%)")
        ax.set_title(titles[use_case])
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--machines", nargs="+", default=list(MACHINES))
    ap.add_argument("--seed", type=int, default=0)
    # the job's GFA budget (GfbiSpec's defaults) unless given
    budget = GfbiSpec.model_fields
    ap.add_argument("--gfa-maxiter", type=int, default=budget["gfa_maxiter"].default)
    ap.add_argument("--gfa-popsize", type=int, default=budget["gfa_popsize"].default)
    ap.add_argument("--gfa-local-evals", type=int, default=budget["gfa_local_evals"].default)
    ap.add_argument("--out", default="runs/gfbi_population")
    ap.add_argument("--rescore", action="store_true",
                    help="validate the designs of <out>/rows.jsonl again, adding seed 002's "
                         "RMSE after settling (rows_rescored.jsonl)")  # fmt: skip
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.rescore:
        rows = [json.loads(x) for x in (out / "rows.jsonl").read_text().splitlines() if x]
        again = rescore(rows, args.seed)
        (out / "rows_rescored.jsonl").write_text("".join(json.dumps(r) + "\n" for r in again))
        for use_case in USE_CASES:
            for seq in ("serial", "parallel"):
                v = [r[use_case][f"reduction_rmse_settled_nm_{seq}"] for r in again]
                v = [x for x in v if x is not None]
                print(json.dumps({"use_case": use_case, "sequence": seq, "metric": "rmse_settled",
                                  "reductions": v, "median": float(np.median(v))}))  # fmt: skip
        return
    spec = {
        "gfa_maxiter": args.gfa_maxiter,
        "gfa_popsize": args.gfa_popsize,
        "gfa_local_evals": args.gfa_local_evals,
    }
    rows = []
    t0 = time.perf_counter()
    with (out / "rows.jsonl").open("w") as fh:
        for i, m in enumerate(args.machines):
            t1 = time.perf_counter()
            row = machine_row(m, args.seed, spec)
            row["seconds"] = round(time.perf_counter() - t1, 1)
            rows.append(row)
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            red = {u: {s: row[u][f"reduction_{s}"] for s in ("serial", "parallel")}
                   for u in USE_CASES}  # fmt: skip
            print(f"[{i + 1}/{len(args.machines)}] {m} {row['seconds']} s {red}", flush=True)
    summary = summarise(rows)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
    print(f"plot: {plot(rows, summary, out / 'population.png')}")


if __name__ == "__main__":
    main()
