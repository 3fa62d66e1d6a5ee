"""Summary of a job's MCAP log: the job, how far it got, the best controller, settling times.

Every settling time here is re-computed from the error traces in the log with
:mod:`optimizer.metrics` (DESIGN.md §5.1) and the job's error bound ``e_b``; the metrics the job
logged next to each experiment are only compared against, and a difference is reported.

Which experiments form the settling-time table:

- A finished job's result names each controller's validation experiment
  (``controllers.<name>.validation_id``): the tuned controller (the result's first, e.g. ESC or
  ESC-HIGS) and the baselines.
- A log without a result (crashed, or still running): the runner's validation experiments by
  their id ``<job>-val-<name>``, and, when the tuned controller has no validation yet (none was
  logged after a tuning experiment: baselines validate before the tuner starts), the tuning
  experiment with the shortest re-computed worst-case settling time as ``ESC*`` (best so far).
  A controller's second validation, on the task's own dwell (``<job>-task-<name>``), is
  neither a row nor a tuning experiment.
- Any further experiment asked for by index or id, named ``#<index>``.

A move that is still outside the bound at the end of its dwell has no settling time; the
window length (``end_of_dwell - t_m``) stands in for it, flagged ``settled = False``.
"""

from __future__ import annotations

import math
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from optimizer import metrics
from services.mcap_log import LogContents, LoggedExperiment, read_log

VALIDATION_MARK = "-val-"
# a controller's second validation, on the task's own dwell (its row is the -val- one's)
TASK_MARK = "-task-"
BEST_SO_FAR = "ESC*"
# Logged and re-computed settling times come from the same formula on the same samples; any
# difference beyond float rounding means the log or the metric changed.
_AGREE_ABS_S = 1e-12
_AGREE_REL = 1e-9


class ReplayError(ValueError):
    """A log or a request about it that cannot be summarised; the message names the field."""


@dataclass(frozen=True)
class ControllerRow:
    """One controller's experiment: per-move settling times (s) re-computed from its trace.

    ``settling_s``/``settled`` are None when the experiment has no trace to judge (tripped,
    rejected, error). ``logged_worst_s`` is the job's own metric (None when not logged).
    """

    name: str
    experiment_index: int
    experiment_id: str
    status: str
    theta: list[float] | None
    theta_names: list[str]
    moves: list[str]
    settling_s: list[float] | None
    settled: list[bool] | None
    worst_s: float | None
    logged_worst_s: float | None


@dataclass(frozen=True)
class Disagreement:
    """An experiment whose logged worst-case settling time differs from the re-computed one."""

    experiment_index: int
    experiment_id: str
    logged_s: float | None
    recomputed_s: float | None


@dataclass
class ReplaySummary:
    """What :func:`summarise` found; :meth:`to_json` gives plain JSON types (times in s)."""

    path: str
    job_id: str | None
    complete: bool
    n_lost_bytes: int
    e_b_m: float
    job: dict[str, Any]
    progress: dict[str, Any]
    best: dict[str, Any] | None
    table: list[ControllerRow] = field(default_factory=list)
    disagreements: list[Disagreement] = field(default_factory=list)
    n_checked: int = 0

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        return _finite(out)


def _finite(obj: Any) -> Any:
    """JSON has no inf/NaN: a non-finite float becomes None."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# ---------------------------------------------------------------------------- settling


def move_labels(x: LoggedExperiment) -> list[str]:
    """``r<rep>m<move> <distance> mm`` for every segment of the experiment's trajectory."""
    moves = x.request.trajectory.moves
    return [
        f"r{rep + 1}m{i + 1} {m.distance_m * 1e3:+g} mm"
        for rep in range(x.request.repetitions)
        for i, m in enumerate(moves)
    ]


