"""The job's tuner against general-purpose tuners, experiment for experiment (issue 18).

Every method minimises the same thing on the same problem (:mod:`tuning_problem`: a ``pid`` job
on an in-process simulated axis, two identifications, the robust certificate):

- ``esc``: the job's default tuner (:class:`~optimizer.tuning.esc.EscMethod` as the ``pid``
  family sets it up: the cascaded settling-time tuner);
- ``direct``: the project's modified DIRECT on the settling time itself, without the cascade;
- ``tpe`` / ``gp``: Optuna's TPE and GP samplers (the certificate's verdict told as a constraint,
  ``Trial.set_constraint``), ``cmaes``: CMA-ES (:func:`~optimizer.cmaes_search.run_cmaes`; a
  rejected sample is resampled), from the box's centre as a user would run it;
- ``cmaes-job`` / ``direct-job``: not peers but a job's ``tuner = "cmaes"`` / ``"direct"``
  (:mod:`optimizer.tuning.black_box` through the same lab as ``esc``: they measure the
  baselines' designs first too); not in the default ``--methods``.

The peers search the unit cube of the same box (log-scaled where the family is) and see the
worst-case settling time (s) of the tuning window of each experiment (an unsettled move counts
as the window, 0.1 s). Every candidate goes through the certificate first; a rejected one gets
no experiment and is free (TPE/GP are told the window as its value and a violated constraint;
at most ``free_per_experiment`` free candidates per experiment, so no method loops for ever).
Experiments go through :meth:`SettlingTuner.measure`, the request the job's tuner sends.

A run lasts ``max(budgets)`` experiments; the best controller measured within the first ``b``
(the smallest tuning-window settling time, as the tuner reports) is validated at every budget
``b`` in the job's 200 ms window (``validated_ms``) and on the task's own 100 ms dwell
(``task_ms``, a job's ``task_settling_ms``: after the shorter rest a slow tail of the loop
carries into the next move; README, the dwell carry-over), two separate experiments with the
validation's noise seed, not counted. The summary, table and plot are made for each measure.
Every method is sequential and none looks at the total budget, so its first ``b`` experiments
are those of a run with budget ``b``.

Command (needs the ``study`` extra: ``pip install -e '.[study]'``, torch from its CPU wheel)::

    nice -n 10 .venv/bin/python -m optimizer.studies.tuner_comparison \\
        --machines wb-ref wb-001 wb-002 wb-003 wb-004 --seeds 0 1 2 --out runs/tuner-comparison
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from optimizer.cmaes_search import run_cmaes
from optimizer.direct_search import run_direct
from optimizer.settling_objective import ObjectiveSpent, SettlingObjective
from optimizer.settling_tuner import SettlingTuner, TunerCallbacks
from optimizer.studies.tuning_problem import TuningProblem, build_problem, validate, with_budget
from optimizer.tuning.black_box import CmaesMethod, DirectMethod
from optimizer.tuning.method import Design

__all__ = [
    "METHODS",
    "PEER_MODULES",
    "objective",
    "run_method",
    "compare",
    "summarise",
    "missing_study_packages",
]

BUDGETS = (100, 200, 400, 800)
#: the validations a row holds: the job's 200 ms window, the task's own dwell
_MEASURES = {
    "validated_ms": "validated (200 ms window)",
    "task_ms": "validated on the task's dwell",
}
METHODS = ("esc", "direct", "tpe", "gp", "cmaes")
#: the methods run as a job runs its tuner (the rest are peers on the black box)
JOB_TUNERS = ("esc", "cmaes-job", "direct-job")
#: the packages a peer needs (the ``study`` extra of pyproject.toml)
PEER_MODULES = {"tpe": ("optuna",), "gp": ("optuna", "torch"), "cmaes": ("cma",)}


def missing_study_packages(methods: tuple[str, ...]) -> list[str]:
    """The packages the ``methods`` need that are not installed (the ``study`` extra)."""
    import importlib.util

    need = sorted({m for name in methods for m in PEER_MODULES.get(name, ())})
    return [m for m in need if importlib.util.find_spec(m) is None]


def objective(
    problem: TuningProblem, budget: int, name: str, free_per_experiment: int
) -> SettlingObjective:
    """The peers' black box on ``problem`` (:class:`SettlingObjective`, what a job's ``cmaes``
    tuner sees): ``budget`` experiments under the experiment ids ``<job>-<name>-e…``."""
    cfg = with_budget(problem.config, budget, f"{problem.config.job_id}-{name}")
    tuner = SettlingTuner(
        problem.client, problem.setup.search, problem.ctx.plant, problem.trajectory,
        problem.ctx.spec, cfg, TunerCallbacks(), problem.setup.certificate,
    )  # fmt: skip
    return SettlingObjective(tuner, free_per_experiment)


def _best_by_budget(trace: list[tuple[float, np.ndarray]], budgets: tuple[int, ...]) -> list[Any]:
    """The best ``(settling s, theta)`` within the first ``b`` experiments, per budget."""
    out: list[Any] = []
    for b in budgets:
        head = trace[:b]
        out.append(None if not head else min(head, key=lambda t: t[0]))
    return out


# ---------------------------------------------------------------------- the methods
def _job_tuner(
    problem: TuningProblem, budget: int, method: str
) -> tuple[list[tuple[float, np.ndarray]], Design]:
    """A job's tuner (``esc``: the pid setup's default; ``cmaes-job`` / ``direct-job``:
    ``tuner = "cmaes"`` / ``"direct"``) through a lab with ``budget`` experiments and the
    baselines' designs, as a job runs it: every experiment's ``(settling s, theta)`` in order
    and the tuner's design."""
    tuner = problem.setup.tuner
    if method != "esc":
        setup = problem.setup
        cls = CmaesMethod if method == "cmaes-job" else DirectMethod
        tuner = cls(setup.search, setup.certificate, tuner.bound_ratio)
    trace: list[tuple[float, np.ndarray]] = []

    def on_exp(d: dict) -> None:
        m = d["measurement"]
        ts = m.settling_time_s if math.isfinite(m.settling_time_s) else math.inf
        trace.append((ts, np.asarray(m.theta, float)))

    cfg = with_budget(problem.config, budget, f"{problem.config.job_id}-{method}")
    design = tuner.design(problem.ctx, problem.lab(cfg, TunerCallbacks(on_experiment=on_exp)))
    return trace, design


