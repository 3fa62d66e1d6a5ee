"""The fleet spec: which machines, how many at once, the job every axis gets, the common design.

Machines are listed (``machines = ["wb-001", "wb-002"]``) or selected among the live axes by a
key expression over the machine id (``select = "wb-0*"``: ``*`` matches within the id, as a
zenoh ``$*`` chunk wildcard). ``job`` is an ordinary job spec without ``[axis]`` (its fields and
defaults as ``settle run``'s). Example ``fleet.toml``::

    name = "line 3"
    select = "wb-0*"
    routers = ["tcp/10.0.0.5:7447"]     # settle fleet connects to these as a Zenoh client
    max_concurrent = 4
    [job.budget]
    max_experiments = 300
    [common]
    subset = 3                           # machines the common design is tuned on in the loop
    max_experiments = 300

Every validation error names its field (``job.task.e_b_m: Input should be greater than 0``).
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from hal.zenoh_config import check_endpoint
from services.jobs.spec import AxisSpec, JobSpec, SpecError, format_errors, parse_spec

__all__ = ["CommonSpec", "FleetSpec", "load_fleet_spec", "parse_fleet_spec", "select_machines"]

_MACHINE = r"^[A-Za-z0-9_.-]+$"
_SELECT = r"^[A-Za-z0-9_.*-]+$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CommonSpec(_Strict):
    """The one controller for every machine: ``enabled``; ``subset``: how many machines the
    cascaded tuner runs each candidate on (the worst settling time over them is its cost; the
    machines whose FRF-only common design settles slowest); ``max_experiments``: its budget in
    candidates (each costs ``subset`` axis experiments)."""

    enabled: bool = True
    subset: int = Field(default=3, ge=1, le=64)
    max_experiments: int = Field(default=300, ge=1, le=100_000)
    max_experiments_per_tau: int = Field(default=100, ge=1, le=100_000)


class FleetSpec(_Strict):
    """See the module docstring. ``max_concurrent``: jobs of this fleet live at once, over
    every service instance."""

    name: str = Field(default="fleet", max_length=200)
    machines: list[str] | None = Field(default=None, min_length=1, max_length=1000)
    select: str | None = Field(default=None, min_length=1, max_length=64, pattern=_SELECT)
    axis: str = Field(default="x", min_length=1, max_length=64, pattern=_MACHINE)
    routers: list[str] = Field(default_factory=list, max_length=16)
    max_concurrent: int = Field(default=4, ge=1, le=256)
    job: dict[str, Any] = Field(default_factory=dict)
    common: CommonSpec = Field(default_factory=CommonSpec)

    @field_validator("machines")
    @classmethod
    def _machines(cls, value: list[str] | None) -> list[str] | None:
        if value is None:
            return None
        for i, m in enumerate(value):
            if not re.match(_MACHINE, m) or len(m) > 64:
                raise ValueError(f"machines.{i}: not a machine id: {m!r}")
        if len(set(value)) != len(value):
            raise ValueError("machines: a machine is listed twice")
        return sorted(value)

    @field_validator("routers")
    @classmethod
    def _routers(cls, value: list[str]) -> list[str]:
        for i, ep in enumerate(value):
            check_endpoint(f"routers.{i}", ep)
        return value

    @model_validator(mode="after")
    def _check(self) -> FleetSpec:
        if (self.machines is None) == (self.select is None):
            raise ValueError("machines: give machines or select (one of them)")
        if "axis" in self.job:
            raise ValueError("job.axis: the fleet sets each job's axis (use machines/select)")
        try:
            self.job_spec("wb-001")
        except SpecError as exc:
            path, why = exc.errors[0]
            raise ValueError(f"job.{path}: {why}") from None
        return self

    def job_spec(self, machine: str, endpoint: str = "embedded") -> JobSpec:
        """The ordinary job of ``machine``'s axis (``endpoint`` of its node or router)."""
        axis = AxisSpec(machine=machine, axis=self.axis, endpoint=endpoint)
        return parse_spec({**self.job, "axis": axis.model_dump()})


def select_machines(pattern: str, machines: list[str]) -> list[str]:
    """The ids among ``machines`` that ``pattern`` (``*`` within an id) matches, sorted."""
    rx = re.compile("^" + ".*".join(re.escape(p) for p in pattern.split("*")) + "$")
    return sorted(m for m in set(machines) if rx.match(m))


def parse_fleet_spec(data: Any, source: str = "") -> FleetSpec:
    if not isinstance(data, dict):
        raise SpecError([("(spec)", f"expected a table/object, got {type(data).__name__}")], source)
    try:
        return FleetSpec.model_validate(data)
    except ValidationError as exc:
        raise SpecError(format_errors(exc), source) from None


def load_fleet_spec(path: str | Path) -> FleetSpec:
    """Read a ``.toml`` or ``.json`` fleet file; SpecError naming the file and the field."""
    p = Path(path)
    try:
        text = p.read_text()
        data = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except OSError as exc:
        raise SpecError([("(file)", exc.strerror or str(exc))], str(path)) from None
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SpecError([("(file)", f"invalid file: {exc}")], str(path)) from None
    return parse_fleet_spec(data, str(path))
