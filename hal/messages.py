"""The HAL contract: pydantic models for what crosses a process boundary, and the frame codec.

Models are backend-neutral: a controller is SOS arrays plus a nonlinear element
``{kind: none|higs|reset, params}``; a trajectory is a list of moves. Backends map them to their own
types (the sim backend to :mod:`sim_backend.controller`).

Wire format of one message (a *frame*)::

    b"STL1" | u32 LE header length | header (JSON, utf-8) | array bytes

The header is ``{"type": <model name>, "body": <model JSON>, "arrays": [{"dtype", "shape"}...]}``
where each array inside ``body`` is replaced by ``{"$array": index}`` and its raw little-endian
bytes follow the header back to back, in index order. Floats never travel as JSON lists.
Every request carries ``experiment_id``; its result carries it back, so a retry is idempotent.
"""

from __future__ import annotations

import json
import math
import re
import struct
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    ValidationError,
    WithJsonSchema,
    model_validator,
)

SCHEMA_VERSION = 1
MAGIC = b"STL1"
MAX_FRAME_BYTES = 256 * 1024 * 1024
_ALLOWED_DTYPES = {"<f8": np.float64, "<c16": np.complex128, "<i8": np.int64}
_ID_RE = re.compile(r"^[A-Za-z0-9_.:\-]{1,128}$")