#: stop reasons that depend on the budget: a run that stopped otherwise ended on its own
_BUDGET_STOPS = ("max_experiments", "max_wall_s", "free_candidates")


def _job_by_budget(
    problem: TuningProblem, method: str, budgets: tuple[int, ...], cap: int
) -> tuple[list[Any], list[tuple[float, np.ndarray]], float]:
    """A job's tuner's design at each budget (``(settling s, theta)``, None beyond ``cap``),
    the largest run's experiments and the runs' wall time (s). A job's tuner keeps part of its
    budget for its confirmation experiments, so unlike the peers its first ``b`` experiments
    are not a run with budget ``b``: each budget is its own run, and a run that ended on its
    own (not at its budget) stands for every larger budget too (the tuners are deterministic)."""
    t0 = time.perf_counter()
    out: list[Any] = []
    trace: list[tuple[float, np.ndarray]] = []
    ended: Any = None
    for b in budgets:
        if b > cap:
            out.append(None)
            continue
        if ended is None:
            trace, design = _job_tuner(problem, b, method)
            ts = design.summary["settling_time_s"]
            best = (math.inf if ts is None else ts, np.asarray(design.theta, float))
            # the free-candidate allowance grows with the budget too (SettlingObjective)
            if design.summary["stop_reason"] not in _BUDGET_STOPS:
                ended = best
            out.append(best)
        else:
            out.append(ended)
    return out, trace, time.perf_counter() - t0


def _optuna(obj: SettlingObjective, seed: int, kind: str) -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)

    if kind == "tpe":
        sampler: Any = optuna.samplers.TPESampler(seed=seed)
    else:
        sampler = optuna.samplers.GPSampler(seed=seed)
    study = optuna.create_study(direction="minimize", sampler=sampler)
    while True:
        trial = study.ask()
        u = np.array([trial.suggest_float(f"u{i}", 0.0, 1.0) for i in range(obj.dim)])
        v = obj.value(u)
        # rejected: no experiment; the window as its value and a violated constraint
        trial.set_constraint("certificate", 0.0 if v is not None else 1.0)
        study.tell(trial, obj.window_s if v is None else v)


_PEERS: dict[str, Callable[[SettlingObjective, int], object]] = {
    "direct": run_direct,
    "tpe": lambda o, s: _optuna(o, s, "tpe"),
    "gp": lambda o, s: _optuna(o, s, "gp"),
    "cmaes": run_cmaes,
}


