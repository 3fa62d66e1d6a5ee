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
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from hal.zenoh_config import check_endpoint
from optimizer.families.higs_tuning import HIGS_TUNING_BOUND_RATIO

__all__ = [
    "AxisSpec",
    "ControllerSpec",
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


class ControllerSpec(_Strict):
    """Controller family, the coordinates the optimiser searches, an optional box.

    ``family = "pid"``: PID + low-pass; ``search = "shape"`` (default) searches ``[crossover Hz,
    integrator-zero ratio, derivative-zero ratio, low-pass ratio]`` anchored on the mass line,
    ``"pid"`` searches ``[kp, ki, kd, f]`` in N/m, N/(m s), N s/m, Hz.

    ``family = "higs"``: the lead-lag with a HIGS-based integrator of seed 001 and (default
    ``parallel_lag``) a linear lag in parallel for the base-frame mode
    (:class:`~optimizer.families.higs.HigsFamily`). ``search = "shape"`` (default) searches
    ``[crossover Hz, r_lead, r_lag, r_h, r_i, r_lift(, r_p)]``, every corner a ratio to the
    crossover on the mass line; ``"raw"`` the seed's Table 1 coordinates ``[k (N/m), f_lead,
    f_lag, f_h, f_i, f_lift(, f_p)]`` (Hz). A candidate runs only when the FRF circle
    certificate proves it stable for every plant ``P (1 + Delta)``, ``|Delta| <=
    plant_uncertainty`` (1/3: what the 6 dB modulus margin of the linear loops tolerates; 0
    certifies the measured plant only), and (``df_robustness``) its describing-function loop
    also meets the modulus margin. ``parallel_lag = false``, ``search = "raw"``,
    ``plant_uncertainty = 0`` is seed 001's controller and certificate as published.

    ``lower``/``upper`` are in the searched coordinates. Without them the box is estimated from
    random feasibility checks on the FRF."""

    family: Literal["pid", "higs"] = "pid"
    search: Literal["shape", "pid", "raw"] = "shape"
    lower: list[float] | None = None
    upper: list[float] | None = None
    parallel_lag: bool = True
    plant_uncertainty: float = Field(default=1.0 / 3.0, ge=0.0, lt=1.0)
    df_robustness: bool = False
    tuning_bound_ratio: float | None = Field(default=None, gt=0.0, le=1.0)

    @property
    def tuner_bound_ratio(self) -> float:
        """The ESC tuner aims for ``tuner_bound_ratio x e_b`` (the validation uses ``e_b``):
        ``tuning_bound_ratio``, else 0.9 for the higs family (tuned for e_b itself its loops end
        on the bound's edge and a validation can jump) and 1 for pid (for 0.9 e_b it must wait
        out the base-frame mode: 12.6 ms instead of 8.2 on wb-ref); README, HIGS section."""
        if self.tuning_bound_ratio is not None:
            return self.tuning_bound_ratio
        return HIGS_TUNING_BOUND_RATIO if self.family == "higs" else 1.0

    @property
    def n_parameters(self) -> int:
        if self.family == "pid":
            return 4
        return 7 if self.parallel_lag else 6

    @model_validator(mode="after")
    def _box(self) -> ControllerSpec:
        allowed = {"pid": ("shape", "pid"), "higs": ("shape", "raw")}[self.family]
        if self.search not in allowed:
            raise ValueError(
                f"search: the {self.family} family searches {' or '.join(map(repr, allowed))}"
            )
        if (self.lower is None) != (self.upper is None):
            raise ValueError("lower/upper: give both bounds or neither")
        if self.lower is not None and self.upper is not None:
            n = self.n_parameters
            lag = ", parallel lag" if self.family == "higs" and self.parallel_lag else ""
            for side, bounds in (("lower", self.lower), ("upper", self.upper)):
                if len(bounds) != n:
                    raise ValueError(
                        f"{side}: the {self.family} family ({self.search} coordinates{lag}) "
                        f"has {n} parameters, got {len(bounds)}"
                    )
            for lo, hi in zip(self.lower, self.upper, strict=True):
                if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                    raise ValueError("lower/upper: every bound finite, > 0 and lower < upper")
        return self


class TaskSpec(_Strict):
    """Forward-and-back move of ``distance_m`` (m), ``move_time_s`` and ``dwell_s`` (s) each,
    ``repetitions`` times; settled means ``|e| <= e_b_m`` (m).

    The dwell is the tuning window: 100 ms by default, because the base-frame mode (25 Hz)
    decays in ~40 ms and a shorter window calls loops settled whose error returns above
    ``e_b`` later. Every final controller is validated once with ``validation_dwell_s``."""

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
    ``file`` (a job log ``.mcap`` or an ``.npz`` with ``frequencies_hz``, ``response``)."""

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

    @model_validator(mode="after")
    def _band(self) -> FrfSpec:
        if self.f_max_hz <= self.f_min_hz:
            raise ValueError("f_max_hz: must be > f_min_hz")
        if not 0 < self.mass_band_hz[0] < self.mass_band_hz[1]:
            raise ValueError("mass_band_hz: expected 0 < low < high (Hz)")
        return self


class JobSpec(_Strict):
    """One tuning job; see the module docstring for the file form."""

    name: str = ""
    axis: AxisSpec = Field(default_factory=AxisSpec)
    controller: ControllerSpec = Field(default_factory=ControllerSpec)
    task: TaskSpec = Field(default_factory=TaskSpec)
    tau: TauSpec = Field(default_factory=TauSpec)
    budget: BudgetSpec = Field(default_factory=BudgetSpec)
    feasibility: FeasibilitySettings = Field(default_factory=FeasibilitySettings)
    frf: FrfSpec = Field(default_factory=FrfSpec)
    limits: LimitsSpec = Field(default_factory=LimitsSpec)
    baselines: list[Literal["fba", "ls"]] = Field(default_factory=lambda: ["fba", "ls"])
    seed: int = Field(default=0, ge=0, lt=2**31)

    @model_validator(mode="before")
    @classmethod
    def _family_baselines(cls, data: Any) -> Any:
        # LS places a PID crossover: the higs family compares with the FBA pair only
        ctrl = data.get("controller") if isinstance(data, dict) else None
        family = ctrl.get("family") if isinstance(ctrl, dict) else getattr(ctrl, "family", None)
        if family == "higs" and isinstance(data, dict):
            if "baselines" not in data:
                return {**data, "baselines": ["fba"]}
            if isinstance(data["baselines"], list) and "ls" in data["baselines"]:
                raise ValueError(
                    "baselines: 'ls' tunes a PID; the higs family compares with 'fba' "
                    "(FBA-linear and FBA-HIGS)"
                )
        return data

    @model_validator(mode="after")
    def _unique_baselines(self) -> JobSpec:
        if len(set(self.baselines)) != len(self.baselines):
            raise ValueError("baselines: listed twice")
        return self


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
