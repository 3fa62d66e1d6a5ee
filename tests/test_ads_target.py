"""The emulated target's run cycle, in this process: which thread ends a run, and when.

An unpaced run (``--pace 0``, the bench) is computed and ended by the thread that answered its
RUN, right after the answer: no thread started, no hand-off, no polling. A paced run is ended
at its deadline by the one cycle thread (asleep until then), which sends the notification.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from hal.backends import ads_contract as ct
from hal.backends import setpoints
from hal.backends.ads_target import INDEX_GROUP, EmulatedTarget
from hal.backends.driver import Setpoints
from hal.backends.sim_driver import SimDriver
from hal.messages import MoveMsg, SafetyLimits, TrajectoryMsg
from services.bench.hal_roundtrip import pid_lowpass

MACHINE = "wb-002"
LIMITS = SafetyLimits(max_abs_e_m=1e-3, max_abs_u_n=500.0, max_duration_s=5.0)


def _setpoints(fs: float, dwell_s: float) -> Setpoints:
    traj = TrajectoryMsg(moves=[MoveMsg(distance_m=1e-3, dwell_s=dwell_s),
                                MoveMsg(distance_m=-1e-3, dwell_s=dwell_s)])  # fmt: skip
    sig = setpoints.sample(traj, fs, (-0.05, 0.05))
    return Setpoints(sig.r, sig.v, sig.a, sig.j, sig.s, np.zeros(sig.n), sig.segments)


def _write(t: EmulatedTarget, sym: ct.Symbol, raw: bytes) -> None:
    t.write(INDEX_GROUP, t.placed[sym.path].offset, raw, owner=None)


def _command(t: EmulatedTarget, seq: int, code: ct.Command, n: int = 0, seed: int = 0) -> None:
    cmd = np.zeros((), ct.COMMAND.row_dtype)
    cmd["nSeq"], cmd["nCode"], cmd["nSamples"], cmd["nSeed"] = seq, code, n, seed
    cmd["fTripAbsE"], cmd["fTripAbsU"] = LIMITS.max_abs_e_m, LIMITS.max_abs_u_n
    cmd["fTripDuration"] = LIMITS.max_duration_s
    _write(t, ct.COMMAND, cmd.tobytes())


def _run(t: EmulatedTarget, sp: Setpoints, seq: int, seed: int) -> None:
    """What the driver's RUN request does at the target: controller, setpoints, RUN."""
    fs = t.sim.stage.fs
    _write(t, ct.CONTROLLER, ct.pack_controller(pid_lowpass(fs, t.sim.stage.moving_mass_kg)))
    rows = np.empty(sp.r.size, ct.SETPOINTS.row_dtype)
    for c in ct.SETPOINT_CHANNELS:
        rows[c] = getattr(sp, c)
    _write(t, ct.SETPOINTS, rows.tobytes())
    _command(t, seq, ct.Command.RUN, sp.r.size, seed)
    status = t.view(ct.STATUS)
    assert int(status["nAckSeq"]) == seq and int(status["nResult"]) == 0
    assert int(status["nState"]) == ct.State.RUNNING  # what the RUN answer carries


def _state(t: EmulatedTarget) -> ct.State:
    return ct.State(int(t.view(ct.STATUS)["nState"]))


def test_an_unpaced_run_ends_in_the_thread_that_answered_it():
    t = EmulatedTarget(MACHINE, pace=0.0)
    fs = t.sim.stage.fs
    ref = SimDriver(MACHINE)  # the sim-driver backend's own thread and wait: the same traces
    ref.upload_controller(pid_lowpass(fs, ref.stage.moving_mass_kg))
    threads = threading.active_count()
    pushed = []
    t.on_change = lambda: pushed.append(1)
    try:
        for seq in range(1, 6):
            sp = _setpoints(fs, 0.01 * seq)
            _run(t, sp, seq, seed=seq)
            t.begin_run()  # after the answer: the run is computed and over when it returns
            assert _state(t) is ct.State.DONE
            assert threading.active_count() == threads
            n = int(t.view(ct.STATUS)["nSamplesCaptured"])
            assert n == sp.r.size
            ref.upload_trajectory(sp)
            ref.arm(LIMITS, seq)
            ref.run()
            assert ref.wait(10.0)
            want = ref.read_capture()
            got = t.view(ct.CAPTURE)[:n]
            for c in ct.CAPTURE_CHANNELS:
                np.testing.assert_array_equal(got[c], want.channels[c])
        assert pushed == []  # the server pushes after the request; the cycle thread had nothing
    finally:
        t.close()


def test_a_paced_run_is_ended_at_its_deadline_by_the_cycle_thread():
    t = EmulatedTarget(MACHINE, pace=1.0)
    fs = t.sim.stage.fs
    ended = threading.Event()
    t.on_change = ended.set
    threads = threading.active_count()
    try:
        sp = _setpoints(fs, 0.03)
        run_s = sp.r.size / fs
        _run(t, sp, 1, seed=1)
        t0 = time.monotonic()
        t.begin_run()
        assert _state(t) is ct.State.RUNNING  # computed, held until its machine time is over
        assert ended.wait(10.0)  # no status read: the cycle thread ended it
        assert time.monotonic() - t0 >= run_s
        assert _state(t) is ct.State.DONE
        assert int(t.view(ct.STATUS)["nSamplesCaptured"]) == sp.r.size
        assert threading.active_count() == threads
        # an ABORT ends a paced run within its request, captured nothing
        ended.clear()
        _run(t, sp, 2, seed=2)
        t.begin_run()
        _command(t, 3, ct.Command.ABORT)
        status = t.view(ct.STATUS)
        assert _state(t) is ct.State.TRIPPED
        assert int(status["nTripReason"]) == ct.TripReason.ABORTED
        assert ct.decode_str(status["sReason"]) == "aborted by request"
        time.sleep(0.05 + run_s)  # the old deadline passes: nothing more happens
        assert _state(t) is ct.State.TRIPPED and not ended.is_set()
    finally:
        t.close()