def run_method(
    problem: TuningProblem, method: str, budget: int, seed: int, free_per_experiment: int = 50
) -> tuple[list[tuple[float, np.ndarray]], float]:
    """One run of ``method`` on ``problem``: the (settling s, theta) of every experiment in
    order, and the wall time (s)."""
    t0 = time.perf_counter()
    if method in JOB_TUNERS:
        return _job_tuner(problem, budget, method)[0], time.perf_counter() - t0
    obj = objective(problem, budget, method, free_per_experiment)
    try:
        _PEERS[method](obj, seed)
    except ObjectiveSpent:
        pass
    return obj.trace, time.perf_counter() - t0


def compare(
    machines: list[str],
    seeds: list[int],
    methods: tuple[str, ...] = METHODS,
    budgets: tuple[int, ...] = BUDGETS,
    out: Path | None = None,
    progress: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True),
    caps: dict[str, int] | None = None,
) -> list[dict[str, Any]]:
    """Every method on every machine and seed; one row per (machine, seed, method) with the
    validated settling time (ms) at each budget (None beyond the method's budget cap in
    ``caps``: the run was stopped there to save time) and the run's CPU time ``cpu_s``
    (``time.process_time``: the method and the in-process simulated experiments). Rows are
    appended to ``out/rows.jsonl`` as they finish (a killed study keeps what it measured; a
    rerun skips those rows)."""
    missing = missing_study_packages(methods)
    if missing:
        raise SystemExit(
            f"tuner_comparison: missing {', '.join(missing)} for {', '.join(methods)}; "
            "install the study extra: .venv/bin/pip install -e '.[study]' "
            "(torch: pip install torch==2.13.0, the CPU wheel)"
        )
    rows: list[dict[str, Any]] = []
    done: set[tuple[str, int, str]] = set()
    path = None if out is None else out / "rows.jsonl"
    if path is not None:
        out.mkdir(parents=True, exist_ok=True)  # type: ignore[union-attr]
        if path.exists():
            for line in path.read_text().splitlines():
                r = json.loads(line)
                rows.append(r)
                done.add((r["machine"], r["seed"], r["method"]))
    top = max(budgets)
    caps = dict(caps or {})
    for seed in seeds:
        for machine in machines:
            todo = [m for m in methods if (machine, seed, m) not in done]
            if not todo:
                continue
            t0 = time.perf_counter()
            problem = build_problem(machine, seed, max_experiments=top)
            progress(f"{machine} seed {seed}: problem set up in {time.perf_counter() - t0:.1f} s")
            for method in todo:
                cap = min(top, caps.get(method, top))
                cpu0 = time.process_time()
                if method in JOB_TUNERS:
                    best, trace, wall = _job_by_budget(problem, method, budgets, cap)
                else:
                    trace, wall = run_method(problem, method, cap, seed)
                    # a budget beyond the method's cap was not run: None, not its last value
                    best = [
                        x if b <= cap else None
                        for b, x in zip(budgets, _best_by_budget(trace, budgets), strict=True)
                    ]
                cpu = time.process_time() - cpu0
                validated: dict[bytes, tuple[float, float]] = {}
                val_ms: list[float | None] = []
                task_ms: list[float | None] = []
                tune_ms: list[float | None] = []
                for b, item in zip(budgets, best, strict=True):
                    if item is None:
                        val_ms.append(None)
                        task_ms.append(None)
                        tune_ms.append(None)
                        continue
                    k = np.asarray(item[1], float).tobytes()
                    if k not in validated:
                        eid = f"{problem.config.job_id}-{method}-val{b}"
                        validated[k] = (
                            validate(problem, item[1], eid),
                            validate(problem, item[1], f"{eid}-task",
                                     dwell_s=problem.defaults.dwell_s),
                        )  # fmt: skip
                    v, vt = validated[k]
                    val_ms.append(_ms(v))
                    task_ms.append(_ms(vt))
                    tune_ms.append(_ms(item[0]))
                ts = np.array([t[0] for t in trace])
                row = {
                    "machine": machine, "seed": seed, "method": method,
                    "budgets": list(budgets), "validated_ms": val_ms, "task_ms": task_ms,
                    "tuning_ms": tune_ms,
                    "cap": cap,
                    "experiments": len(trace), "wall_s": round(wall, 1), "cpu_s": round(cpu, 2),
                    "best_curve_ms": [round(1e3 * x, 3) for x in np.minimum.accumulate(ts)]
                    if ts.size else [],
                    "theta": None if best[-1] is None else [float(x) for x in best[-1][1]],
                }  # fmt: skip
                rows.append(row)
                if path is not None:
                    with path.open("a") as fh:
                        fh.write(json.dumps(row) + "\n")
                progress(
                    f"  {method:6s} {len(trace):4d} experiments {wall:6.1f} s  validated ms "
                    + " ".join("-" if v is None else f"{v:.2f}" for v in val_ms)
                )
    return rows


