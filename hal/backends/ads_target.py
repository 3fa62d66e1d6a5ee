"""An emulated TwinCAT target: an ADS server exposing :mod:`hal.backends.ads_contract` and running
the simulated stage behind it.

Built on ``pyads.testserver``: :class:`TargetServer` is its ``AdsTestServer`` with a connection
thread that frames AMS packets by their length (the stock one treats every 4 KB ``recv`` as one
packet, which breaks the multi-KB array writes of the contract), and :class:`TargetHandler` is an
``AbstractHandler`` that serves the contract's symbols from one flat memory image in index group
``0x4040`` (the PLC memory area of a TwinCAT runtime), by handle or by group/offset, with byte
offsets inside a symbol for the chunked array transfers.

The run itself is :class:`~hal.backends.sim_driver.SimDriver` on the machine's stage, so the
traces are those of the ``sim-driver`` (and ``sim``) backend for the same seed. A START / RUN is
answered first; then the connection thread that answered it computes the run (the compiled
loop holds the GIL while it computes, so no other thread could serve a request meanwhile
anyway, and computing it here costs no thread start and no hand-off). ``pace`` holds each run
for ``pace`` x its machine time (1.0 = real time), counted from that answer: a paced run ends at
its deadline, taken up by the cycle thread (which sleeps until then, no polling) or by a status
read; an unpaced one (0, as fast as it computes) ends as soon as it is computed, in the same
thread, which then sends the notification.

Fault switches (``stFault``, settable over ADS or from the command line): refuse every LOAD, trip
at a sample, stop answering for a while after START (a stalled PLC), drop every connection after
START. A run whose connection closes is aborted, as a PLC's host watchdog would.

Device notifications (which ``pyads.testserver`` only fakes inside one process): a host's
``AddDeviceNotification`` on any symbol range registers a :class:`Subscription`; after every
request (an unpaced run's end included: like a PLC's on-change check once per cycle, the
RUNNING and the DONE of a run computed within that request are one change) and at the end of
every paced run (the cycle thread) a changed range is sent to its host as an ADS
``DeviceNotification`` frame on that host's connection. A stalled target sends none until the
stall is over.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
import traceback
from dataclasses import dataclass, field

import numpy as np
from pyads import constants
from pyads.testserver import AdsTestServer
from pyads.testserver.handler import AbstractHandler, AmsPacket, AmsResponseData
from pyads.testserver.testserver import AdsClientConnection

from hal.backends import ads_contract as ct
from hal.backends.driver import Capture, Setpoints
from hal.backends.sim_driver import SimDriver
from hal.messages import SafetyLimits
from hal.safety import Rejected
from sim_backend import experiment as sim_exp
from sim_backend.controller import ControllerDescription

INDEX_GROUP = 0x4040
SUMUP_READWRITE = 0xF082
ADS_OK = 0
ERR_DEVICE = 0x700  # general device error
ERR_SRV_NOTSUPP = 0x701  # service not supported by the server
ERR_INVALIDGRP = 0x702
ERR_INVALIDOFFSET = 0x703
ERR_INVALIDACCESS = 0x704
ERR_INVALIDSIZE = 0x705
ERR_SYMBOLNOTFOUND = 0x710
_TERMINAL = (ct.State.DONE, ct.State.TRIPPED)
ADS_STATE_FLAGS_REQUEST = 0x0004  # an ADS command (not a response) over TCP
_FILETIME_EPOCH_S = 11_644_473_600  # 1601-01-01 to 1970-01-01


@dataclass(frozen=True)
class Placed:
    """A contract symbol at byte ``offset`` of the memory image; ``handle`` for by-handle access."""

    symbol: ct.Symbol
    offset: int
    handle: int


@dataclass
class _Run:
    """A computed run (its ``capture``) and when it ends (``time.monotonic()`` s)."""

    capture: Capture
    ends_at: float


@dataclass
class Subscription:
    """A host's device notification on ``length`` bytes at ``base`` of the memory image, sent
    on connection ``conn`` to the AMS port of ``route`` as ``handle`` whenever they differ from
    ``last`` sent. (One TCP connection carries every AMS port of a host: the route is the
    subscriber's, not the connection's.)"""

    conn: object
    route: bytes
    handle: int
    base: int
    length: int
    last: bytes | None = field(default=None, repr=False)


def _trip_code(reason: str) -> ct.TripReason:
    for prefix, code in (("|e|", ct.TripReason.ABS_E), ("|u|", ct.TripReason.ABS_U),
                         ("non-finite", ct.TripReason.NON_FINITE),
                         ("duration", ct.TripReason.DURATION),
                         ("aborted", ct.TripReason.ABORTED)):  # fmt: skip
        if reason.startswith(prefix):
            return code
    return ct.TripReason.OTHER


class EmulatedTarget:
    """The PLC side of the contract for stage ``machine_id``: memory image and state machine."""

    def __init__(self, machine_id: str, pace: float = 0.0, noise: bool = True) -> None:
        self.sim = SimDriver(machine_id, noise=noise)
        self.pace = float(pace)
        # load every compiled path a run takes now (noise included): loading one holds the GIL
        # for a while, and a host's request would wait out its ADS timeout behind it
        idle = ControllerDescription(fs=self.sim.stage.fs)
        sim_exp.run_injection(self.sim.stage, idle, np.zeros(16), noise=True)
        self.lock = threading.RLock()
        self.placed: dict[str, Placed] = {}
        offset = 0
        for i, sym in enumerate(ct.SYMBOLS):
            self.placed[sym.path] = Placed(sym, offset, 100 + i)
            offset += -(-sym.size // 8) * 8
        self.mem = np.zeros(offset, np.uint8)
        # each symbol's structured view, made once: a structured ``view`` costs ~15 us (numpy
        # checks the fields), and a RUN took ~20 of them; ``mem`` is only written in place
        self._views: dict[str, np.ndarray] = {}
        for path, p in self.placed.items():
            arr = self.mem[p.offset : p.offset + p.symbol.size].view(p.symbol.row_dtype)
            self._views[path] = arr if p.symbol.rows else arr.reshape(())
        self.by_handle = {p.handle: p for p in self.placed.values()}
        self._t0 = time.monotonic()
        self._seq_seen = 0
        self.stall_until = 0.0
        self.drop_requested = threading.Event()
        self.run_owner: object | None = None
        self.aborted = False
        self._trip_at = -1
        self._start_pending = False
        self._run: _Run | None = None
        self.subs: dict[int, Subscription] = {}
        self._next_handle = 1
        self.on_change = None  # set by the server: push the changed notifications
        self._closed = False
        self._due = threading.Condition(self.lock)  # a run started or ended early, or close
        self._cycle = threading.Thread(target=self._cycle_thread, name="ads-target-cycle",
                                       daemon=True)  # fmt: skip
        self._cycle.start()
        self._write_identity()
        self.status(nState=ct.State.IDLE, nTripSample=-1)
        self.faults(nTripAtSample=-1)

    # ---------------------------------------------------------------- memory
    def view(self, sym: ct.Symbol) -> np.ndarray:
        """The symbol's memory as a structured array (rows) or a 0-d record (struct)."""
        return self._views[sym.path]

    def _set(self, sym: ct.Symbol, **values) -> None:
        rec = self.view(sym)
        for k, v in values.items():
            rec[k] = v

    def status(self, **values) -> None:
        self._set(ct.STATUS, **values)

    def faults(self, **values) -> None:
        self._set(ct.FAULTS, **values)

    def _write_identity(self) -> None:
        ident, hard = self.sim.identity(), self.sim.hard_limits()
        mask = sum(1 << ct.NONLINEAR_KINDS.index(k) for k in ident.nonlinear_supported)
        self._set(
            ct.IDENTITY, nContractVersion=ct.VERSION, fSampleRate=ident.fs_hz,
            nNonlinearMask=mask, nMaxSections=min(ident.max_sos_sections, ct.MAX_SECTIONS),
            nMaxSamples=ct.MAX_SAMPLES, fMaxAbsU=hard.max_abs_u_n, fMaxAbsE=hard.max_abs_e_m,
            fStrokeMin=hard.stroke_m[0], fStrokeMax=hard.stroke_m[1],
            fMaxDuration=min(hard.max_duration_s, ct.MAX_SAMPLES / ident.fs_hz),
            fMaxAccel=hard.max_accel_m_s2 or 0.0, sModel=b"settle emulated TwinCAT target",
            sSerial=self.sim.machine_id.encode(),
        )  # fmt: skip

    def locate(self, group: int, offset: int, length: int) -> tuple[Placed, int]:
        """The symbol that holds ``length`` bytes at ``group``/``offset`` and the byte offset in
        it; :class:`AdsFault` with the ADS error code otherwise."""
        if group == constants.ADSIGRP_SYM_VALBYHND:
            p = self.by_handle.get(offset)
            if p is None:
                raise AdsFault(ERR_INVALIDOFFSET, f"unknown handle {offset}")
            start = 0
        elif group == INDEX_GROUP:
            p = next((q for q in self.placed.values() if q.offset <= offset < q.offset +
                      q.symbol.size), None)  # fmt: skip
            if p is None:
                raise AdsFault(ERR_INVALIDOFFSET, f"offset {offset} is no symbol")
            start = offset - p.offset
        else:
            raise AdsFault(ERR_INVALIDGRP, f"index group {group:#x}")
        if start + length > p.symbol.size:
            raise AdsFault(ERR_INVALIDSIZE, f"{length} bytes past the end of {p.symbol.path}")
        return p, start

    def read(self, group: int, offset: int, length: int) -> bytes:
        with self.lock:
            p, start = self.locate(group, offset, length)
            if p.symbol is ct.STATUS:
                self.poll_run()
                self.status(nCycle=int((time.monotonic() - self._t0) * 1e3) & 0xFFFFFFFF)
            base = p.offset + start
            return self.mem[base : base + length].tobytes()

    def write(self, group: int, offset: int, data: bytes, owner: object) -> None:
        with self.lock:
            p, start = self.locate(group, offset, len(data))
            if p.symbol.access == "plc":
                raise AdsFault(ERR_INVALIDACCESS, f"{p.symbol.path} is read-only")
            base = p.offset + start
            self.mem[base : base + len(data)] = np.frombuffer(data, np.uint8)
            if p.symbol is ct.COMMAND:
                self._command(owner)

    # ---------------------------------------------------------------- state machine
    def _command(self, owner: object) -> None:
        cmd = self.view(ct.COMMAND).copy()
        seq = int(cmd["nSeq"])
        if seq == self._seq_seen:
            return  # the same command written again (a partial write): run once
        self._seq_seen = seq
        try:
            self._execute(ct.Command(int(cmd["nCode"])), cmd, owner)
        except Rejected as exc:
            self.status(
                nResult=1, sField=exc.field.encode()[:63], sReason=exc.reason.encode()[:191]
            )
        except ValueError:
            self.status(nResult=1, sField=b"stCommand.nCode", sReason=b"unknown command")
        else:
            self.status(nResult=0, sField=b"")
            if self._state() is not ct.State.TRIPPED:  # the reason of a trip stays with it
                self.status(sReason=b"")
        self.status(nAckSeq=seq)

    def _state(self) -> ct.State:
        return ct.State(int(self.view(ct.STATUS)["nState"]))

    def _execute(self, code: ct.Command, cmd: np.ndarray, owner: object) -> None:
        state, S = self._state(), ct.State
        if code is ct.Command.LOAD:
            if state is S.RUNNING:
                raise Rejected("stCommand.nCode", "LOAD while RUNNING")
            self.status(nState=S.IDLE)
            self._load(int(cmd["nSamples"]))
            self.status(nState=S.LOADED, nSamplesCaptured=0, nTripSample=-1, nTripReason=0)
        elif code is ct.Command.ARM:
            if state is not S.LOADED:
                raise Rejected("stCommand.nCode", f"ARM in {state.name}, needs LOADED")
            limits = SafetyLimits(
                max_abs_e_m=float(cmd["fTripAbsE"]), max_abs_u_n=float(cmd["fTripAbsU"]),
                max_duration_s=float(cmd["fTripDuration"]),
            )  # fmt: skip
            self.sim.arm(limits, int(cmd["nSeed"]))
            self.status(nState=S.ARMED)
        elif code is ct.Command.START:
            if state is not S.ARMED:
                raise Rejected("stCommand.nCode", f"START in {state.name}, needs ARMED")
            self._start(owner)
        elif code is ct.Command.RUN:
            # LOAD, ARM and START in one cycle; a refusal of any leaves IDLE
            for step in (ct.Command.LOAD, ct.Command.ARM, ct.Command.START):
                try:
                    self._execute(step, cmd, owner)
                except Rejected:
                    self.status(nState=S.IDLE)
                    raise
        elif code is ct.Command.ABORT:
            if state is S.RUNNING:
                self._abort()
        elif code is ct.Command.LOAD_SAFE:
            if state is S.RUNNING:  # the run is void: its capture is not kept
                self._start_pending, self._run, self.run_owner = False, None, None
            self.sim.load_safe_controller()
            self.status(nState=S.IDLE)
        else:
            raise ValueError(code)

    def _load(self, n: int) -> None:
        if int(self.view(ct.FAULTS)["nRejectController"]):
            raise Rejected("controller", "refused by the target (fault switch nRejectController)")
        if not 1 <= n <= ct.MAX_SAMPLES:
            raise Rejected("stCommand.nSamples", f"{n} outside 1..{ct.MAX_SAMPLES}")
        ctrl = ct.unpack_controller(self.view(ct.CONTROLLER).tobytes(), self.sim.stage.fs)
        self.sim.upload_controller(ctrl)
        rows = self.view(ct.SETPOINTS)[:n]
        cols = [np.array(rows[c]) for c in ct.SETPOINT_CHANNELS]
        self.sim.upload_trajectory(Setpoints(*cols))

    def _start(self, owner: object) -> None:
        faults = self.view(ct.FAULTS).copy()
        self.aborted = False
        self._trip_at = int(faults["nTripAtSample"])
        self.run_owner = owner
        self.status(nState=ct.State.RUNNING)
        # the run starts once the answer is out (begin_run): the simulated loop holds the GIL
        # while it computes, so started here it would delay the answer by its whole duration
        self._start_pending = True
        self._run = None
        if int(faults["nStallMs"]):
            self.stall_until = time.monotonic() + int(faults["nStallMs"]) / 1e3
            self.faults(nStallMs=0)
        if int(faults["nDropAfterStart"]):
            self.faults(nDropAfterStart=0)
            self.drop_requested.set()

    def begin_run(self) -> None:
        """Run what a START / RUN accepted, in the calling thread, after its answer was sent:
        computed now; an unpaced run ends here, a paced one at its deadline (cycle thread)."""
        with self.lock:
            if not self._start_pending:
                return
            self._start_pending = False
            started = time.monotonic()
            try:
                cap = self.sim.compute()
            except Exception as exc:  # a bug of ours: the run trips, the target keeps serving
                traceback.print_exc()
                cap = Capture("tripped", {c: np.zeros(0) for c in ct.CAPTURE_CHANNELS},
                              f"target error: {type(exc).__name__}: {exc}", None)  # fmt: skip
            n = cap.channels["r"].size
            self._run = _Run(cap, started + self.pace * n / self.sim.stage.fs)
            if self.pace > 0:
                self._due.notify()
            else:
                self.poll_run()

    def poll_run(self) -> None:
        """The PLC cycle's end-of-run step, done when the host reads ``stStatus``, by the
        cycle thread at a paced run's deadline, and at once for an unpaced run."""
        run = self._run
        if run is None or time.monotonic() < run.ends_at:
            return
        self._run = None
        if self._state() is not ct.State.RUNNING:
            return
        cap = run.capture
        status, reason, trip = cap.status, cap.reason, cap.trip_sample
        n = cap.channels["r"].size
        if self.aborted:
            status, reason, trip = "tripped", "aborted by request", None
        elif 0 <= self._trip_at < n:
            status, reason, trip, n = "tripped", f"fault switch: trip at sample " \
                f"{self._trip_at}", self._trip_at, self._trip_at + 1  # fmt: skip
        rows = self.view(ct.CAPTURE)[:n]
        for c in ct.CAPTURE_CHANNELS:
            rows[c] = cap.channels[c][:n]
        tripped = status != "ok"
        self.status(
            nState=ct.State.TRIPPED if tripped else ct.State.DONE, nSamplesCaptured=n,
            nTripSample=-1 if trip is None else trip,
            nTripReason=_trip_code(reason) if tripped else 0, sReason=reason.encode()[:191],
        )  # fmt: skip
        self.run_owner = None

    def connection_lost(self, owner: object) -> None:
        """The host that started the running experiment is gone: abort it (and forget the
        host's notifications; the other hosts are told)."""
        with self.lock:
            self.subs = {h: sub for h, sub in self.subs.items() if sub.conn is not owner}
            aborted = self.run_owner is owner and self._state() is ct.State.RUNNING
            if aborted:
                self._abort()
        if aborted and self.on_change is not None:
            self.on_change()

    # ---------------------------------------------------------------- notifications
    def subscribe(self, owner: object, route: bytes, group: int, offset: int, length: int) -> int:
        """A device notification on ``length`` bytes at ``group``/``offset`` for the host
        port that asked (``route``: the AMS addresses of its frames): its handle."""
        with self.lock:
            p, start = self.locate(group, offset, length)
            handle, self._next_handle = self._next_handle, self._next_handle + 1
            self.subs[handle] = Subscription(owner, route, handle, p.offset + start, length)
            return handle

    def unsubscribe(self, handle: int) -> None:
        with self.lock:
            if self.subs.pop(handle, None) is None:
                raise AdsFault(ERR_INVALIDOFFSET, f"unknown notification handle {handle}")

    def changed(self) -> list[tuple[Subscription, bytes]]:
        """``(subscription, bytes)`` of every subscription whose bytes changed since
        they were last sent (a new one: its first value); none while the target stalls."""
        if self.stall_until > time.monotonic():
            return []
        out = []
        with self.lock:
            for sub in self.subs.values():
                now = self.mem[sub.base : sub.base + sub.length].tobytes()
                if now != sub.last:
                    sub.last = now
                    out.append((sub, now))
        return out

    def _cycle_thread(self) -> None:
        """The PLC cycle that ends a paced run at its deadline without a host asking (for the
        notification): asleep until the deadline of the run in progress, or until one starts
        or is aborted."""
        while True:
            with self._due:
                while not self._closed:
                    run = self._run
                    if run is not None and time.monotonic() >= run.ends_at:
                        break
                    self._due.wait(None if run is None else run.ends_at - time.monotonic())
                else:
                    return
                self.poll_run()
            if self.on_change is not None:
                self.on_change()

    def close(self) -> None:
        with self._due:
            self._closed = True
            self._due.notify()

    def _abort(self) -> None:
        """End the run in progress now: TRIPPED, reason ``aborted by request``."""
        self.aborted = True
        if self._start_pending:  # accepted but never started: over at once
            self._start_pending = False
            self.status(nState=ct.State.TRIPPED, nSamplesCaptured=0, nTripSample=-1,
                        nTripReason=ct.TripReason.ABORTED,
                        sReason=b"aborted by request")  # fmt: skip
            self.run_owner = None
            return
        if self._run is not None:
            self._run.ends_at = time.monotonic()
            self.poll_run()


