"""Validation of the FRF certificates against ground truth on population machines (issue 15).

Per machine: two FRFs measured through the HAL sim backend as a job measures them (the job's
identification at ``--rms`` N and a second one at half that amplitude, friction, noise and
quantisation on), the plant set built from them
(:func:`~optimizer.feasibility.uncertainty.plant_set`), and random PID + low-pass candidates
judged by :func:`~optimizer.feasibility.checkers.check_family` under every spec a job offers
(stability only; the job's 6.02 dB modulus margin). Truth from the true linearised model:
closed-loop eigenvalues and the peak ``|S|`` on a dense grid (1 mHz .. 0.49 fs, 4000 lines).

Candidates: ``--candidates`` log-uniform in the job box (:class:`PidFamily`'s default box) widened
3x per side (``lower / 3``, ``upper * 3``, the low-pass capped at 0.45 fs), and as many again in
the job box itself. Counts per spec: ``unstable_accepts`` (must be 0), ``s_bound_accepts``
(accepted with a true peak ``|S|`` above the bound + 0.5 dB; must be 0), false-reject rates
(rejected among the truly feasible: stable and, with a bound, true peak ``|S|`` <= bound), and
the false rejects by their first reason (``false_reject_reasons``, numbers blanked).

Command (one JSON line)::

    .venv/bin/python -m optimizer.studies.certificate_validation --machines wb-101 wb-102 \
        --candidates 500 --json

(the README's figures: ``--machines wb-201 wb-202 wb-203 wb-204 wb-205 --candidates 2500``,
machines no test uses)
"""

from __future__ import annotations

import argparse
import json
import re
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from optimizer.families.pid import PID_LOWER, PID_UPPER, PidFamily
from optimizer.feasibility.checkers import check_family
from optimizer.feasibility.robustness import SIX_DB, FeasibilitySpec
from optimizer.feasibility.uncertainty import PlantSet, plant_set
from optimizer.frf_data import Frd
from optimizer.identification import identification_request

SPECS: dict[str, FeasibilitySpec] = {
    "stability": FeasibilitySpec(modulus_margin_db=None),
    "job": FeasibilitySpec(modulus_margin_db=SIX_DB),
}
S_TOLERANCE_DB = 0.5
WIDEN = 3.0


def second_amplitude_rms(rms_n: float) -> float:
    """The second identification's excitation (N RMS): half the job's."""
    return 0.5 * rms_n


def measure_plant_set(
    axis, rms_n: float = 40.0, seed: int = 0, f_min_hz: float = 10.0, f_max_hz: float = 4000.0,
    lines: int = 300, tag: str = "val",
) -> PlantSet:  # fmt: skip
    """The job's FRF and the second one at :func:`second_amplitude_rms` on an activated HAL axis
    (any :class:`~hal.axis.Axis`), as the plant set the certificate covers."""
    fs = axis.info().fs_hz
    frfs = []
    for k, rms in enumerate((rms_n, second_amplitude_rms(rms_n))):
        req = identification_request(f"{tag}-frf-{k}", fs, f_min_hz, f_max_hz, lines, rms, seed + k)
        res = axis.measure_frf(req)
        if res.status != "ok":
            raise RuntimeError(f"frf at {rms:g} N: {res.status} {res.reason}")
        frfs.append(Frd(res.frequencies_hz, res.response, res.variance))
    return plant_set(frfs[0], frfs[1])


def widened_box(widen: float = WIDEN, fs: float = 10_000.0) -> tuple[np.ndarray, np.ndarray]:
    """The job box widened ``widen`` x per side (log), the low-pass kept below 0.45 fs."""
    hi = PID_UPPER * widen
    hi[3] = min(hi[3], 0.45 * fs)
    return PID_LOWER / widen, hi


def true_sensitivity_peak_db(
    true_frf: np.ndarray, f_hz: np.ndarray, family, theta: np.ndarray, batch: int = 250
) -> np.ndarray:
    """Peak ``|S|`` (dB) of ``family(theta)`` on the true plant response ``true_frf`` at
    ``f_hz``, per candidate."""
    out = []
    for i in range(0, theta.shape[0], batch):
        c = family.frequency_response(theta[i : i + batch], f_hz)
        out.append(-20 * np.log10(np.min(np.abs(1.0 + c * true_frf[None, :]), axis=1)))
    return np.concatenate(out)


@dataclass(frozen=True)
class Truth:
    """Per candidate: stable (eigenvalues), peak ``|S|`` in dB (dense true FRF)."""

    stable: np.ndarray
    s_peak_db: np.ndarray


