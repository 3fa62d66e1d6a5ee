"""Speed of the simulated stage: simulated seconds per wall second, one core."""

from __future__ import annotations

import time

import numpy as np

from sim_backend.controller import ControllerDescription
from sim_backend.experiment import run_motion
from sim_backend.reference_controllers import higs_reference, pid_lowpass, reset_reference
from sim_backend.stage_model import Stage, load_stage
from sim_backend.trajectory import build_task, forward_back


def _realtime_factor(
    stage: Stage, desc: ControllerDescription, repetitions: int, rounds: int
) -> tuple[float, int, bool]:
    sig = build_task(forward_back(), stage.fs)
    best = np.inf
    ok = True
    for i in range(rounds):
        t0 = time.perf_counter()
        res = run_motion(stage, desc, sig, repetitions=repetitions, seed=i)
        best = min(best, time.perf_counter() - t0)
        ok = ok and res.ok
    samples = sig.n * repetitions
    return samples / stage.fs / best, samples, ok


def measure(repetitions: int = 20, rounds: int = 25) -> dict:
    """Realtime factors of the forward+back 2 mm task (``repetitions`` back to back per call,
    1.04 s simulated, full ``run_motion`` cost included: validation, noise, feedforward), best
    of ``rounds`` (a call is ~0.5 ms, so the best of few is at the mercy of the shared
    machine); ``first_call_s`` is the first call of the process, which loads the compiled
    kernels from numba's cache (or compiles them, ~10 s, on a fresh install)."""
    stage = load_stage("wb-ref")
    t0 = time.perf_counter()

    sig = build_task(forward_back(), stage.fs)
    run_motion(stage, pid_lowpass(stage), sig)
    first_call_s = time.perf_counter() - t0
    out: dict = {"first_call_s": round(first_call_s, 3)}
    for key, desc in (
        ("lti", pid_lowpass(stage)),
        ("higs", higs_reference(stage)),
        ("reset", reset_reference(stage)),
    ):
        factor, samples, ok = _realtime_factor(stage, desc, repetitions, rounds)
        out[f"{key}_realtime_factor"] = round(factor, 1)
        out["samples"] = samples
        if not ok:
            out[f"{key}_note"] = "reference run tripped"
    single, _, _ = _realtime_factor(stage, pid_lowpass(stage), 1, rounds * 5)
    out["lti_realtime_factor_single_experiment"] = round(single, 1)
    return out
