"""An :class:`~hal.backends.driver.AxisDriver` over TwinCAT ADS (``pyads``).

The target implements :mod:`hal.backends.ads_contract`; :class:`AdsDriver` connects to it by AMS
Net ID, AMS port and IP (``host[:tcp_port]``), looks every contract symbol up by name (type names
checked), reads the identity and refuses a target of another contract version, registers an ADS
device notification on ``stStatus``, then runs each experiment as one ``RUN`` command (LOAD, ARM
and START in one sum request with the controller and the setpoints), waits for the DONE /
TRIPPED notification and reads the capture in chunks of at most
:data:`~hal.backends.ads_contract.CHUNK_BYTES`: two round trips and one notification per
experiment. Polling is the fallback: while it waits the driver reads ``stStatus`` itself after
:data:`FALLBACK_POLL_S` without a notification (or all the time, at :data:`_POLL_S`, on a target
that refused the notification), so a lost notification costs that delay, never the experiment.

Errors:

- a command the target refuses raises :class:`~hal.safety.Rejected` with the target's field and
  reason (answered as a ``rejected`` result);
- every transport failure (ADS error code, timeout, connection lost) raises
  :class:`AdsTransportError` naming the symbol; the HAL guard answers it as an ``error`` result
  (a failed experiment, never a finished one) and recovers the axis through ``abort`` /
  ``load_safe_controller``, which reconnect. A failure while a run is in progress first tries to
  abort it at the target (best effort; the emulated target also aborts a run whose connection
  closed).
"""

from __future__ import annotations

import ctypes
import functools
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np
import pyads

from hal.backends import ads_contract as ct
from hal.backends.driver import Capture, DriverAxis, DriverIdentity, Setpoints
from hal.messages import ControllerMsg, HardLimits, SafetyLimits
from hal.safety import Rejected

_SUMUP_READWRITE = 0xF082  # ADS sum command: n sub-requests (read and/or write) in one
_ERR_SYMBOL_NOT_FOUND = 0x710
_POLL_S = 0.0005  # status poll while waiting for an ack or the end of a run (no notifications)
_ACK_TIMEOUT_S = 2.0
FALLBACK_POLL_S = 0.1  # with notifications: read stStatus ourselves after this long without one
_TERMINAL = (ct.State.DONE, ct.State.TRIPPED)


class AdsTransportError(RuntimeError):
    """ADS failed on ``symbol``: an ADS error code, a timeout or a lost connection."""

    def __init__(self, symbol: str, detail: str) -> None:
        super().__init__(f"ADS {symbol}: {detail}")
        self.symbol = symbol
        self.detail = detail


class AdsContractError(AdsTransportError):
    """The target does not implement this contract (version, a symbol or its type)."""


@dataclass(frozen=True)
class AdsTarget:
    """Where the PLC is: ``host`` (IP), ``tcp_port`` of its AMS router, its ``ams_net_id`` and
    ``ams_port`` (851 = PLC runtime 1); ``local_net_id`` our AMS Net ID (the route the PLC has
    for this host; None = the ADS library's default); ``timeout_ms`` per ADS request."""

    host: str = "127.0.0.1"
    tcp_port: int = ct.TCP_PORT
    ams_net_id: str = ""
    ams_port: int = ct.ADS_PORT
    local_net_id: str | None = None
    timeout_ms: int = 1000

    @property
    def net_id(self) -> str:
        return self.ams_net_id or f"{self.host}.1.1"

    @classmethod
    def parse(cls, target: str, **kw) -> AdsTarget:
        """``host[:port]`` plus the other fields; ValueError naming ``--target``."""
        host, _, port = target.partition(":")
        if not host or (port and not port.isdigit()):
            raise ValueError(f"--target: {target!r} is not host[:port]")
        return cls(host=host, tcp_port=int(port) if port else ct.TCP_PORT, **kw)


@functools.lru_cache(maxsize=64)
def _blob(n: int) -> type[ctypes.Structure]:
    """A ctypes type of ``n`` raw bytes. A struct, not an array: pyads rebuilds an array value
    element by element in Python (~1 ms per KB), a struct it passes as it is."""
    return type(
        f"Blob{n}", (ctypes.Structure,), {"_pack_": 1, "_fields_": [("b", ctypes.c_ubyte * n)]}
    )