def judge_truth(stage, family, theta: np.ndarray, f_hz: np.ndarray, p_true: np.ndarray) -> Truth:
    from hal.backends.sim import to_description  # the study wires the simulator, like headline

    stable = np.array([stage.is_closed_loop_stable(to_description(family.to_description(t)))
                       for t in theta])  # fmt: skip
    return Truth(stable, true_sensitivity_peak_db(p_true, f_hz, family, theta))


def reject_reasons(rejected: np.ndarray, reasons: list[list[str]]) -> dict[str, int]:
    """How many of the ``rejected`` candidates fail first by each reason (numbers blanked, so
    one reason is one key), most frequent first."""
    counts = Counter(re.sub(r"-?\d[\d.e+-]*", "#", reasons[i][0]) for i in np.flatnonzero(rejected))
    return dict(counts.most_common())


def spec_counts(
    accepted: np.ndarray, truth: Truth, spec: FeasibilitySpec, reasons: list[list[str]]
) -> dict:
    """The confusion counts of one spec on one candidate set, and the false rejects' reasons."""
    bound = spec.modulus_margin_db
    feasible = truth.stable & (True if bound is None else truth.s_peak_db <= bound)
    over = (
        np.zeros_like(accepted)
        if bound is None
        else accepted & truth.stable & (truth.s_peak_db > bound + S_TOLERANCE_DB)
    )
    n_feas = int(np.sum(feasible))
    fr = int(np.sum(feasible & ~accepted))
    return {
        "accepted": int(np.sum(accepted)),
        "truly_feasible": n_feas,
        "unstable_accepts": int(np.sum(accepted & ~truth.stable)),
        "s_bound_accepts": int(np.sum(over)),
        "false_rejects": fr,
        "false_reject_rate": round(fr / n_feas, 4) if n_feas else None,
        "false_reject_reasons": reject_reasons(feasible & ~accepted, reasons),
        "true_peak_s_db_max_accepted": (
            round(float(np.max(truth.s_peak_db[accepted & truth.stable])), 2)
            if np.any(accepted & truth.stable)
            else None
        ),
    }


def validate_machine(machine: str, n: int, seed: int = 0, rms_n: float = 40.0) -> dict:
    """All counts of one machine (see the module docstring)."""
    from hal.backends.sim import SimAxis

    axis = SimAxis(machine)
    axis.configure()
    axis.activate()
    try:
        fs = axis.info().fs_hz
        pset = measure_plant_set(axis, rms_n, seed, tag=f"val-{machine}")
        stage = axis.stage
    finally:
        axis.shutdown()
    f_true = np.geomspace(1e-3, 0.49 * fs, 4000)
    p_true = stage.true_frf(f_true)
    rng = np.random.default_rng(seed + 7919)
    boxes = {"widened": widened_box(fs=fs), "box": (PID_LOWER, PID_UPPER)}
    out: dict = {"plant": pset.summary(), "specs": []}
    per_box = {}
    for label, (lo, hi) in boxes.items():
        fam = PidFamily(fs, lower=lo, upper=hi)
        theta = fam.from_unit(rng.random((n, fam.dim)))
        truth = judge_truth(stage, fam, theta, f_true, p_true)
        per_box[label] = {}
        for name, spec in SPECS.items():
            rep = check_family(pset.plant, fam, theta, spec, pset)
            per_box[label][name] = spec_counts(rep.feasible, truth, spec, rep.reasons)
    for name in SPECS:
        w, b = per_box["widened"][name], per_box["box"][name]
        out["specs"].append({"spec": name, "widened": w, "box": b})
    out["unstable_accepts"] = sum(
        s[k]["unstable_accepts"] for s in out["specs"] for k in ("widened", "box")
    )
    out["s_bound_accepts"] = sum(
        s[k]["s_bound_accepts"] for s in out["specs"] for k in ("widened", "box")
    )
    job = per_box["widened"]["job"], per_box["box"]["job"]
    out["false_reject_rate_widened"] = job[0]["false_reject_rate"]
    out["false_reject_rate_box"] = job[1]["false_reject_rate"]
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--machines", nargs="+", default=["wb-101", "wb-102"])
    ap.add_argument("--candidates", type=int, default=500, help="per machine and box")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rms", type=float, default=40.0, help="the job's excitation (N RMS)")
    ap.add_argument("--json", action="store_true", help="one JSON line (else indented)")
    args = ap.parse_args(argv)
    if args.candidates < 1:
        ap.error("--candidates: must be >= 1")
    t0 = time.perf_counter()
    res = {
        "machines": {
            m: validate_machine(m, args.candidates, args.seed + 101 * k, args.rms)
            for k, m in enumerate(args.machines)
        }
    }
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(res) if args.json else json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
