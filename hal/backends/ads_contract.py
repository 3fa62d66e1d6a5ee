"""The ADS target contract: the symbols a TwinCAT PLC exposes for Settle, version 2.

The single source of truth for the driver (:mod:`hal.backends.ads`), the emulated target
(:mod:`hal.backends.ads_target`) and the README table (:func:`markdown`, checked by a test).

Layout rules a PLC programmer implements:

- Every symbol lives in the global variable list ``GVL_Settle`` of the PLC runtime on AMS port
  851; structs are declared with ``{attribute 'pack_mode' := '1'}`` so that their byte layout
  is the plain concatenation of the fields in the order listed here (the numpy dtypes below).
- All floats are LREAL (IEEE float64, little endian): traces travel at full float64 precision.
- Arrays are row-major: ``aSetpoints[k, c]`` is sample ``k`` of channel ``c``.
- The host addresses symbols by the index group / offset it looks up by name (ADS
  ``SYM_INFOBYNAMEEX``) and reads / writes large arrays in chunks of at most ``CHUNK_BYTES`` at
  byte offsets inside the symbol.

Handshake: the host writes ``stCommand`` with a new ``nSeq``; the PLC executes the command in
its next cycle and copies ``nSeq`` to ``stStatus.nAckSeq`` with ``nResult`` (0 accepted,
1 refused, then ``sField`` / ``sReason`` say why). States (``stStatus.nState``)::

    IDLE --LOAD--> LOADED --ARM--> ARMED --START--> RUNNING --> DONE | TRIPPED
    LOAD from IDLE, LOADED, ARMED, DONE, TRIPPED (a refused LOAD leaves IDLE)
    ABORT in RUNNING -> TRIPPED (reason code ABORTED); elsewhere accepted, no change
    LOAD_SAFE from any state -> IDLE with the identification controller (aborts a run first)
    RUN = LOAD, ARM and START executed in one cycle (nSamples and the ARM fields of the same
        command); refused as a whole when any of the three would be (version 2)

``stStatus`` changes are pushed to the host as ADS device notifications (on change,
``ADSTRANS_SERVERONCHA``) when the host registers one; the host also reads ``stStatus``
(at least every 0.1 s while it waits), so a target without notifications works too.

A run captures ``nSamples`` rows into ``aCapture`` and stops early on a trip (``|e|``, ``|u|``,
non-finite values, duration) with ``nTripSample`` and the reason.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError

from hal.messages import ControllerMsg, HigsParams, NonlinearElement, ResetParams
from hal.safety import Rejected

VERSION = 2  # 2: the RUN command
ADS_PORT = 851  # TwinCAT 3 PLC runtime 1
TCP_PORT = 48898  # the ADS/AMS TCP port
PREFIX = "GVL_Settle."
MAX_SECTIONS = 16
MAX_RESET_ORDER = 4
MAX_SAMPLES = 500_000  # 50 s at 10 kHz
CHUNK_BYTES = 128 * 1024
SETPOINT_CHANNELS = ("r", "v", "a", "j", "s", "injection_n")
CAPTURE_CHANNELS = ("r", "y", "e", "u", "u_ff")
NONLINEAR_KINDS = ("none", "higs", "reset")


class State(enum.IntEnum):
    IDLE = 0
    LOADED = 1
    ARMED = 2
    RUNNING = 3
    DONE = 4
    TRIPPED = 5


class Command(enum.IntEnum):
    NONE = 0
    LOAD = 1
    ARM = 2
    START = 3
    ABORT = 4
    LOAD_SAFE = 5
    RUN = 6  # LOAD + ARM + START in one command: one host round trip per experiment


class TripReason(enum.IntEnum):
    NONE = 0
    ABS_E = 1
    ABS_U = 2
    NON_FINITE = 3
    DURATION = 4
    ABORTED = 5
    OTHER = 6


_PLC_DTYPES = {"LREAL": "<f8", "UDINT": "<u4", "DINT": "<i4", "ULINT": "<u8"}


@dataclass(frozen=True)
class Field:
    """One field: ``plc`` type (LREAL, UDINT, DINT, ULINT, STRING(n)), array ``shape``, unit."""

    name: str
    plc: str
    unit: str
    doc: str
    shape: tuple[int, ...] = ()

    @functools.cached_property
    def dtype(self) -> np.dtype:
        if self.plc.startswith("STRING("):
            return np.dtype(f"S{int(self.plc[7:-1]) + 1}")
        return np.dtype(_PLC_DTYPES[self.plc])

    def plc_decl(self) -> str:
        if not self.shape:
            return self.plc
        dims = ", ".join(f"0..{n - 1}" for n in self.shape)
        return f"ARRAY[{dims}] OF {self.plc}"


@dataclass(frozen=True)
class Symbol:
    """One ADS symbol ``GVL_Settle.<name>``: a struct of ``fields`` or an array of rows.

    ``access`` is who writes it: ``host`` (the driver), ``plc``, or ``emulator`` (fault switches
    of the emulated target only; a real PLC does not declare them). ``rows`` > 0 makes the
    symbol ``ARRAY[0..rows-1]`` of the struct (the big sample buffers).
    """

    name: str
    plc_type: str
    access: str
    doc: str
    fields: tuple[Field, ...]
    rows: int = 0

    @property
    def path(self) -> str:
        return PREFIX + self.name

    # cached: the target and the driver look these up several times per experiment
    @functools.cached_property
    def row_dtype(self) -> np.dtype:
        return np.dtype([(f.name, f.dtype, f.shape) for f in self.fields])

    @functools.cached_property
    def size(self) -> int:
        return self.row_dtype.itemsize * max(self.rows, 1)


def _sos(name: str, what: str) -> tuple[Field, Field]:
    return (
        Field(f"n{name}Sections", "UDINT", "-", f"sections used in a{name} (1..{MAX_SECTIONS})"),
        Field(f"a{name}", "LREAL", "-", f"{what}, rows [b0 b1 b2 1 a1 a2]", (MAX_SECTIONS, 6)),
    )


_NR = MAX_RESET_ORDER
IDENTITY = Symbol(
    "stIdentity", "ST_SettleIdentity", "plc", "what the axis is; read at connect",
    (
        Field("nContractVersion", "UDINT", "-", f"this contract's version ({VERSION})"),
        Field("fSampleRate", "LREAL", "Hz", "servo rate"),
        Field("nNonlinearMask", "UDINT", "-", "supported N: bit0 none, bit1 HIGS, bit2 reset"),
        Field("nMaxSections", "UDINT", "-", f"SOS sections per filter, <= {MAX_SECTIONS}"),
        Field("nMaxSamples", "UDINT", "-", f"rows of aSetpoints / aCapture, <= {MAX_SAMPLES}"),
        Field("fMaxAbsU", "LREAL", "N", "hard force limit"),
        Field("fMaxAbsE", "LREAL", "m", "hard error limit"),
        Field("fStrokeMin", "LREAL", "m", "stroke, lower end"),
        Field("fStrokeMax", "LREAL", "m", "stroke, upper end"),
        Field("fMaxDuration", "LREAL", "s", "longest run"),
        Field("fMaxAccel", "LREAL", "m/s^2", "largest reference acceleration"),
        Field("sModel", "STRING(39)", "-", "drive / machine model"),
        Field("sSerial", "STRING(39)", "-", "serial number"),
    ),
)  # fmt: skip
CONTROLLER = Symbol(
    "stController", "ST_SettleController", "host", "the controller of the next LOAD (DESIGN §3.2)",
    (
        *_sos("Pre", "C_pre"),
        *_sos("Post", "C_post"),
        *_sos("Par", "C_par (parallel path)"),
        *_sos("Ff", "C_ff (feedforward filter)"),
        Field("aFfGains", "LREAL", "N/(m/s^k)", "a1..a5 on r, v, a, j, s", (5,)),
        Field("nNonlinear", "UDINT", "-", "element N: 0 none, 1 HIGS, 2 reset"),
        Field("fHigsOmegaH", "LREAL", "rad/s", "HIGS integrator gain omega_h"),
        Field("fHigsKh", "LREAL", "-", "HIGS sector gain k_h"),
        Field("nResetOrder", "UDINT", "-", f"reset element states n (1..{_NR})"),
        Field("aResetA", "LREAL", "-", "discrete A_R, top-left n x n used", (_NR, _NR)),
        Field("aResetB", "LREAL", "-", "discrete B_R (n x 1)", (_NR,)),
        Field("aResetC", "LREAL", "-", "discrete C_R (1 x n)", (_NR,)),
        Field("fResetD", "LREAL", "-", "discrete D_R"),
        Field("aResetARho", "LREAL", "-", "reset matrix A_rho, top-left n x n used", (_NR, _NR)),
        *_sos("Trigger", "reset trigger filter on e (nTriggerSections 0 = trigger on N's input)"),
    ),
)  # fmt: skip
SETPOINTS = Symbol(
    "aSetpoints",
    "ST_SettleSetpoint",
    "host",
    "sampled reference of the next LOAD",
    (
        Field("r", "LREAL", "m", "position"),
        Field("v", "LREAL", "m/s", "velocity"),
        Field("a", "LREAL", "m/s^2", "acceleration"),
        Field("j", "LREAL", "m/s^3", "jerk"),
        Field("s", "LREAL", "m/s^4", "snap"),
        Field("injection_n", "LREAL", "N", "added to the plant input (FRF excitation)"),
    ),
    rows=MAX_SAMPLES,
)
COMMAND = Symbol(
    "stCommand",
    "ST_SettleCommand",
    "host",
    "one command; a new nSeq triggers it",
    (
        Field("nSeq", "UDINT", "-", "incremented by the host for every command"),
        Field(
            "nCode", "UDINT", "-", "1 LOAD, 2 ARM, 3 START, 4 ABORT, 5 LOAD_SAFE, 6 RUN (= 1, 2, 3)"
        ),
        Field("nSamples", "UDINT", "-", "LOAD, RUN: rows of aSetpoints to run"),
        Field("fTripAbsE", "LREAL", "m", "ARM, RUN: trip on abs(e) above"),
        Field("fTripAbsU", "LREAL", "N", "ARM, RUN: trip on abs(u) above"),
        Field("fTripDuration", "LREAL", "s", "ARM, RUN: trip when the run lasts longer"),
        Field("nSeed", "ULINT", "-", "ARM, RUN: noise seed (simulated targets only)"),
    ),
)
STATUS = Symbol(
    "stStatus", "ST_SettleStatus", "plc", "handshake and run state; notified on change, polled",
    (
        Field("nState", "UDINT", "-", "0 IDLE, 1 LOADED, 2 ARMED, 3 RUNNING, 4 DONE, 5 TRIPPED"),
        Field("nAckSeq", "UDINT", "-", "nSeq of the last executed command"),
        Field("nResult", "UDINT", "-", "of that command: 0 accepted, 1 refused"),
        Field("nSamplesCaptured", "UDINT", "-", "valid rows of aCapture"),
        Field("nTripSample", "DINT", "-", "sample of the trip, -1 none"),
        Field("nTripReason", "UDINT", "-", "0 none, 1 abs(e), 2 abs(u), 3 non-finite, 4 duration, "
              "5 aborted, 6 other"),
        Field("nCycle", "UDINT", "-", "PLC cycle counter (changes while the task runs)"),
        Field("sField", "STRING(63)", "-", "refused command: the offending field"),
        Field("sReason", "STRING(191)", "-", "refusal or trip reason, human readable"),
    ),
)  # fmt: skip
CAPTURE = Symbol(
    "aCapture",
    "ST_SettleCapture",
    "plc",
    "signals of the last run, nSamplesCaptured rows",
    (
        Field("r", "LREAL", "m", "reference"),
        Field("y", "LREAL", "m", "measured position"),
        Field("e", "LREAL", "m", "servo error r - y"),
        Field("u", "LREAL", "N", "plant input"),
        Field("u_ff", "LREAL", "N", "feedforward part of u"),
    ),
    rows=MAX_SAMPLES,
)
FAULTS = Symbol(
    "stFault",
    "ST_SettleFault",
    "emulator",
    "fault switches of the emulated target (tests)",
    (
        Field("nRejectController", "UDINT", "-", "1: refuse every LOAD (field controller)"),
        Field("nTripAtSample", "DINT", "-", ">= 0: trip the next runs at that sample"),
        Field("nStallMs", "UDINT", "ms", "> 0: after the next START stop answering this long"),
        Field("nDropAfterStart", "UDINT", "-", "1: after the next START drop every connection"),
    ),
)

SYMBOLS: tuple[Symbol, ...] = (IDENTITY, CONTROLLER, SETPOINTS, COMMAND, STATUS, CAPTURE, FAULTS)
PLC_SYMBOLS = tuple(s for s in SYMBOLS if s.access != "emulator")


def decode_str(raw: bytes) -> str:
    """A PLC STRING field (NUL-terminated, latin-1) as text."""
    return bytes(raw).split(b"\0", 1)[0].decode("latin-1")


def markdown() -> str:
    """The contract as the README's tables (the test keeps the README equal to this)."""
    lines = [
        f"Contract version {VERSION}, AMS port {ADS_PORT}, symbols `{PREFIX}<name>`, structs with "
        "`pack_mode 1`; large arrays read/written in chunks of at most "
        f"{CHUNK_BYTES} bytes.",
        "",
        "| symbol | type | written by | size (bytes) | meaning |",
        "| --- | --- | --- | --- | --- |",
    ]
    for s in SYMBOLS:
        decl = f"ARRAY[0..{s.rows - 1}] OF {s.plc_type}" if s.rows else s.plc_type
        lines.append(f"| `{s.path}` | `{decl}` | {s.access} | {s.size} | {s.doc} |")
    for s in SYMBOLS:
        lines += ["", f"`{s.plc_type}`:", "", "| field | PLC type | unit | meaning |"]
        lines.append("| --- | --- | --- | --- |")
        lines += [f"| `{f.name}` | `{f.plc_decl()}` | {f.unit} | {f.doc} |" for f in s.fields]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------ controller codec