def _ms(seconds: float) -> float | None:
    """Seconds as ms to the microsecond; None for an unsettled (infinite) time."""
    return round(1e3 * seconds, 3) if math.isfinite(seconds) else None


def _median(values: list[float | None]) -> float | None:
    v = [math.inf if x is None else x for x in values]
    if not v:
        return None
    m = float(np.median(v))
    return m if math.isfinite(m) else None


def _median_bounds(
    rs: list[dict[str, Any]], measure: str, i: int, budget: int
) -> tuple[float, float | None, int] | None:
    """Where some of the runs ``rs`` were capped below ``budget`` (not run that far): the
    lowest and highest median over all of them the missing values allow (ms; None: no upper
    bound) and how many ran; None where all ran, or too few for a lower bound. A run's
    unsettled value (None) counts as infinitely slow, as in the median."""
    ran = [r for r in rs if budget <= r.get("cap", budget)]
    missing = len(rs) - len(ran)
    if not ran or not missing:
        return None
    vals = [math.inf if r[measure][i] is None else r[measure][i] for r in ran]
    lo = float(np.median(vals + [-math.inf] * missing))
    hi = float(np.median(vals + [math.inf] * missing))
    if not math.isfinite(lo):
        return None
    return lo, (hi if math.isfinite(hi) else None), len(ran)


def summarise(rows: list[dict[str, Any]], measure: str = "validated_ms") -> dict[str, Any]:
    """Per machine: the best settling time known (ms, over all methods, budgets and seeds), the
    median over seeds of every method at every budget, and experiments to within 2 %, all of
    ``measure`` (``validated_ms``: the 200 ms window; ``task_ms``: the task's dwell; rows
    without it are left out)."""
    out: dict[str, Any] = {}
    rows = [r for r in rows if measure in r]
    for machine in dict.fromkeys(r["machine"] for r in rows):
        mine = [r for r in rows if r["machine"] == machine]
        budgets = mine[0]["budgets"]
        known = min((v for r in mine for v in r[measure] if v is not None), default=math.inf)
        per: dict[str, Any] = {}
        for method in dict.fromkeys(r["method"] for r in mine):
            rs = [r for r in mine if r["method"] == method]
            med = [_median([r[measure][i] for r in rs]) for i in range(len(budgets))]
            within = [
                next(
                    (
                        b
                        for b, v in zip(budgets, r[measure], strict=True)
                        if v is not None and v <= 1.02 * known
                    ),
                    None,
                )  # fmt: skip
                for r in rs
            ]
            cap = min(r.get("cap", max(budgets)) for r in rs)
            bounds = [_median_bounds(rs, measure, i, b) for i, b in enumerate(budgets)]
            per[method] = {"median_ms": med, "budget_to_within_2pct": within, "cap": cap,
                           "median_bounds_ms": bounds}  # fmt: skip
        out[machine] = {"best_known_ms": known, "budgets": budgets, "methods": per,
                        "measure": measure}  # fmt: skip
    return out


def format_table(summary: dict[str, Any]) -> str:
    """Markdown: median validated settling time (ms) per machine, method and budget."""
    lines = []
    for machine, s in summary.items():
        b = s["budgets"]
        lines.append(f"**{machine}** (best known {s['best_known_ms']:.2f} ms)\n")
        lines.append("| method | " + " | ".join(f"{x} exp." for x in b) + " | within 2 % at |")
        lines.append("| --- " * (len(b) + 2) + "|")
        for method, m in s["methods"].items():
            cells = ["-" if v is None else f"{v:.2f}" for v in m["median_ms"]]
            bounds = m.get("median_bounds_ms") or [None] * len(b)
            cells = [
                c if b_ <= m["cap"] else _bounded_cell(bd, len(m["budget_to_within_2pct"]))
                for c, b_, bd in zip(cells, b, bounds, strict=True)
            ]
            w = ", ".join("-" if x is None else str(x) for x in m["budget_to_within_2pct"])
            lines.append(f"| {method} | " + " | ".join(cells) + f" | {w} |")
        lines.append("")
    return "\n".join(lines)


