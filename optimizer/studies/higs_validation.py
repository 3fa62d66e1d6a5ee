"""Validation of the HIGS circle certificate against time-domain simulations (issue 6).

Claim to check: no certified candidate diverges or limit-cycles. Price to report: how many
simulation-stable candidates the certificate does not certify (its conservatism), split into
'uncertified' (circle test failed) and 'rejected' (a necessary condition failed — these should
essentially all be unstable in simulation).

The time-domain judgement is a callable on the controller message supplied by the caller (a test
or a bench with a simulated axis), so this module imports no simulator. :func:`decays` is the
trace criterion such a callable can use.

Bench (full sample, simulated axes through the HAL, nonlinear plant, no noise)::

    .venv/bin/python -m optimizer.studies.higs_validation --certified 500 \
        --machines wb-001 wb-002                      # seed 001's family
    .venv/bin/python -m optimizer.studies.higs_validation --certified 500 \
        --machines wb-001 wb-002 --parallel-lag --dwell 30   # the job default's family

It judges stability, not the drive: the force limit is raised to ``--max-force`` so that a
stable high-gain loop saturating the 300 N default is not counted as unstable, and the rest
floor is 1 nm (friction leaves nm offsets that drift slowly). The linear-plant validation of the
same claim is ``HIGS_VALIDATION_N=500 .venv/bin/python -m pytest -q -s
tests/test_higs_certificate.py -k no_certified``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.messages import ControllerMsg
from optimizer.families.higs import HigsFamily, HigsShapeFamily
from optimizer.feasibility.circle import (
    CERTIFIED,
    REJECTED,
    UNCERTIFIED,
    CircleOptions,
    certify_family,
)
from optimizer.frf_data import Frd


def decays(
    e: np.ndarray, start: int, stop: int, ratio: float = 0.7, floor_m: float = 1e-10
) -> bool:
    """Does the error ``e`` (m) in the dwell ``[start, stop)`` (samples) come to rest?

    The dwell is cut in five windows; with ``a``, ``b`` the standard deviations (about the
    window mean) of the fourth and the last window and ``ma``, ``mb`` their means, the trace
    comes to rest when it is finite, ``b <= floor_m`` or ``b < ratio a`` (no sustained
    oscillation: a limit cycle keeps ``b ~ a``, divergence gives ``b > a``), and
    ``|mb| <= |ma| + floor_m`` (no drift away). A constant offset left by friction (stiction) is
    at rest. An exponential decay with time constant ``tau`` gives ``b / a = exp(-T / (5 tau))``:
    choose the dwell ``T`` so that the slowest stable loop passes.
    """
    seg = np.asarray(e[start:stop], float)
    if seg.size < 10:
        raise ValueError(f"start/stop: dwell of {seg.size} samples is too short (>= 10)")
    if not np.all(np.isfinite(seg)):
        return False
    w = seg.size // 5
    wa, wb = seg[3 * w : 4 * w], seg[4 * w :]
    a, b = float(np.std(wa)), float(np.std(wb))
    still = b <= floor_m or b < ratio * a
    return still and abs(float(np.mean(wb))) <= abs(float(np.mean(wa))) + floor_m


@dataclass(frozen=True)
class CertificateValidation:
    """Counts over the sampled candidates of one plant. ``status`` and ``sim_stable`` per
    candidate; ``certified_unstable`` must be 0."""

    label: str
    status: np.ndarray
    sim_stable: np.ndarray

    def count(self, status: str, sim_stable: bool | None = None) -> int:
        m = self.status == status
        if sim_stable is not None:
            m &= self.sim_stable == sim_stable
        return int(np.sum(m))

    @property
    def certified_unstable(self) -> int:
        return self.count(CERTIFIED, False)

    def summary(self) -> dict[str, int | str]:
        out: dict[str, int | str] = {"plant": self.label, "sampled": int(self.status.size)}
        for s in (CERTIFIED, UNCERTIFIED, REJECTED):
            out[s] = self.count(s)
            out[f"{s}_sim_stable"] = self.count(s, True)
        out["certified_sim_unstable"] = self.certified_unstable
        return out


def validate_certificate(
    family: HigsFamily,
    plant: Frd,
    theta: np.ndarray,
    truth: Callable[[ControllerMsg], bool],
    label: str = "",
    options: CircleOptions | None = None,
) -> CertificateValidation:
    """Certify ``theta (n, d)`` on ``plant`` (certificate ``options``) and judge each candidate
    with ``truth``."""
    cert = certify_family(family, theta, plant, options)
    t = family.validate_theta(theta)
    sim = np.array([bool(truth(family.to_description(row))) for row in t])
    return CertificateValidation(label=label, status=cert.status, sim_stable=sim)


def sample_until_certified(
    family: HigsFamily,
    plant: Frd,
    n_certified: int,
    seed: int = 0,
    batch: int = 1000,
    max_batches: int = 50,
    options: CircleOptions | None = None,
) -> np.ndarray:
    """Uniform random candidates in the family's (log) box, in batches, until ``n_certified``
    of them are certified (certificate ``options``); returns all sampled ``theta (n, d)``
    (certified and not)."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    got = 0
    for _ in range(max_batches):
        th = family.from_unit(rng.random((batch, family.dim)))
        cum = got + np.cumsum(certify_family(family, th, plant, options).certified)
        if cum[-1] >= n_certified:
            out.append(th[: int(np.argmax(cum >= n_certified)) + 1])
            return np.concatenate(out)
        out.append(th)
        got = int(cum[-1])
    raise RuntimeError(f"n_certified: only {got} certified in {max_batches} x {batch} samples")


