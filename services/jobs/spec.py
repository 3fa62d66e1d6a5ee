"""The job spec: what one tuning job does, validated at the process boundary.

Loaded from a TOML or JSON file (:func:`load_spec`) or a REST body (:func:`parse_spec`). Units
are SI (m, s, N), frequencies in Hz, ``tau`` in samples after the end of motion. Every
validation error is reported as ``field.path: reason`` (:class:`SpecError`).

Example ``job.toml``::

    name = "wb-001 x pid"
    seed = 0
    baselines = ["fba", "ls"]

    [axis]
    machine = "wb-001"
    endpoint = "tcp/127.0.0.1:7447"   # or "embedded": start a simulated axis node

    [task]
    distance_m = 2e-3
    move_time_s = 0.010
    dwell_s = 0.1
    repetitions = 1
    e_b_m = 1e-6

    [budget]
    max_experiments = 300
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    GetJsonSchemaHandler,
    SerializeAsAny,
    ValidationError,
    ValidatorFunctionWrapHandler,
    field_validator,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema

from hal.zenoh_config import check_endpoint
from optimizer.tuning import registry
from optimizer.tuning.method import ControllerSpecBase

__all__ = [
    "AxisSpec",
    "TaskSpec",
    "TauSpec",
    "BudgetSpec",
    "FeasibilitySettings",
    "GainLimit",
    "FrfSpec",
    "LimitsSpec",
    "JobSpec",
    "SpecError",
    "load_spec",
    "parse_spec",
    "parse_logged_spec",
    "format_errors",
]


# the longest experiment a task may ask for (s): 2 moves x repetitions x (move + dwell); longer
# ones only fill memory (a 1e6 s dwell at 10 kHz is 10^10 samples) and trip the axis anyway
MAX_EXPERIMENT_S = 60.0


def at_most(limit: float, unit: str) -> AfterValidator:
    """An upper bound whose message names the unit: ``at most 10 s, got 1e+06``."""

    def check(value: Any) -> Any:
        if value is not None and value > limit:
            raise ValueError(f"at most {limit:g} {unit}, got {value:g}")
        return value

    return AfterValidator(check)


Seconds = Annotated[float, at_most(3600.0, "s")]
Hz = Annotated[float, at_most(100_000.0, "Hz")]


class _Strict(BaseModel):
    # A misspelt key must be an error, not a silently ignored default.
    model_config = ConfigDict(extra="forbid", frozen=True)


class AxisSpec(_Strict):
    """Which axis: ``machine`` id, ``axis`` name, and the Zenoh ``endpoint`` of its node (or
    ``"embedded"``: start a simulated ``machine`` node on loopback for this job)."""

    machine: str = Field(
        default="wb-ref", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$"
    )
    axis: str = Field(default="x", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    endpoint: str = Field(default="embedded", min_length=1, max_length=256)
    lost_timeout_s: Seconds = Field(default=30.0, gt=0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _endpoint(self) -> AxisSpec:
        if self.endpoint != "embedded":
            check_endpoint("endpoint", self.endpoint)
        return self


class TaskSpec(_Strict):
    """Forward-and-back move of ``distance_m`` (m), ``move_time_s`` and ``dwell_s`` (s) each,
    ``repetitions`` times; settled means ``|e| <= e_b_m`` (m).

    The dwell is the tuning window: 100 ms by default, because the base-frame mode (25 Hz)
    decays in ~40 ms and a shorter window calls loops settled whose error returns above
    ``e_b`` later. Every final controller is validated with ``validation_dwell_s`` (its
    ``worst_settling_ms``) and once more on ``dwell_s`` itself (``task_settling_ms``: after the
    task's rest a slow tail of one move is still there when the next starts)."""

    kind: Literal["forward_back"] = "forward_back"
    distance_m: Annotated[float, at_most(0.5, "m")] = Field(default=2e-3, gt=0, allow_inf_nan=False)
    move_time_s: Annotated[float, at_most(10.0, "s")] = Field(
        default=0.010, gt=0, allow_inf_nan=False
    )
    dwell_s: Annotated[float, at_most(10.0, "s")] = Field(default=0.1, gt=0, allow_inf_nan=False)
    validation_dwell_s: Annotated[float, at_most(10.0, "s")] = Field(
        default=0.2, gt=0, allow_inf_nan=False
    )
    repetitions: Annotated[int, at_most(100, "repetitions")] = Field(default=1, ge=1)
    e_b_m: Annotated[float, at_most(1e-2, "m")] = Field(default=1e-6, gt=0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _length(self) -> TaskSpec:
        dwell = max(self.dwell_s, self.validation_dwell_s)
        t = 2 * self.repetitions * (self.move_time_s + dwell)
        if t > MAX_EXPERIMENT_S:
            raise ValueError(
                f"repetitions: an experiment (2 moves x repetitions x (move_time_s + dwell)) "
                f"would last {t:g} s, at most {MAX_EXPERIMENT_S:g} s"
            )
        return self


class TauSpec(_Strict):
    """Bisection interval of the settling time ``tau`` (samples after the end of motion);
    ``hi = None`` = the last sample of the dwell."""

    lo: Annotated[int, at_most(1_000_000, "samples")] = Field(default=0, ge=0)
    hi: Annotated[int | None, at_most(1_000_000, "samples")] = Field(default=None, ge=1)
    tol: Annotated[int, at_most(100_000, "samples")] = Field(default=1, ge=1)

    @model_validator(mode="after")
    def _order(self) -> TauSpec:
        if self.hi is not None and self.hi <= self.lo:
            raise ValueError(f"hi: must be > lo = {self.lo}")
        return self


class BudgetSpec(_Strict):
    """Experiments in total and per ``tau``; wall time (s) of the tuner (None = unlimited)."""

    max_experiments: Annotated[int, at_most(1_000_000, "experiments")] = Field(default=300, ge=1)
    max_experiments_per_tau: Annotated[int, at_most(1_000_000, "experiments")] = Field(
        default=150, ge=1
    )
    max_wall_s: Annotated[float | None, at_most(7 * 86400.0, "s")] = Field(
        default=None, gt=0, allow_inf_nan=False
    )


class GainLimit(_Strict):
    """``|L| <= max_db`` (dB) on ``[f_from_hz, f_to_hz]`` (Hz)."""

    f_from_hz: float = Field(gt=0, allow_inf_nan=False)
    f_to_hz: float = Field(gt=0, allow_inf_nan=False)
    max_db: float = Field(allow_inf_nan=False)

    @model_validator(mode="after")
    def _band(self) -> GainLimit:
        if self.f_to_hz <= self.f_from_hz:
            raise ValueError("f_to_hz: must be > f_from_hz")
        return self


class FeasibilitySettings(_Strict):
    """FRF checks before any experiment: modulus margin (dB, ``max |S|``) and open-loop gain
    limits."""

    modulus_margin_db: Annotated[float, at_most(40.0, "dB")] = Field(
        default=6.02, gt=0, allow_inf_nan=False
    )
    gain_limits: list[GainLimit] = Field(default_factory=list, max_length=64)


class LimitsSpec(_Strict):
    """Trip limits of every tuning and validation experiment: ``|e|`` (m), ``|u|`` command (N),
    experiment length (s). The node clips them to the axis's hard limits."""

    max_abs_e_m: Annotated[float, at_most(0.1, "m")] = Field(
        default=1e-3, gt=0, allow_inf_nan=False
    )
    max_abs_u_n: Annotated[float, at_most(10_000.0, "N")] = Field(
        default=300.0, gt=0, allow_inf_nan=False
    )
    max_duration_s: Annotated[float, at_most(600.0, "s")] = Field(
        default=60.0, gt=0, allow_inf_nan=False
    )


class FrfSpec(_Strict):
    """Measure the FRF (multisine ``f_min_hz``..``f_max_hz``, ``lines`` points, ``rms_n`` N,
    identification PID at ``id_crossover_hz`` for a ``id_mass_guess_kg`` mass) or read it from
    ``file`` (a job log ``.mcap`` or an ``.npz`` with ``frequencies_hz``, ``response``).

    ``second_amplitude_ratio``: a second identification at that fraction of ``rms_n``; friction
    shows as amplitude dependence, and the certificate then covers every plant the two FRFs
    could come from with a 2 % floor instead of a flat 10 % (README, certificates). None: one
    FRF (a file gives one)."""

    file: str | None = Field(default=None, min_length=1, max_length=1024)
    f_min_hz: Hz = Field(default=10.0, gt=0, allow_inf_nan=False)
    f_max_hz: Hz = Field(default=4000.0, gt=0, allow_inf_nan=False)
    lines: Annotated[int, at_most(100_000, "lines")] = Field(default=300, ge=10)
    rms_n: Annotated[float, at_most(1000.0, "N")] = Field(default=40.0, gt=0, allow_inf_nan=False)
    id_crossover_hz: Hz = Field(default=100.0, gt=0, allow_inf_nan=False)
    id_mass_guess_kg: Annotated[float, at_most(10_000.0, "kg")] = Field(
        default=1.5, gt=0, allow_inf_nan=False
    )
    mass_band_hz: tuple[Hz, Hz] = (40.0, 200.0)
    second_amplitude_ratio: float | None = Field(default=0.5, gt=0.0, lt=1.0)

    @model_validator(mode="after")
    def _band(self) -> FrfSpec:
        if self.f_max_hz <= self.f_min_hz:
            raise ValueError("f_max_hz: must be > f_min_hz")
        if not 0 < self.mass_band_hz[0] < self.mass_band_hz[1]:
            raise ValueError("mass_band_hz: expected 0 < low < high (Hz)")
        return self


class _RegisteredControllers:
    """JSON schema of the ``controller`` field: one of the registered families' sections."""

    def __get_pydantic_json_schema__(
        self, core_schema: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        models = [registry.tuning_class(f).spec_model for f in registry.families()]
        return {
            "oneOf": [handler(m.__pydantic_core_schema__) for m in models],
            "discriminator": {"propertyName": "family"},
        }


class JobSpec(_Strict):
    """One tuning job; see the module docstring for the file form. ``controller`` is the
    section of a registered family (:mod:`optimizer.tuning.registry`, by ``family``, default
    ``"pid"``); ``baselines`` the comparisons it offers (default: the family's own)."""

    name: str = ""
    axis: AxisSpec = Field(default_factory=AxisSpec)
    controller: Annotated[SerializeAsAny[ControllerSpecBase], _RegisteredControllers()] = Field(
        default_factory=lambda: registry.parse_controller({})
    )
    task: TaskSpec = Field(default_factory=TaskSpec)
    tau: TauSpec = Field(default_factory=TauSpec)
    budget: BudgetSpec = Field(default_factory=BudgetSpec)
    feasibility: FeasibilitySettings = Field(default_factory=FeasibilitySettings)
    frf: FrfSpec = Field(default_factory=FrfSpec)
    limits: LimitsSpec = Field(default_factory=LimitsSpec)
    baselines: list[str] = Field(default_factory=lambda: list(_default_baselines({})))
    seed: int = Field(default=0, ge=0, lt=2**31)

    @field_validator("controller", mode="wrap")
    @classmethod
    def _controller(cls, value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
        return registry.parse_controller({} if value is None else value)

    @model_validator(mode="before")
    @classmethod
    def _family_baselines(cls, data: Any) -> Any:
        if isinstance(data, dict) and "baselines" not in data:
            return {**data, "baselines": list(_default_baselines(data.get("controller")))}
        return data

    @model_validator(mode="after")
    def _offered_baselines(self) -> JobSpec:
        offered = registry.tuning_class(self.controller.family).baseline_names
        for name in self.baselines:
            if name not in offered:
                raise ValueError(
                    f"baselines: {name!r} is not a baseline of the {self.controller.family} "
                    f"family (it offers {', '.join(map(repr, offered))})"
                )
        if len(set(self.baselines)) != len(self.baselines):
            raise ValueError("baselines: listed twice")
        return self


def _default_baselines(controller: Any) -> tuple[str, ...]:
    """The default comparisons of a ``[controller]`` section's family (none if it is unknown:
    the controller's own error says why)."""
    if isinstance(controller, ControllerSpecBase):
        family = controller.family
    elif isinstance(controller, dict):
        family = controller.get("family", registry.DEFAULT_FAMILY)
    else:
        family = registry.DEFAULT_FAMILY
    try:
        return registry.tuning_class(family).default_baselines
    except ValueError:
        return ()


class SpecError(ValueError):
    """An invalid spec; ``errors`` lists ``(field.path, reason)``; ``str()`` is one line each."""

    def __init__(self, errors: list[tuple[str, str]], source: str = "") -> None:
        self.errors = errors
        self.source = source
        prefix = f"{source}: " if source else ""
        super().__init__(prefix + "; ".join(f"{p}: {r}" for p, r in errors))


def format_errors(exc: ValidationError) -> list[tuple[str, str]]:
    """``(field.path, reason)`` per pydantic error; loc joined by '.' (list indices too)."""
    out = []
    for err in exc.errors():
        loc = [str(x) for x in err["loc"]]
        msg = str(err["msg"])
        # a model validator reports 'Value error, field: reason' at the model's own path
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
            head, sep, rest = msg.partition(": ")
            if sep and " " not in head:
                loc.append(head)
                msg = rest
        out.append((".".join(loc) or "(spec)", msg))
    return out


def parse_spec(data: Any, source: str = "") -> JobSpec:
    """A :class:`JobSpec` from a decoded mapping (REST body, TOML, JSON); raises SpecError."""
    if not isinstance(data, dict):
        raise SpecError([("(spec)", f"expected a table/object, got {type(data).__name__}")], source)
    try:
        return JobSpec.model_validate(data)
    except ValidationError as exc:
        raise SpecError(format_errors(exc), source) from None


#: fields added after the first logs were written, with the value that reproduces the pipeline
#: of a log that lacks them (a resumed job must ask for the same experiments)
_LOGGED_BEFORE = {("frf", "second_amplitude_ratio"): None}


def parse_logged_spec(data: Any, source: str = "") -> JobSpec:
    """:func:`parse_spec` of a spec read back from a job log (resume): a field the log's
    release did not have takes the value that release behaved as (:data:`_LOGGED_BEFORE`)."""
    if isinstance(data, dict):
        data = {**data}
        for (section, key), value in _LOGGED_BEFORE.items():
            part = data.get(section)
            if isinstance(part, dict) and key not in part:
                data[section] = {**part, key: value}
            elif part is None:
                data[section] = {key: value}
    return parse_spec(data, source)


def load_spec(path: str | Path) -> JobSpec:
    """Read a ``.toml`` or ``.json`` job file; raises SpecError naming the file and fields."""
    p = Path(path)
    name = str(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise SpecError([("(file)", exc.strerror or str(exc))], name) from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text)
    except json.JSONDecodeError as exc:
        raise SpecError(
            [("(file)", f"invalid JSON at line {exc.lineno}: {exc.msg}")], name
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError([("(file)", f"invalid TOML: {exc}")], name) from None
    return parse_spec(data, name)