class AdsFault(Exception):
    """An ADS error code for the response, with the reason (logged by nobody: the code is it)."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code


class TargetHandler(AbstractHandler):
    """ADS commands on an :class:`EmulatedTarget`: symbol lookup by name, reads and writes."""

    def __init__(self, target: EmulatedTarget) -> None:
        self.target = target
        self.by_name = {name.lower(): p for name, p in target.placed.items()}

    def handle(self, request: AmsPacket, owner: object) -> AmsResponseData:
        hdr = request.ams_header
        command = struct.unpack("<H", hdr.command_id)[0]
        flags = struct.pack("<H", struct.unpack("<H", hdr.state_flags)[0] | 0x0001)
        # a notification goes back to the asking host port, from the address it talked to
        route = hdr.source_net_id + hdr.source_port + hdr.target_net_id + hdr.target_port
        try:
            body = self._dispatch(command, hdr.data, owner, route)
            code = ADS_OK
        except AdsFault as exc:
            body, code = b"", exc.code
        return AmsResponseData(flags, b"\0\0\0\0", struct.pack("<I", code) + body)

    def handle_request(self, request: AmsPacket) -> AmsResponseData:
        return self.handle(request, None)

    def _dispatch(self, command: int, data: bytes, owner: object, route: bytes) -> bytes:
        t = self.target
        if command == constants.ADSCOMMAND_READDEVICEINFO:
            return b"\x03\x01\x00\x00" + b"Settle emulated target".ljust(16, b"\0")[:16]
        if command == constants.ADSCOMMAND_READSTATE:
            return struct.pack("<HH", constants.ADSSTATE_RUN, 0)
        if command == constants.ADSCOMMAND_ADDDEVICENOTE:
            # group, offset, length, transmission mode, max delay, cycle time: every mode is
            # served as "on change", checked after each request and at the end of each run
            group, offset, length = struct.unpack("<III", data[:12])
            return struct.pack("<I", t.subscribe(owner, route, group, offset, length))
        if command == constants.ADSCOMMAND_DELDEVICENOTE:
            t.unsubscribe(struct.unpack("<I", data[:4])[0])
            return b""
        if command == constants.ADSCOMMAND_READ:
            group, offset, length = struct.unpack("<III", data[:12])
            value = t.read(group, offset, length)
            return struct.pack("<I", len(value)) + value
        if command == constants.ADSCOMMAND_WRITE:
            group, offset, length = struct.unpack("<III", data[:12])
            if group == constants.ADSIGRP_SYM_RELEASEHND:
                return b""
            t.write(group, offset, data[12 : 12 + length], owner)
            return b""
        if command == constants.ADSCOMMAND_READWRITE:
            group, offset, rlen, wlen = struct.unpack("<IIII", data[:16])
            wdata = data[16 : 16 + wlen]
            if group in (constants.ADSIGRP_SYM_HNDBYNAME, constants.ADSIGRP_SYM_INFOBYNAMEEX):
                name = wdata.rstrip(b"\0").decode("latin-1").lower()
                p = self.by_name.get(name)
                if p is None:
                    raise AdsFault(ERR_SYMBOLNOTFOUND, name)
                out = struct.pack("<I", p.handle) if group == constants.ADSIGRP_SYM_HNDBYNAME \
                    else _symbol_info(p)  # fmt: skip
                return struct.pack("<I", len(out)) + out
            if group == SUMUP_READWRITE:
                return _sum_read_write(t, offset, wdata, owner)
            raise AdsFault(ERR_SRV_NOTSUPP, f"read-write on group {group:#x}")
        raise AdsFault(ERR_SRV_NOTSUPP, f"command {command}")


def _sum_read_write(t: EmulatedTarget, n: int, data: bytes, owner: object) -> bytes:
    """ADS sum read-write: ``n`` sub-requests (group, offset, read length, write length), their
    write data back to back; answered with (error, read length) each, then the read data."""
    subs = [struct.unpack_from("<IIII", data, 16 * i) for i in range(n)]
    pos, heads, reads = 16 * n, [], []
    for group, offset, rlen, wlen in subs:
        try:
            if wlen:
                t.write(group, offset, data[pos : pos + wlen], owner)
            value = t.read(group, offset, rlen) if rlen else b""
            heads.append(struct.pack("<II", ADS_OK, len(value)))
            reads.append(value)
        except AdsFault as exc:
            heads.append(struct.pack("<II", exc.code, 0))
        pos += wlen
    out = b"".join(heads) + b"".join(reads)
    return struct.pack("<I", len(out)) + out


def _symbol_info(p: Placed) -> bytes:
    """An ``SAdsSymbolEntry`` as a TwinCAT runtime answers ``SYM_INFOBYNAMEEX``."""
    name, typ = p.symbol.path.encode(), p.symbol.plc_type.encode()
    if p.symbol.rows:
        typ = f"ARRAY [0..{p.symbol.rows - 1}] OF {p.symbol.plc_type}".encode()
    size = 30 + len(name) + len(typ) + 3
    head = struct.pack("<IIIIIIHHH", size, INDEX_GROUP, p.offset, p.symbol.size,
                       constants.ADST_BIGTYPE, 0, len(name), len(typ), 0)  # fmt: skip
    return head + name + b"\0" + typ + b"\0" + b"\0"


class _Connection(AdsClientConnection):
    """One host connection: AMS/TCP frames read by their length, answered in order; device
    notifications sent on it between the answers."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._send_lock = threading.Lock()

    def send(self, frame: bytes) -> None:
        with self._send_lock:
            self.client.sendall(frame)

    def notify(self, route: bytes, handle: int, data: bytes) -> None:
        """One ``DeviceNotification`` to ``route`` (target then source AMS address): one
        stamp, one sample (``handle``, ``data``)."""
        stamp = int((time.time() + _FILETIME_EPOCH_S) * 1e7)
        sample = struct.pack("<II", handle, len(data)) + data
        stamps = struct.pack("<IQI", 1, stamp, 1) + sample
        body = struct.pack("<I", len(stamps)) + stamps
        head = route + struct.pack("<HHIII", constants.ADSCOMMAND_DEVICENOTE,
                                         ADS_STATE_FLAGS_REQUEST, len(body), 0, 0)  # fmt: skip
        try:
            self.send(struct.pack("<HI", 0, len(head) + len(body)) + head + body)
        except OSError:
            pass  # the connection is going; its thread cleans up

    def run(self) -> None:
        srv: TargetServer = self.server
        self.client.settimeout(0.1)
        buf = b""
        try:
            while self._run:
                while len(buf) < 6 or len(buf) < 6 + struct.unpack("<I", buf[2:6])[0]:
                    try:
                        chunk = self.client.recv(1 << 20)
                    except TimeoutError:
                        if not self._run:
                            return
                        continue
                    if not chunk:
                        return
                    # ACK at once: the ADS library sends a request in several segments and
                    # would otherwise wait out the delayed ACK (~40 ms) between them
                    self.client.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
                    buf += chunk
                size = 6 + struct.unpack("<I", buf[2:6])[0]
                frame, buf = buf[:size], buf[size:]
                srv.hold_while_stalled()
                request = self.construct_request(frame)
                try:
                    response = srv.handler.handle(request, self)
                except Exception:  # a bug of ours: answer it (0x700 device error), keep serving
                    traceback.print_exc()
                    flags = struct.unpack("<H", request.ams_header.state_flags)[0] | 0x0001
                    response = AmsResponseData(struct.pack("<H", flags), b"\0\0\0\0",
                                               struct.pack("<I", ERR_DEVICE))  # fmt: skip
                self.send(self.construct_response(response, request))
                srv.after_request()
        except OSError:
            return
        finally:
            self._run = False
            srv.target.connection_lost(self)
            self.client.close()

    def stop(self) -> None:
        self._run = False
        try:
            self.client.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