def windup_rows(
    family: HigsFamily,
    plant: Frd,
    theta: np.ndarray,
    winds_up: Callable[[ControllerMsg], bool],
    sectors: tuple[float, ...] = (0.1, 0.2, 0.3, 0.5),
) -> dict:
    """The saturation screen on nominally certified ``theta``: which of them ``winds_up`` (a
    simulation with the force clip), and how many of all / of those the certificate keeps at
    each ``saturation_sector``."""
    bad = np.array([bool(winds_up(family.to_description(row))) for row in theta])
    out: dict = {"nominally_certified": int(theta.shape[0]), "wind_up": int(bad.sum()),
                 "wind_up_theta": theta[bad].tolist(), "kept": {}}  # fmt: skip
    for eps in sectors:
        ok = certify_family(family, theta, plant, CircleOptions(saturation_sector=eps)).certified
        out["kept"][str(eps)] = {"all": int(ok.sum()), "wind_up": int(np.sum(ok & bad))}
    return out


def main(argv: list[str] | None = None) -> None:
    """Bench: the validation on simulated axes over the HAL (true FRF of each stage)."""
    from hal.backends.sim import SimAxis  # the entry point wires a simulated axis, like headline
    from hal.messages import ExperimentRequest, MoveMsg, SafetyLimits, TrajectoryMsg

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--certified", type=int, default=500, help="certified candidates per machine")
    ap.add_argument("--machines", nargs="+", default=["wb-001", "wb-002"])
    # 10 s: on the nonlinear plant the softest certified loops (k ~ 1e4 N/m, f_i ~ 2.5 Hz) are
    # still at 0.1 um after 1.5 s and pass after 10 s (measured); the parallel-lag family
    # creeps for longer still: give it --dwell 30
    ap.add_argument("--dwell", type=float, default=10.0, help="dwell after the move (s)")
    ap.add_argument("--max-force", type=float, default=1e5, help="trip limit on |u| (N)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--parallel-lag", action="store_true", help="the family with the parallel lag")
    ap.add_argument(
        "--shape", action="store_true", help="sample HigsShapeFamily's box (as jobs do)"
    )
    ap.add_argument(
        "--plant-uncertainty", type=float, default=0.0, help="rho of the certificate (0: nominal)"
    )
    ap.add_argument(
        "--saturation-sector", type=float, default=CircleOptions().saturation_sector,
        help="eps of the saturation screen (0: off, the certificate before issue 15)",
    )  # fmt: skip
    ap.add_argument(
        "--windup", action="store_true",
        help="instead: nominally certified candidates, 1 mm move, 2 s dwell; which wind up "
        "(|e| > 1 mm at the end) and what the saturation screen keeps",
    )  # fmt: skip
    args = ap.parse_args(argv)
    options = CircleOptions(
        plant_uncertainty=args.plant_uncertainty, saturation_sector=args.saturation_sector
    )
    traj = TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, move_time_s=0.010, dwell_s=args.dwell)])
    f = np.geomspace(0.5, 4900.0, 1500)
    limits = SafetyLimits(max_abs_u_n=args.max_force, max_abs_e_m=1e-2)
    out = []
    for machine in args.machines:
        axis = SimAxis(machine)
        axis.configure()
        axis.activate()
        fs = axis.info().fs_hz
        fam: HigsFamily | HigsShapeFamily = (
            HigsShapeFamily(fs, axis.stage.moving_mass_kg, parallel_lag=args.parallel_lag)
            if args.shape
            else HigsFamily(fs, parallel_lag=args.parallel_lag)
        )
        plant = Frd(f, axis.stage.true_frf(f))
        counter = iter(range(10**9))

        def run(ctrl: ControllerMsg, tr: TrajectoryMsg, _axis=axis, _m=machine, _c=counter):
            req = ExperimentRequest(
                experiment_id=f"val-{_m}-{next(_c)}", controller=ctrl, trajectory=tr,
                channels=["e"], noise=False, limits=limits,
            )  # fmt: skip
            return _axis.run_experiment(req)

        def truth(ctrl: ControllerMsg, _run=run) -> bool:
            res = _run(ctrl, traj)
            if res.status != "ok":
                return False
            _, end_motion, end_dwell = res.segments[0]
            return decays(res.e, int(end_motion), int(end_dwell), floor_m=1e-9)

        t0 = time.perf_counter()
        if args.windup:
            nominal = CircleOptions(plant_uncertainty=args.plant_uncertainty, saturation_sector=0)
            th = sample_until_certified(fam, plant, args.certified, seed=args.seed, options=nominal)
            th = th[certify_family(fam, th, plant, nominal).certified]
            short = TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, move_time_s=0.010, dwell_s=2.0)])

            def winds_up(ctrl: ControllerMsg, _run=run, _t=short) -> bool:
                res = _run(ctrl, _t)
                return res.status != "ok" or float(np.max(np.abs(res.e[-5000:]))) > 1e-3

            row = {"plant": machine, **windup_rows(fam, plant, th, winds_up)}
            row["seconds"] = round(time.perf_counter() - t0, 1)
            print(json.dumps(row))
            continue
        theta = sample_until_certified(fam, plant, args.certified, seed=args.seed, options=options)
        val = validate_certificate(fam, plant, theta, truth, label=machine, options=options)
        row = val.summary()
        row["seconds"] = round(time.perf_counter() - t0, 1)
        out.append(row)
        print(json.dumps(row))


if __name__ == "__main__":
    main()