@dataclass(frozen=True)
class _Sym:
    group: int
    offset: int


class AdsDriver:
    """Drive protocol over ADS to ``target``. Thread-safe: ``abort`` may come from any thread."""

    def __init__(self, target: AdsTarget) -> None:
        self.target = target
        self._lock = threading.RLock()
        self._conn: pyads.Connection | None = None
        self._syms: dict[str, _Sym] = {}
        self._seq = int(time.time()) & 0xFFFF  # distinct from a previous host's last nSeq
        self._ident: DriverIdentity | None = None
        self._hard: HardLimits | None = None
        self._controller = b""
        self._running = False
        self._started = 0.0
        self._status: np.ndarray | None = None
        self._pending: tuple[bytes, int, SafetyLimits | None, int] | None = None
        self._run_seq = 0
        # stStatus pushed by the target (ADS notification thread) and when it came
        self._cond = threading.Condition()
        self._pushed: np.ndarray | None = None
        self._pushed_at = 0.0
        self._polled_at = 0.0
        self._notes: tuple[int, int] | None = None
        # the ctypes thunks of our notifications, held for the driver's life: pyads drops its
        # own reference when a notification is deleted, and a dispatch still running on the
        # ADS library's thread then returns into freed memory (a segfault in close(), seen once
        # in the suite); a few hundred bytes per connection
        self._thunks: list[object] = []
        self.notifications = 0  # received, for tests and the bench
        if target.local_net_id:
            pyads.open_port()
            pyads.set_local_address(target.local_net_id)
            pyads.close_port()

    # ---------------------------------------------------------------- connection
    def connect(self) -> None:
        """Open the route, look the symbols up, read and check the identity."""
        with self._lock:
            self.close()
            t = self.target
            conn = pyads.Connection(t.net_id, t.ams_port, f"{t.host}:{t.tcp_port}")
            try:
                conn.open()
                conn.set_timeout(t.timeout_ms)
                self._conn = conn
                for sym in ct.PLC_SYMBOLS:
                    self._syms[sym.path] = self._lookup(sym)
                raw = self._read(ct.IDENTITY, 0, ct.IDENTITY.size)
            except pyads.ADSError as exc:
                self.close()
                raise AdsTransportError(f"{t.host}:{t.tcp_port}", f"connect: {exc}") from None
            except Exception:
                self.close()
                raise
            rec = np.frombuffer(raw, ct.IDENTITY.row_dtype, count=1)[0]
            version = int(rec["nContractVersion"])
            if version != ct.VERSION:
                self.close()
                raise AdsContractError(
                    ct.IDENTITY.path + ".nContractVersion",
                    f"target speaks contract {version}, this driver {ct.VERSION}",
                )
            mask = int(rec["nNonlinearMask"])
            self._ident = DriverIdentity(
                model=ct.decode_str(rec["sModel"]), serial=ct.decode_str(rec["sSerial"]),
                fs_hz=float(rec["fSampleRate"]),
                nonlinear_supported=tuple(k for i, k in enumerate(ct.NONLINEAR_KINDS)
                                          if mask >> i & 1),
                max_sos_sections=min(int(rec["nMaxSections"]), ct.MAX_SECTIONS),
            )  # fmt: skip
            self._max_samples = min(int(rec["nMaxSamples"]), ct.MAX_SAMPLES)
            self._hard = HardLimits(
                max_abs_u_n=float(rec["fMaxAbsU"]), max_abs_e_m=float(rec["fMaxAbsE"]),
                stroke_m=(float(rec["fStrokeMin"]), float(rec["fStrokeMax"])),
                max_duration_s=float(rec["fMaxDuration"]),
                max_accel_m_s2=float(rec["fMaxAccel"]) or None,
            )  # fmt: skip
            self._subscribe()

    def _subscribe(self) -> None:
        """An on-change notification of ``stStatus``; without one (a target that refuses it)
        the driver polls."""
        s = self._syms[ct.STATUS.path]
        attr = pyads.NotificationAttrib(ct.STATUS.size, pyads.constants.ADSTRANS_SERVERONCHA)
        with self._cond:
            self._pushed = None
        try:
            self._notes = self._conn.add_device_notification(
                (s.group, s.offset), attr, self._on_status
            )
        except pyads.ADSError:
            self._notes = None
            return
        handle = self._notes[0]
        self._thunks += [f for (_, h), f in pyads.pyads_ex.callback_store.items() if h == handle]

    def _on_status(self, notification, _data) -> None:
        """ADS notification thread: keep the pushed ``stStatus``, wake the waiter."""
        head = notification.contents
        if head.cbSampleSize != ct.STATUS.size:
            return
        at = ctypes.addressof(head) + pyads.structs.SAdsNotificationHeader.data.offset
        st = np.frombuffer(ctypes.string_at(at, ct.STATUS.size), ct.STATUS.row_dtype, count=1)[0]
        with self._cond:
            self._pushed, self._pushed_at = st, time.monotonic()
            self.notifications += 1
            self._cond.notify_all()

    def close(self) -> None:
        with self._lock:
            conn, self._conn = self._conn, None
            notes, self._notes = self._notes, None
            self._syms = {}
            if conn is not None:
                try:
                    if notes is not None:
                        conn.del_device_notification(*notes)
                except pyads.ADSError:
                    pass  # the target is gone; its side of the notification with it
                try:
                    conn.close()
                except pyads.ADSError:
                    pass

    def _connected(self) -> pyads.Connection:
        if self._conn is None:
            self.connect()
        return self._conn

    def _lookup(self, sym: ct.Symbol) -> _Sym:
        try:
            info = self._conn.get_symbol(sym.path)
        except pyads.ADSError as exc:
            if exc.err_code == _ERR_SYMBOL_NOT_FOUND:
                raise AdsContractError(sym.path, "no such symbol on the target") from None
            raise
        want = sym.plc_type if not sym.rows else f"ARRAY [0..{sym.rows - 1}] OF {sym.plc_type}"
        if info.symbol_type.replace(" ", "") != want.replace(" ", ""):
            raise AdsContractError(sym.path, f"type {info.symbol_type!r}, contract {want!r}")
        return _Sym(info.index_group, info.index_offset)

    def _io(self, sym: ct.Symbol, what: str, fn):
        """Run ``fn(conn, group, offset)``; any ADS failure drops the connection and raises
        :class:`AdsTransportError` naming ``sym``."""
        with self._lock:
            try:
                conn = self._connected()
                s = self._syms[sym.path]
                return fn(conn, s.group, s.offset)
            except AdsContractError:
                raise
            except (pyads.ADSError, RuntimeError, OSError) as exc:
                self.close()
                raise AdsTransportError(sym.path, f"{what}: {exc}") from None

    def _read(self, sym: ct.Symbol, start: int, size: int) -> bytes:
        out = bytearray()
        for a in range(start, start + size, ct.CHUNK_BYTES):
            n = min(ct.CHUNK_BYTES, start + size - a)
            typ = _blob(n)

            def read(c, g, o, a=a, typ=typ):
                return bytes(c.read(g, o + a, typ, return_ctypes=True))

            out += self._io(sym, f"read {n} B at +{a}", read)
        return bytes(out)

    def _write(self, sym: ct.Symbol, start: int, data: bytes) -> None:
        for a in range(0, len(data), ct.CHUNK_BYTES):
            part = data[a : a + ct.CHUNK_BYTES]
            typ = _blob(len(part))
            value = typ.from_buffer_copy(part)
            at = start + a

            def write(c, g, o, at=at, typ=typ, value=value):
                c.write(g, o + at, value, typ)

            self._io(sym, f"write {len(part)} B at +{at}", write)

    def transact(self, writes: list[tuple[ct.Symbol, bytes]], read: ct.Symbol) -> bytes:
        """Write each ``(symbol, bytes)`` from its start, then read ``read`` whole: one ADS
        sum read-write request (index group ``0xF082``), executed by the target in order."""
        subs = [(s, 0, len(raw)) for s, raw in writes] + [(read, read.size, 0)]
        payload = b"".join(raw for _, raw in writes)
        in_t, out_t = _blob(16 * len(subs) + len(payload)), _blob(8 * len(subs) + read.size)

        def call(c, g, o):
            # addresses resolved here, after _io has (re)connected
            heads = [struct.pack("<IIII", self._syms[s.path].group, self._syms[s.path].offset,
                                 rlen, wlen) for s, rlen, wlen in subs]  # fmt: skip
            value = in_t.from_buffer_copy(b"".join(heads) + payload)
            return bytes(c.read_write(_SUMUP_READWRITE, len(subs), out_t, value, in_t, True))

        raw = self._io(read, f"sum read-write of {len(subs)}", call)
        for i, (s, _, _) in enumerate(subs):
            err = struct.unpack_from("<I", raw, 8 * i)[0]
            if err:
                what = "write" if s is not read else "read"
                raise AdsTransportError(s.path, f"{what} in a sum request: {pyads.ADSError(err)}")
        return raw[8 * len(subs) :]

    def status(self) -> np.ndarray:
        """``stStatus`` as a record (fields of :data:`~hal.backends.ads_contract.STATUS`)."""
        raw = self._read(ct.STATUS, 0, ct.STATUS.size)
        return np.frombuffer(raw, ct.STATUS.row_dtype, count=1)[0]

    def command(
        self, code: ct.Command, before: list[tuple[ct.Symbol, bytes]] = (), **params
    ) -> np.ndarray:
        """Write the symbols ``before``, then ``stCommand``, and read ``stStatus``, in one
        request; poll ``stStatus`` until the ack (a PLC acts in its next cycle; the emulated
        target at once). :class:`Rejected` if refused."""
        with self._lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF or 1
            cmd = np.zeros((), ct.COMMAND.row_dtype)
            cmd["nSeq"], cmd["nCode"] = self._seq, code
            for k, v in params.items():
                cmd[k] = v
            seq = self._seq
            raw = self.transact([*before, (ct.COMMAND, cmd.tobytes())], ct.STATUS)
            # the answer is a status read: a wait after it falls back to reading stStatus
            # only FALLBACK_POLL_S after it, not at once when the last notification is older
            self._polled_at = time.monotonic()
            st = np.frombuffer(raw, ct.STATUS.row_dtype, count=1)[0]
            if int(st["nAckSeq"]) != seq:
                st = self._await_status(lambda s: int(s["nAckSeq"]) == seq, _ACK_TIMEOUT_S)
                if st is None:
                    raise AdsTransportError(ct.STATUS.path, f"no ack of {code.name} in "
                                            f"{_ACK_TIMEOUT_S} s")  # fmt: skip
        if int(st["nResult"]):
            field = ct.decode_str(st["sField"]) or ct.COMMAND.path
            raise Rejected(field, ct.decode_str(st["sReason"]) or f"{code.name} refused")
        return st

    def _await_status(self, done, timeout_s: float) -> np.ndarray | None:
        """The first ``stStatus`` with ``done(status)`` within ``timeout_s``, or None: from a
        notification, or read here once :data:`FALLBACK_POLL_S` passed without one (nor a
        read), every :data:`_POLL_S` when the target sends none. Transport errors raise."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self._notes is not None:
                with self._cond:
                    self._cond.wait_for(
                        lambda: self._pushed is not None and done(self._pushed),
                        max(0.0, min(deadline, self._heard() + FALLBACK_POLL_S) - time.monotonic()),
                    )
                    st, heard = self._pushed, self._heard()
                if st is not None and done(st):
                    return st
                now = time.monotonic()
                if now - heard < FALLBACK_POLL_S:
                    if now >= deadline:
                        return None
                    continue
            else:
                time.sleep(min(_POLL_S, max(0.0, deadline - time.monotonic())))
            st = self.status()
            self._polled_at = time.monotonic()
            if done(st):
                return st
            if self._polled_at >= deadline:
                return None

    def _heard(self) -> float:
        """When the target last told us its status (a notification or our own read)."""
        return max(self._pushed_at, self._polled_at)

    # ---------------------------------------------------------------- AxisDriver
    def identity(self) -> DriverIdentity:
        with self._lock:
            if self._ident is None:
                self.connect()
            return self._ident

    def hard_limits(self) -> HardLimits:
        with self._lock:
            if self._hard is None:
                self.connect()
            return self._hard

    def upload_controller(self, ctrl: ControllerMsg) -> None:
        """Packed now (:class:`Rejected` beyond the contract's sizes), sent with the LOAD."""
        self._controller = ct.pack_controller(ctrl)

    def upload_trajectory(self, sp: Setpoints) -> None:
        """Packed now; sent with the RUN (setpoints beyond one request's chunk: written now)."""
        n = sp.r.size
        if not 1 <= n <= self._max_samples:
            raise Rejected("setpoints", f"{n} samples, the target holds 1..{self._max_samples}")
        rows = np.empty(n, ct.SETPOINTS.row_dtype)
        for c in ct.SETPOINT_CHANNELS:
            rows[c] = getattr(sp, c)
        raw = rows.tobytes()
        if len(raw) + len(self._controller) > ct.CHUNK_BYTES:
            self._write(ct.SETPOINTS, 0, raw)
            raw = b""
        self._pending = (raw, n, None, 0)

    def arm(self, limits: SafetyLimits, seed: int = 0) -> None:
        if self._pending is None:
            raise Rejected("arm", "upload a trajectory first")
        self._pending = (*self._pending[:2], limits, seed)

    def run(self) -> None:
        """One request: controller, setpoints and ``RUN`` (LOAD + ARM + START at the target);
        :class:`Rejected` with the target's field and reason if it refuses any of them."""
        pending, self._pending = self._pending, None
        if pending is None or pending[2] is None:
            raise Rejected("run", "upload a trajectory and arm first")
        raw, n, limits, seed = pending
        before = [(ct.CONTROLLER, self._controller)]
        if raw:
            before.append((ct.SETPOINTS, raw))
        self.command(ct.Command.RUN, before, nSamples=n, fTripAbsE=limits.max_abs_e_m,
                     fTripAbsU=limits.max_abs_u_n, fTripDuration=limits.max_duration_s,
                     nSeed=seed)  # fmt: skip
        self._run_seq = self._seq
        self._started = time.monotonic()
        self._running = True
        self._status = None

    def _run_over(self, st: np.ndarray) -> bool:
        """``st`` says the run started by ``RUN`` #``_run_seq`` ended (an ABORT after it, a
        later seq, ends it too)."""
        since = (int(st["nAckSeq"]) - self._run_seq) & 0xFFFFFFFF
        return since < 0x80000000 and int(st["nState"]) in _TERMINAL

    def wait(self, timeout_s: float) -> bool:
        if not self._running:
            return True
        try:
            st = self._await_status(self._run_over, timeout_s)
        except AdsTransportError:
            self._running = False
            self.abort()
            raise
        if st is None:
            return False
        self._running, self._status = False, st
        return True

    def read_capture(self) -> Capture:
        st = self._status if self._status is not None else self.status()
        n = int(st["nSamplesCaptured"])
        raw = self._read(ct.CAPTURE, 0, n * ct.CAPTURE.row_dtype.itemsize)
        rows = np.frombuffer(raw, ct.CAPTURE.row_dtype, count=n)
        channels = {c: np.ascontiguousarray(rows[c]) for c in ct.CAPTURE_CHANNELS}
        tripped = int(st["nState"]) == ct.State.TRIPPED
        trip = int(st["nTripSample"])
        return Capture(
            "tripped" if tripped else "ok", channels, ct.decode_str(st["sReason"]),
            trip if trip >= 0 else None,
        )  # fmt: skip

    def abort(self) -> None:
        """Best effort and never raises: it is called from the node's abort handler and the
        watchdog thread; a target that cannot be told is found by the next request."""
        try:
            self.command(ct.Command.ABORT)
        except (AdsTransportError, Rejected):
            pass

    def load_safe_controller(self) -> None:
        self._running, self._pending = False, None
        self.command(ct.Command.LOAD_SAFE)


# -------------------------------------------------------------------- node wiring


def make_axis(args) -> DriverAxis:
    """The ``ads`` backend of ``settle hal``: a :class:`DriverAxis` over :class:`AdsDriver`."""
    target = AdsTarget.parse(
        args.target, ams_net_id=args.ams_net_id, ams_port=args.ams_port,
        local_net_id=args.local_net_id, timeout_ms=args.ads_timeout_ms,
    )  # fmt: skip
    return DriverAxis(AdsDriver(target), args.machine, args.axis)