class FieldError(ValueError):
    """An error about one part of a message; ``field`` is its path (``trajectory.moves[1]``)."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class MessageError(FieldError):
    """A frame or message that cannot be decoded/validated."""


# ---------------------------------------------------------------------------- array field types


def _array_validator(dtype: type, ndim: int, cols: int | None = None):
    want = np.dtype(dtype)

    def check(value: Any) -> np.ndarray:
        if (
            type(value) is np.ndarray
            and value.dtype == want
            and value.ndim == ndim
            and (cols is None or value.shape[1] == cols)
            and value.flags.c_contiguous
        ):
            return value  # what the codec produces: nothing to convert
        if isinstance(value, np.ndarray):
            arr = value
        elif isinstance(value, list | tuple):
            # Convenience for in-process construction only; the codec never produces lists.
            arr = np.asarray(value)
        else:
            raise ValueError(f"expected an array, got {type(value).__name__}")
        if dtype is np.complex128:
            if not (np.issubdtype(arr.dtype, np.number)):
                raise ValueError(f"expected a numeric array, got dtype {arr.dtype}")
        elif dtype is np.int64:
            if not np.issubdtype(arr.dtype, np.integer) and arr.size:
                raise ValueError(f"expected an integer array, got dtype {arr.dtype}")
        elif not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            if arr.size:
                raise ValueError(f"expected a real array, got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=dtype)
        if arr.size == 0 and ndim == 2 and cols is not None:
            arr = arr.reshape(0, cols)
        if arr.ndim != ndim:
            raise ValueError(f"expected {ndim} dimension(s), got shape {arr.shape}")
        if cols is not None and arr.shape[1] != cols:
            raise ValueError(f"expected {cols} columns, got shape {arr.shape}")
        return arr

    return check


def _array_type(dtype: type, ndim: int, cols: int | None = None, desc: str = "") -> Any:
    schema = {"type": "object", "description": f"array {desc} (raw bytes in the frame)"}
    return Annotated[
        np.ndarray,
        BeforeValidator(_array_validator(dtype, ndim, cols)),
        PlainSerializer(lambda a: a, return_type=Any),
        WithJsonSchema(schema),
    ]


FloatArray = _array_type(np.float64, 1, desc="float64 (n,)")
ComplexArray = _array_type(np.complex128, 1, desc="complex128 (n,)")
Matrix = _array_type(np.float64, 2, desc="float64 (n, m)")
SosArray = _array_type(np.float64, 2, 6, desc="float64 (n, 6) sos [b0 b1 b2 1 a1 a2]")
SegmentArray = _array_type(np.int64, 2, 3, desc="int64 (n, 3) start, end_of_motion, end_of_dwell")


def _identity_sos() -> np.ndarray:
    return np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])


def _zero_sos() -> np.ndarray:
    return np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])


def _empty() -> np.ndarray:
    return np.zeros(0)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, frozen=True)


ExperimentId = Annotated[str, Field(pattern=_ID_RE.pattern)]

# ---------------------------------------------------------------------------- controller


class HigsParams(_Model):
    """HIGS parameters: ``omega_h_rad_s`` integrator gain (rad/s), ``k_h`` sector gain."""

    omega_h_rad_s: float = Field(gt=0, allow_inf_nan=False)
    k_h: float = Field(gt=0, allow_inf_nan=False)


class ResetParams(_Model):
    """Discrete-time reset element at the axis rate: base system (a, b, c, d), reset matrix."""

    a: Matrix
    b: Matrix
    c: Matrix
    d: Matrix
    a_rho: Matrix
    trigger_sos: SosArray | None = None


class NonlinearElement(_Model):
    """``kind`` none (identity), higs or reset; ``params`` must match the kind."""

    kind: Literal["none", "higs", "reset"] = "none"
    params: HigsParams | ResetParams | None = None

    @model_validator(mode="after")
    def _kind_matches(self) -> NonlinearElement:
        want = {"none": type(None), "higs": HigsParams, "reset": ResetParams}[self.kind]
        if not isinstance(self.params, want):
            got = type(self.params).__name__
            raise ValueError(f"params for kind {self.kind!r} must be {want.__name__}, got {got}")
        return self


class ControllerMsg(_Model):
    """A controller as a drive executes it (DESIGN.md §3.2); all filters SOS at ``fs_hz``."""

    fs_hz: float = Field(gt=0, allow_inf_nan=False)
    c_pre: SosArray = Field(default_factory=_identity_sos)
    nonlinear: NonlinearElement = Field(default_factory=NonlinearElement)
    c_post: SosArray = Field(default_factory=_identity_sos)
    c_par: SosArray = Field(default_factory=_zero_sos)
    c_ff: SosArray = Field(default_factory=_identity_sos)
    ff_gains: FloatArray = Field(default_factory=lambda: np.zeros(5))


# ---------------------------------------------------------------------------- trajectory, limits


class MoveMsg(_Model):
    """One rest-to-rest move: ``distance_m`` signed (m), ``move_time_s``, ``dwell_s`` (s)."""

    distance_m: float = Field(allow_inf_nan=False)
    move_time_s: float = Field(default=0.010, gt=0, allow_inf_nan=False)
    dwell_s: float = Field(default=0.015, ge=0, allow_inf_nan=False)
    profile: Literal["poly7", "jerk_snap"] = "poly7"


class TrajectoryMsg(_Model):
    """Moves executed back to back from ``start_m`` (m) after ``lead_in_s`` (s) at rest."""

    moves: list[MoveMsg] = Field(min_length=1, max_length=1000)
    start_m: float = Field(default=0.0, allow_inf_nan=False)
    lead_in_s: float = Field(default=0.002, ge=0, allow_inf_nan=False)

    def duration_s(self) -> float:
        """Length of one repetition in s."""
        return self.lead_in_s + sum(m.move_time_s + m.dwell_s for m in self.moves)


class SafetyLimits(_Model):
    """Trip limits of one experiment: ``|e|`` (m), ``|u|`` (N), experiment length (s)."""

    max_abs_e_m: float = Field(default=1e-3, gt=0, allow_inf_nan=False)
    max_abs_u_n: float = Field(default=300.0, gt=0, allow_inf_nan=False)
    max_duration_s: float = Field(default=60.0, gt=0, allow_inf_nan=False)


class HardLimits(_Model):
    """What the axis never exceeds: ``|u|`` (N), ``|e|`` (m), stroke (m), experiment length (s)."""

    max_abs_u_n: float = Field(gt=0, allow_inf_nan=False)
    max_abs_e_m: float = Field(gt=0, allow_inf_nan=False)
    stroke_m: tuple[float, float]
    max_duration_s: float = Field(gt=0, allow_inf_nan=False)
    max_accel_m_s2: float | None = Field(default=None, gt=0, allow_inf_nan=False)


# ---------------------------------------------------------------------------- info


class AxisInfo(_Model):
    """Capabilities of one axis, served on ``.../info``."""

    schema_version: int = SCHEMA_VERSION
    machine_id: str
    axis: str
    backend: str
    fs_hz: float
    nonlinear_supported: list[Literal["none", "higs", "reset"]]
    max_sos_sections: int
    hard_limits: HardLimits
    model: str = ""
    serial: str = ""
    state: str = ""
    executions: int = 0
    meta: dict[str, str | int | float | bool] = Field(default_factory=dict)


# ---------------------------------------------------------------------------- experiment

Channel = Literal["r", "y", "e", "u", "u_ff"]
ALL_CHANNELS: tuple[Channel, ...] = ("r", "y", "e", "u", "u_ff")
Status = Literal["ok", "tripped", "rejected", "error"]


class ExperimentRequest(_Model):
    """Run one motion experiment (DESIGN.md §3.3). ``limits`` are clipped to the hard limits."""

    schema_version: Literal[1] = SCHEMA_VERSION
    experiment_id: ExperimentId
    controller: ControllerMsg
    trajectory: TrajectoryMsg
    repetitions: int = Field(default=1, ge=1, le=100)
    channels: list[Channel] = Field(default_factory=lambda: list(ALL_CHANNELS))
    limits: SafetyLimits = Field(default_factory=SafetyLimits)
    seed: int = Field(default=0, ge=0, lt=2**63)
    noise: bool = True


class ExperimentResult(_Model):
    """Outcome of one experiment; channels not captured are empty arrays."""

    schema_version: int = SCHEMA_VERSION
    experiment_id: ExperimentId
    status: Status
    reason: str = ""
    field: str = ""
    trip_sample: int | None = None
    fs_hz: float = 0.0
    r: FloatArray = Field(default_factory=_empty)
    y: FloatArray = Field(default_factory=_empty)
    e: FloatArray = Field(default_factory=_empty)
    u: FloatArray = Field(default_factory=_empty)
    u_ff: FloatArray = Field(default_factory=_empty)
    segments: SegmentArray = Field(default_factory=lambda: np.zeros((0, 3), np.int64))
    duration_s: float = 0.0
    meta: dict[str, str | int | float | bool] = Field(default_factory=dict)


# ---------------------------------------------------------------------------- FRF


class FrfRequest(_Model):
    """Measure the plant FRF ``u -> y`` with a multisine injected at the plant input.

    ``controller`` closes the loop during the measurement. Frequencies in Hz, ``rms_n`` the
    excitation RMS in N, ``period_samples`` one multisine period at the axis rate.
    """

    schema_version: Literal[1] = SCHEMA_VERSION
    experiment_id: ExperimentId
    controller: ControllerMsg
    f_min_hz: float = Field(default=10.0, gt=0, allow_inf_nan=False)
    f_max_hz: float = Field(default=2000.0, gt=0, allow_inf_nan=False)
    n_lines: int = Field(default=200, ge=1, le=100_000)
    grid: Literal["log", "linear", "harmonic"] = "log"
    period_samples: int = Field(default=10_000, ge=16, le=10_000_000)
    periods: int = Field(default=4, ge=1, le=1000)
    transient_periods: int = Field(default=1, ge=0, le=100)
    rms_n: float = Field(default=2.0, gt=0, allow_inf_nan=False)
    seed: int = Field(default=0, ge=0, lt=2**63)
    limits: SafetyLimits = Field(default_factory=SafetyLimits)
    noise: bool = True

    @model_validator(mode="after")
    def _band(self) -> FrfRequest:
        if self.f_max_hz <= self.f_min_hz:
            raise ValueError("f_max_hz must be > f_min_hz")
        if self.transient_periods >= self.periods:
            raise ValueError("transient_periods must be < periods")
        return self


class FrfResult(_Model):
    """Plant response ``P(j 2 pi f)`` (m/N) on ``frequencies_hz``; ``variance`` per point."""

    schema_version: int = SCHEMA_VERSION
    experiment_id: ExperimentId
    status: Status
    reason: str = ""
    field: str = ""
    frequencies_hz: FloatArray = Field(default_factory=_empty)
    response: ComplexArray = Field(default_factory=lambda: np.zeros(0, complex))
    variance: FloatArray = Field(default_factory=_empty)
    coherence: FloatArray = Field(default_factory=_empty)
    meta: dict[str, str | int | float | bool] = Field(default_factory=dict)


# ---------------------------------------------------------------------------- control, errors


class AbortRequest(_Model):
    """Stop the running experiment; with ``experiment_id`` only if it is that one."""

    schema_version: Literal[1] = SCHEMA_VERSION
    experiment_id: ExperimentId | None = None


class AbortReply(_Model):
    schema_version: int = SCHEMA_VERSION
    aborted: bool
    experiment_id: str | None = None


class ErrorReply(_Model):
    """Sent with ``reply_err`` for a request the node could not even parse, or could not run
    (``busy``: another lease holder or a full queue; ``offline``: the axis's device is
    unreachable and the node withdrew the axis until it reconnects)."""

    schema_version: int = SCHEMA_VERSION
    code: Literal["bad_request", "busy", "internal", "offline"]
    field: str
    reason: str
    experiment_id: str | None = None


MESSAGE_TYPES: dict[str, type[BaseModel]] = {
    cls.__name__: cls
    for cls in (
        AxisInfo,
        ExperimentRequest,
        ExperimentResult,
        FrfRequest,
        FrfResult,
        AbortRequest,
        AbortReply,
        ErrorReply,
    )
}

# ---------------------------------------------------------------------------- codec

M = TypeVar("M", bound=BaseModel)


def _strip_arrays(obj: Any, arrays: list[np.ndarray]) -> Any:
    kind = type(obj)
    if kind is dict:
        return {k: _strip_arrays(v, arrays) for k, v in obj.items()}
    if kind is np.ndarray:
        arrays.append(obj)
        return {"$array": len(arrays) - 1}
    if kind is float:
        # json.dumps(nan) writes invalid JSON; keep non-finite scalars explicit.
        return obj if math.isfinite(obj) else {"$float": repr(obj)}
    if kind is list or kind is tuple:
        return [_strip_arrays(v, arrays) for v in obj]
    if isinstance(obj, np.ndarray):
        arrays.append(obj)
        return {"$array": len(arrays) - 1}
    return obj


def encode(msg: BaseModel) -> bytes:
    """Serialise a message model into one frame (see the module docstring)."""
    arrays: list[np.ndarray] = []
    body = _strip_arrays(msg.model_dump(mode="python"), arrays)
    specs = []
    blobs = []
    for a in arrays:
        kind = "<c16" if np.iscomplexobj(a) else ("<i8" if a.dtype.kind in "iu" else "<f8")
        arr = np.ascontiguousarray(a, dtype=kind)
        specs.append({"dtype": kind, "shape": list(arr.shape)})
        blobs.append(arr.tobytes())
    header = json.dumps(
        {"type": type(msg).__name__, "body": body, "arrays": specs}, separators=(",", ":")
    ).encode()
    return b"".join([MAGIC, struct.pack("<I", len(header)), header, *blobs])


def _restore(obj: Any, arrays: list[np.ndarray]) -> Any:
    kind = type(obj)
    if kind is dict:
        if len(obj) == 1:
            if "$array" in obj:
                idx = obj["$array"]
                if type(idx) is not int or not 0 <= idx < len(arrays):
                    raise MessageError("frame.body", f"bad array reference {idx!r}")
                return arrays[idx]
            if "$float" in obj:
                text = obj["$float"]
                if text not in ("nan", "inf", "-inf"):
                    raise MessageError("frame.body", f"bad non-finite float {text!r}")
                return float(text)
        return {k: _restore(v, arrays) for k, v in obj.items()}
    if kind is list:
        return [_restore(v, arrays) for v in obj]
    return obj


def decode_frame(data: bytes) -> tuple[str, dict[str, Any]]:
    """Split a frame into its message type name and body with arrays restored.

    Raises :class:`MessageError` for anything malformed; never another exception type.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError("frame", f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_FRAME_BYTES:
        raise MessageError("frame", f"larger than {MAX_FRAME_BYTES} bytes")
    if len(data) < 8 or data[:4] != MAGIC:
        raise MessageError("frame", "missing STL1 magic (not a Settle HAL frame)")
    (hlen,) = struct.unpack_from("<I", data, 4)
    if 8 + hlen > len(data):
        raise MessageError("frame.header", f"header length {hlen} exceeds the frame")
    try:
        header = json.loads(data[8 : 8 + hlen].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise MessageError("frame.header", f"not valid JSON: {exc}") from None
    if not isinstance(header, dict) or set(header) != {"type", "body", "arrays"}:
        raise MessageError("frame.header", "expected exactly the keys type, body, arrays")
    mtype, body, specs = header["type"], header["body"], header["arrays"]
    if not isinstance(mtype, str) or not isinstance(body, dict) or not isinstance(specs, list):
        raise MessageError("frame.header", "type must be a string, body an object, arrays a list")
    arrays: list[np.ndarray] = []
    offset = 8 + hlen
    for i, spec in enumerate(specs):
        arrays.append(_read_array(data, offset, spec, f"frame.arrays[{i}]"))
        offset += arrays[-1].nbytes
    if offset != len(data):
        raise MessageError("frame.arrays", f"{len(data) - offset} trailing bytes after the arrays")
    try:
        return mtype, _restore(body, arrays)
    except RecursionError:
        raise MessageError("frame.body", "nested too deeply") from None


def _read_array(data: bytes, offset: int, spec: Any, name: str) -> np.ndarray:
    if not isinstance(spec, dict) or set(spec) != {"dtype", "shape"}:
        raise MessageError(name, "expected {dtype, shape}")
    dtype = _ALLOWED_DTYPES.get(spec["dtype"]) if isinstance(spec["dtype"], str) else None
    if dtype is None:
        raise MessageError(f"{name}.dtype", f"unsupported dtype {spec['dtype']!r}")
    shape = spec["shape"]
    if (
        not isinstance(shape, list)
        or len(shape) > 4
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        raise MessageError(f"{name}.shape", f"bad shape {shape!r}")
    count = math.prod(shape)
    nbytes = count * np.dtype(dtype).itemsize
    if offset + nbytes > len(data):
        raise MessageError(name, "array bytes run past the end of the frame")
    return np.frombuffer(data, dtype=dtype, count=count, offset=offset).reshape(shape).copy()


def _first_error_field(exc: ValidationError) -> tuple[str, str]:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"]) or "body"
    return loc, err["msg"]


def decode(data: bytes, expected: type[M]) -> M:
    """Decode a frame into ``expected``; :class:`MessageError` names the bad field."""
    mtype, body = decode_frame(data)
    if mtype != expected.__name__:
        raise MessageError("frame.type", f"expected {expected.__name__}, got {mtype!r}")
    return validate_body(body, expected)


def validate_body(body: dict[str, Any], expected: type[M]) -> M:
    """Validate a decoded body against ``expected``, mapping pydantic errors to MessageError."""
    version = body.get("schema_version", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise MessageError("schema_version", f"unsupported {version!r}, this node speaks 1")
    try:
        return expected.model_validate(body)
    except ValidationError as exc:
        raise MessageError(*_first_error_field(exc)) from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise MessageError("body", str(exc)) from None