def _bounded_cell(bounds: Any, n: int) -> str:
    """A budget some runs were not run to: the median's bounds and ``k/n`` runs, else n/r."""
    if bounds is None:
        return "n/r"
    lo, hi, k = bounds
    return f">= {lo:.2f} ({k}/{n})" if hi is None else f"{lo:.2f}-{hi:.2f} ({k}/{n})"


def plot(rows: list[dict[str, Any]], summary: dict[str, Any], path: Path) -> Path:
    """Best validated settling time vs experiments: one panel per machine, the median over
    seeds per method with its range, the best known value and the 2 % band (of the summary's
    measure); where not every seed ran a budget, the bounds of the median (a bar from its
    lower bound, an open triangle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    machines = list(summary)
    measure = summary[machines[0]]["measure"]
    fig, axes = plt.subplots(1, len(machines), figsize=(4.2 * len(machines), 3.8), squeeze=False)
    for ax, machine in zip(axes[0], machines, strict=True):
        s = summary[machine]
        b = np.array(s["budgets"])
        for method in s["methods"]:
            rs = [r for r in rows if r["machine"] == machine and r["method"] == method]
            v = np.array([[np.nan if x is None else x for x in r[measure]] for r in rs])
            m = s["methods"][method]
            med = np.array([np.nan if x is None else x for x in m["median_ms"]])
            med[b > m["cap"]] = np.nan  # not every seed ran that far: its bounds below
            (line,) = ax.plot(b, med, "o-", label=method)
            ax.fill_between(b, np.nanmin(v, axis=0), np.nanmax(v, axis=0), alpha=0.15,
                            color=line.get_color())  # fmt: skip
            for x, bd in zip(b, m.get("median_bounds_ms") or [None] * b.size, strict=True):
                if bd is not None and x > m["cap"]:
                    top = bd[0] if bd[1] is None else bd[1]
                    ax.plot([x, x], [bd[0], top], "-", color=line.get_color(), lw=2)
                    ax.plot([x], [bd[0]], "^", mfc="none", color=line.get_color())
        k = s["best_known_ms"]
        ax.axhspan(k, 1.02 * k, color="k", alpha=0.15, label="best known + 2 %")
        ax.set_xscale("log")
        ax.set_xticks(b, [str(x) for x in b])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(machine)
        ax.set_xlabel("experiments")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("worst settling time (ms)")
    fig.suptitle(f"best controller after n experiments, {_MEASURES[measure]}; median over seeds")
    # one legend for every method drawn on any machine (a capped peer may miss the last one)
    labels: dict[str, Any] = {}
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            labels.setdefault(lab, h)
    axes[0][-1].legend(list(labels.values()), list(labels), fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machines", nargs="+", default=["wb-ref", "wb-001", "wb-002", "wb-003",
                                                      "wb-004"])  # fmt: skip
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--methods", nargs="+", default=list(METHODS),
                    choices=(*METHODS, "cmaes-job", "direct-job"))  # fmt: skip
    ap.add_argument("--budgets", nargs="+", type=int, default=list(BUDGETS))
    ap.add_argument("--out", type=Path, default=Path("runs/tuner-comparison"))
    ap.add_argument(
        "--cap",
        nargs="*",
        default=[],
        metavar="METHOD=N",
        help="stop METHOD after N experiments (its larger budgets are not run)",
    )
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="table and plot from OUT/rows.jsonl without running anything",
    )
    args = ap.parse_args(argv)
    try:
        caps = {k: int(v) for k, v in (c.split("=", 1) for c in args.cap)}
    except ValueError:
        ap.error("--cap: expected METHOD=N, e.g. gp=200")
    if args.report_only:
        rows = [json.loads(x) for x in (args.out / "rows.jsonl").read_text().splitlines()]
    else:
        rows = compare(args.machines, args.seeds, tuple(args.methods), tuple(args.budgets),
                       args.out, caps=caps)  # fmt: skip
    for measure, label in _MEASURES.items():
        summary = summarise(rows, measure)
        if not summary:
            continue  # rows of an older study: no task-dwell validation
        tail = "" if measure == "validated_ms" else "_task"
        (args.out / f"summary{tail}.json").write_text(json.dumps(summary, indent=1))
        table = format_table(summary)
        (args.out / f"table{tail}.md").write_text(table)
        png = plot(rows, summary, args.out / f"tuner_comparison{tail}.png")
        print(f"## {label}\n\n{table}")
        print(f"plot: {png}", file=sys.stderr)


if __name__ == "__main__":
    main()