def pack_controller(ctrl: ControllerMsg) -> bytes:
    """``stController`` for ``ctrl``; :class:`Rejected` naming the field beyond the contract."""
    rec = np.zeros((), CONTROLLER.row_dtype)
    for name, sos in (("Pre", ctrl.c_pre), ("Post", ctrl.c_post), ("Par", ctrl.c_par),
                      ("Ff", ctrl.c_ff)):  # fmt: skip
        _put_sos(rec, name, sos, f"controller.c_{name.lower()}")
    rec["aFfGains"] = ctrl.ff_gains
    nl = ctrl.nonlinear
    rec["nNonlinear"] = NONLINEAR_KINDS.index(nl.kind)
    if nl.kind == "higs":
        rec["fHigsOmegaH"], rec["fHigsKh"] = nl.params.omega_h_rad_s, nl.params.k_h
    elif nl.kind == "reset":
        p = nl.params
        n = p.a.shape[0]
        if not 1 <= n <= MAX_RESET_ORDER:
            raise Rejected("controller.nonlinear.params.a", f"order {n}, the target takes "
                           f"1..{MAX_RESET_ORDER}")  # fmt: skip
        for key, m, shape in (("a", p.a, (n, n)), ("b", p.b, (n, 1)), ("c", p.c, (1, n)),
                              ("d", p.d, (1, 1)), ("a_rho", p.a_rho, (n, n))):  # fmt: skip
            if m.shape != shape:
                raise Rejected(f"controller.nonlinear.params.{key}", f"shape {m.shape}, "
                               f"expected {shape}")  # fmt: skip
        rec["nResetOrder"] = n
        rec["aResetA"][:n, :n] = p.a
        rec["aResetB"][:n] = p.b[:, 0]
        rec["aResetC"][:n] = p.c[0]
        rec["fResetD"] = p.d[0, 0]
        rec["aResetARho"][:n, :n] = p.a_rho
        if p.trigger_sos is not None:
            _put_sos(rec, "Trigger", p.trigger_sos, "controller.nonlinear.params.trigger_sos")
    return rec.tobytes()