class TargetServer(AdsTestServer):
    """``AdsTestServer`` serving an :class:`EmulatedTarget` on ``ip_address``:``port``."""

    def __init__(self, target: EmulatedTarget, ip_address: str = "127.0.0.1",
                 port: int = ct.TCP_PORT) -> None:  # fmt: skip
        self.target = target
        super().__init__(TargetHandler(target), ip_address, port, logging=False)
        self.port = self.server.getsockname()[1]  # the bound one when asked for port 0
        self.server.listen(5)  # now, so a host may connect as soon as this returns
        self._push_lock = threading.Lock()  # one push at a time: a host gets them in order
        target.on_change = self.push

    def hold_while_stalled(self) -> None:
        """A stalled PLC answers nothing: hold every request until the stall is over."""
        while (left := self.target.stall_until - time.monotonic()) > 0:
            time.sleep(min(left, 0.05))

    def push(self) -> None:
        """Send every changed notification to its host."""
        with self._push_lock:
            for sub, data in self.target.changed():
                sub.conn.notify(sub.route, sub.handle, data)

    def after_request(self) -> None:
        """After each answer: a run it started runs (unless every connection is to be dropped
        after START: then it never does, and the owner's lost connection aborts it), then the
        changed notifications go out."""
        if self.target.drop_requested.is_set():
            self.target.drop_requested.clear()
            self.push()
            self.drop_connections()
            return
        self.target.begin_run()
        self.push()

    def drop_connections(self) -> None:
        for c in list(self.clients):
            c.stop()
        self.clients = [c for c in self.clients if c.is_alive()]

    def run(self) -> None:
        self.server.settimeout(0.1)
        while self._run:
            try:
                sock, address = self.server.accept()
            except (TimeoutError, OSError):
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Connection(handler=self.handler, client=sock, address=address, server=self)
            conn.daemon = True
            conn.start()
            self.clients = [c for c in self.clients if c.is_alive()] + [conn]


# -------------------------------------------------------------------- command line


def serve(args) -> int:
    """Serve until SIGINT/SIGTERM (``args`` from ``settle target``'s parser); prints
    ``ads target ready HOST:PORT`` once listening."""
    import signal
    import sys

    if not (np.isfinite(args.pace) and args.pace >= 0):
        print("settle target: --pace: must be >= 0 (1.0 = real time)", file=sys.stderr)
        return 2
    # a request waits for the GIL while the run's thread computes; hand it over sooner than
    # the default 5 ms
    sys.setswitchinterval(0.0005)
    try:
        target = EmulatedTarget(args.machine, pace=args.pace, noise=not args.no_noise)
        server = TargetServer(target, args.host, args.port)
    except (OSError, ValueError, KeyError) as exc:
        print(f"settle target: {exc}", file=sys.stderr)
        return 1
    target.faults(nRejectController=int(args.reject_controller),
                  nTripAtSample=args.trip_at_sample, nStallMs=args.stall_ms,
                  nDropAfterStart=int(args.drop_after_start))  # fmt: skip
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server.start()
    print(f"ads target ready {args.host}:{server.port} machine {args.machine}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        target.close()
        server.close()
    return 0