def recompute(x: LoggedExperiment, e_b_m: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-move settling times (s) and settled flags from the logged error trace.

    None when the experiment has no trace a settling time can be read from (status not ok,
    or ``e`` not captured).
    """
    res = x.result
    if res.status != "ok" or res.e.size == 0:
        return None
    t_s = metrics.settling_times(res.e, res.fs_hz, res.segments, e_b_m)
    settled = np.ones(t_s.size, dtype=bool)
    settled[metrics.unsettled_moves(res.e, res.segments, e_b_m)] = False
    return t_s, settled


def _worst(per_move: tuple[np.ndarray, np.ndarray] | None) -> float:
    return math.inf if per_move is None else float(np.max(per_move[0]))


def _agree(logged: float, recomputed: float) -> bool:
    if not math.isfinite(logged) or not math.isfinite(recomputed):
        # the log writes inf as null (read back as NaN): both "no settling time" agree
        return not math.isfinite(logged) and not math.isfinite(recomputed)
    return abs(logged - recomputed) <= _AGREE_ABS_S + _AGREE_REL * abs(recomputed)


def _opt(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _row(name: str, x: LoggedExperiment, e_b_m: float, names: Sequence[str]) -> ControllerRow:
    per_move = recompute(x, e_b_m)
    logged = x.metrics.get("worst_settling_time_s")
    return ControllerRow(
        name=name,
        experiment_index=x.index,
        experiment_id=x.request.experiment_id,
        status=x.result.status,
        theta=None if x.theta is None else [float(v) for v in x.theta],
        theta_names=list(x.theta_names or names),
        moves=move_labels(x),
        settling_s=None if per_move is None else per_move[0].tolist(),
        settled=None if per_move is None else per_move[1].tolist(),
        worst_s=_opt(_worst(per_move)),
        logged_worst_s=None if logged is None else _opt(logged),
    )


# ---------------------------------------------------------------------------- the job


def _e_b(log: LogContents, override: float | None) -> float:
    if override is not None:
        if not (math.isfinite(override) and override > 0):
            raise ReplayError(f"e_b_m: must be finite and > 0 m, got {override!r}")
        return float(override)
    task = (log.spec or {}).get("task") or {}
    value = task.get("e_b_m", (log.result or {}).get("e_b_m"))
    if value is None:
        raise ReplayError("spec.task.e_b_m: not in the log; give the error bound (--e-b-m)")
    return float(value)


def job_summary(log: LogContents) -> dict[str, Any]:
    """The job as its spec describes it (the fields a reader needs, not the whole spec)."""
    spec = log.spec or {}
    axis, task = spec.get("axis") or {}, spec.get("task") or {}
    frf = spec.get("frf") or {}
    return {
        "name": spec.get("name", ""),
        "machine": axis.get("machine"),
        "axis": axis.get("axis"),
        "family": (spec.get("controller") or {}).get("family"),
        "task": {k: task.get(k) for k in ("kind", "distance_m", "move_time_s", "dwell_s")}
        | {"repetitions": task.get("repetitions"), "e_b_m": task.get("e_b_m")},
        "tau": spec.get("tau"),
        "budget": spec.get("budget"),
        "baselines": spec.get("baselines"),
        "seed": spec.get("seed"),
        "frf_source": frf.get("file") or ("measured" if log.frfs else None),
        "spec_logged": log.spec is not None,
    }


def _progress(log: LogContents, tuning: list[LoggedExperiment]) -> dict[str, Any]:
    phases = [e.message for e in log.events if e.kind == "phase"]
    last_it = log.iterations[-1] if log.iterations else None
    result = log.result or {}
    tuner = result.get("tuner") or {}
    return {
        "experiments": len(log.experiments),
        "tuning_experiments": len(tuning),
        "by_status": dict(Counter(x.result.status for x in log.experiments)),
        "complete": log.complete,
        "finished": log.result is not None,
        "last_phase": phases[-1] if phases else None,
        "last_event": log.events[-1].kind if log.events else None,
        "iterations": len(log.iterations),
        "tau_interval_s": None if last_it is None else [last_it.tau_lo_s, last_it.tau_hi_s],
        "best_j_m": None if last_it is None else _opt(last_it.best_j_m),
        "stop_reason": tuner.get("stop_reason"),
        "frfs": len(log.frfs),
    }


def _is_validation(x: LoggedExperiment) -> bool:
    return VALIDATION_MARK in x.request.experiment_id


def _is_tuning(x: LoggedExperiment) -> bool:
    eid = x.request.experiment_id
    return VALIDATION_MARK not in eid and TASK_MARK not in eid


def _validation_name(x: LoggedExperiment) -> str:
    return x.request.experiment_id.rsplit(VALIDATION_MARK, 1)[1].upper()


def _select(log: LogContents, e_b_m: float) -> list[tuple[str, LoggedExperiment]]:
    """(name, experiment) of the controllers to tabulate; see the module docstring."""
    by_id = {x.request.experiment_id: x for x in log.experiments}
    chosen: list[tuple[str, LoggedExperiment]] = []
    controllers = (log.result or {}).get("controllers") or {}
    for name, c in controllers.items():
        x = by_id.get(str((c or {}).get("validation_id")))
        if x is not None:
            chosen.append((name, x))
    if controllers:
        return chosen
    chosen = [(_validation_name(x), x) for x in log.experiments if _is_validation(x)]
    if _tuned_validation(log) is None:
        tuning = [x for x in log.experiments if _is_tuning(x)]
        scored = [(_worst(recompute(x, e_b_m)), x.index, x) for x in tuning]
        finite = [s for s in scored if math.isfinite(s[0])]
        if finite:
            chosen.insert(0, (BEST_SO_FAR, min(finite, key=lambda s: s[:2])[2]))
    return chosen


def _find(log: LogContents, ref: str) -> LoggedExperiment:
    for x in log.experiments:
        if x.request.experiment_id == ref:
            return x
    try:
        index = int(ref)
    except ValueError:
        raise ReplayError(f"experiment: no experiment with id {ref!r} in the log") from None
    for x in log.experiments:
        if x.index == index:
            return x
    raise ReplayError(
        f"experiment: index {index} not in the log (it holds {len(log.experiments)} experiments)"
    )


def _best(log: LogContents, table: list[ControllerRow]) -> dict[str, Any] | None:
    result = log.result or {}
    names = list(result.get("theta_names") or [])
    controllers = result.get("controllers") or {}
    # the runner lists the tuned controller first; without a result it is the validation
    # logged after the tuning experiments, or the best tuning experiment so far
    esc_name = next(iter(controllers), None)
    esc = controllers.get(esc_name) or {} if esc_name is not None else {}
    row = next((r for r in table if r.name == esc_name), None) if esc_name else None
    if row is None:
        tuned = _tuned_validation(log)
        tuned_id = BEST_SO_FAR if tuned is None else tuned.request.experiment_id
        row = next((r for r in table if tuned_id in (r.name, r.experiment_id)), None)
    theta = esc.get("theta") or (row.theta if row else None)
    if theta is None:
        return None
    return {
        "name": row.name if row else esc_name,
        "theta": [float(v) for v in theta],
        "theta_names": names or (row.theta_names if row else []),
        "experiment_id": row.experiment_id if row else None,
        "experiment_index": row.experiment_index if row else None,
        "worst_settling_s": row.worst_s if row else None,
        "from_result": bool(esc),
    }


def _tuned_validation(log: LogContents) -> LoggedExperiment | None:
    """The tuned controller's validation in a log without a result: the first validation logged
    after a tuning experiment (every baseline validates before the tuner starts), or None."""
    first = next((x.index for x in log.experiments if _is_tuning(x)), None)
    if first is None:
        return None
    return next((x for x in log.experiments if _is_validation(x) and x.index > first), None)


def summarise_contents(
    log: LogContents,
    path: str = "",
    extra: Sequence[str] = (),
    e_b_m: float | None = None,
) -> ReplaySummary:
    """Summary of already-read log contents; ``extra`` = experiment ids or indices to add."""
    e_b = _e_b(log, e_b_m)
    names = list((log.result or {}).get("theta_names") or [])
    tuning = [x for x in log.experiments if _is_tuning(x)]
    rows = [_row(name, x, e_b, names) for name, x in _select(log, e_b)]
    for ref in extra:
        x = _find(log, ref)
        rows.append(_row(f"#{x.index}", x, e_b, names))
    disagreements: list[Disagreement] = []
    n_checked = 0
    for x in log.experiments:
        if "worst_settling_time_s" not in x.metrics:
            continue
        n_checked += 1
        logged, ours = x.metrics["worst_settling_time_s"], _worst(recompute(x, e_b))
        if not _agree(logged, ours):
            disagreements.append(
                Disagreement(x.index, x.request.experiment_id, _opt(logged), _opt(ours))
            )
    return ReplaySummary(
        path=path,
        job_id=log.job_id,
        complete=log.complete,
        n_lost_bytes=log.n_lost_bytes,
        e_b_m=e_b,
        job=job_summary(log),
        progress=_progress(log, tuning),
        best=_best(log, rows),
        table=rows,
        disagreements=disagreements,
        n_checked=n_checked,
    )


def resolve_log_path(path: str | os.PathLike[str]) -> Path:
    """``path`` itself, or ``path/job.mcap`` for a job directory; ReplayError if neither exists."""
    p = Path(path)
    if p.is_dir():
        p = p / "job.mcap"
    if not p.is_file():
        raise ReplayError(f"log: {os.fspath(p)!r} does not exist")
    return p


def load(path: str | os.PathLike[str]) -> tuple[Path, LogContents]:
    """Read a job log (finished or crashed); ReplayError for a missing or non-MCAP file."""
    p = resolve_log_path(path)
    try:
        return p, read_log(p)
    except (ValueError, OSError) as exc:
        reason = str(exc).removeprefix("path: ")
        raise ReplayError(f"log: {reason}") from None


def summarise(
    path: str | os.PathLike[str], extra: Sequence[str] = (), e_b_m: float | None = None
) -> ReplaySummary:
    """Read and summarise the log at ``path`` (a ``.mcap`` file or a ``runs/<job>`` directory)."""
    p, log = load(path)
    return summarise_contents(log, os.fspath(p), extra, e_b_m)


# ---------------------------------------------------------------------------- text


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value * 1e3:.3f}"


def format_summary(s: ReplaySummary) -> str:
    """The summary as text for a terminal (times in ms, lengths in mm and µm)."""
    j, p = s.job, s.progress
    t = j["task"]
    lines = [f"job {s.job_id}" + (f" ({j['name']!r})" if j["name"] else "") + f"  log {s.path}"]
    if j["spec_logged"]:
        dist = t.get("distance_m")
        lines.append(
            f"  axis {j['machine']}/{j['axis']}, family {j['family']}, task {t.get('kind')} "
            f"{'-' if dist is None else f'{dist * 1e3:g}'} mm in "
            f"{_ms(t.get('move_time_s'))} ms + dwell {_ms(t.get('dwell_s'))} ms, "
            f"{t.get('repetitions')} repetition(s), e_b {s.e_b_m * 1e6:g} µm"
        )
        budget = j.get("budget") or {}
        lines.append(
            f"  budget {budget.get('max_experiments')} experiments, baselines "
            f"{', '.join(j.get('baselines') or []) or 'none'}, seed {j['seed']}, "
            f"FRF {j['frf_source']}"
        )
    else:
        lines.append("  (no job spec in the log)")
    state = "complete" if s.complete else f"unfinished ({s.n_lost_bytes} bytes torn off)"
    status = ", ".join(f"{n} {k}" for k, n in sorted(p["by_status"].items())) or "none"
    lines.append(
        f"progress: {state}, {'result logged' if p['finished'] else 'no result'}; "
        f"{p['experiments']} experiments ({status}), {p['tuning_experiments']} tuning; "
        f"last phase {p['last_phase']}"
    )
    if p["tau_interval_s"] is not None:
        lo, hi = p["tau_interval_s"]
        best_j = p["best_j_m"]
        lines.append(
            f"  last tau interval [{_ms(lo)}, {_ms(hi)}] ms after {p['iterations']} iterations, "
            f"best J {'-' if best_j is None else f'{best_j * 1e6:.3f} µm'}"
            + (f", stop: {p['stop_reason']}" if p["stop_reason"] else "")
        )
    if s.best is not None:
        b = s.best
        theta = " ".join(
            f"{n}={v:.6g}" for n, v in zip(b["theta_names"] or [], b["theta"], strict=False)
        ) or " ".join(f"{v:.6g}" for v in b["theta"])
        lines.append(
            f"best controller: {b['name']} {theta}  (experiment {b['experiment_index']} "
            f"{b['experiment_id']}, worst settling {_ms(b['worst_settling_s'])} ms)"
        )
    else:
        lines.append("best controller: none yet")
    lines.extend(_table(s))
    if s.disagreements:
        lines.append(f"logged settling times DISAGREE with the traces in {len(s.disagreements)}:")
        for d in s.disagreements:
            lines.append(
                f"  #{d.experiment_index} {d.experiment_id}: logged {_ms(d.logged_s)} ms, "
                f"re-computed {_ms(d.recomputed_s)} ms"
            )
    else:
        lines.append(f"logged settling times agree with the traces ({s.n_checked} checked)")
    return "\n".join(lines)


def _table(s: ReplaySummary) -> list[str]:
    if not s.table:
        return ["settling times: no controller experiment in the log yet"]
    n_moves = max(len(r.moves) for r in s.table)
    heads = max(s.table, key=lambda r: len(r.moves)).moves
    out = [f"settling time (ms) per move, re-computed from the traces (e_b {s.e_b_m * 1e6:g} µm):"]
    head = f"  {'controller':<10} {'exp':>4} " + "".join(f"{h:>14}" for h in heads)
    out.append(head + f"{'worst':>10}{'logged':>10}")
    for r in s.table:
        cells = []
        for i in range(n_moves):
            if r.settling_s is None or i >= len(r.settling_s):
                cells.append(f"{r.status if r.settling_s is None else '':>14}")
            else:
                mark = "" if r.settled[i] else "*"
                cells.append(f"{_ms(r.settling_s[i]) + mark:>14}")
        out.append(
            f"  {r.name:<10} {r.experiment_index:>4} " + "".join(cells)
            + f"{_ms(r.worst_s):>10}{_ms(r.logged_worst_s):>10}"
        )  # fmt: skip
    if any(r.settled and not all(r.settled) for r in s.table):
        out.append("  * not settled at the end of the dwell: the window length is shown")
    return out