def unpack_controller(raw: bytes, fs_hz: float) -> ControllerMsg:
    """The controller in ``stController`` bytes; :class:`Rejected` for counts out of range."""
    rec = np.frombuffer(raw, CONTROLLER.row_dtype, count=1)[0]
    sos = {name: _get_sos(rec, name) for name in ("Pre", "Post", "Par", "Ff")}
    kind_i = int(rec["nNonlinear"])
    if kind_i >= len(NONLINEAR_KINDS):
        raise Rejected("controller.nonlinear.kind", f"code {kind_i} is not 0, 1 or 2")
    kind = NONLINEAR_KINDS[kind_i]
    params: HigsParams | ResetParams | None = None
    try:
        if kind == "higs":
            params = HigsParams(omega_h_rad_s=float(rec["fHigsOmegaH"]), k_h=float(rec["fHigsKh"]))
        elif kind == "reset":
            n = int(rec["nResetOrder"])
            if not 1 <= n <= MAX_RESET_ORDER:
                raise Rejected("controller.nonlinear.params.a", f"order {n} out of range")
            trig = _get_sos(rec, "Trigger") if int(rec["nTriggerSections"]) else None
            params = ResetParams(
                a=rec["aResetA"][:n, :n], b=rec["aResetB"][:n, None], c=rec["aResetC"][None, :n],
                d=np.array([[rec["fResetD"]]]), a_rho=rec["aResetARho"][:n, :n], trigger_sos=trig,
            )  # fmt: skip
        return ControllerMsg(
            fs_hz=fs_hz, c_pre=sos["Pre"], nonlinear=NonlinearElement(kind=kind, params=params),
            c_post=sos["Post"], c_par=sos["Par"], c_ff=sos["Ff"],
            ff_gains=np.array(rec["aFfGains"]),
        )  # fmt: skip
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"])
        raise Rejected(f"controller.{where}".rstrip("."), err["msg"]) from None


def _put_sos(rec: np.ndarray, name: str, sos: np.ndarray, field_path: str) -> None:
    n = sos.shape[0]
    if not 1 <= n <= MAX_SECTIONS:
        raise Rejected(field_path, f"{n} sections, the target takes 1..{MAX_SECTIONS}")
    rec[f"n{name}Sections"] = n
    rec[f"a{name}"][:n] = sos


def _get_sos(rec: np.ndarray, name: str) -> np.ndarray:
    n = int(rec[f"n{name}Sections"])
    if not 1 <= n <= MAX_SECTIONS:
        raise Rejected(f"stController.n{name}Sections", f"{n} outside 1..{MAX_SECTIONS}")
    return np.array(rec[f"a{name}"][:n])
