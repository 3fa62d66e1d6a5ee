"""The controller families a job can tune, keyed by the job spec's ``controller.family``.

Adding a family is one module (a :class:`~optimizer.tuning.method.FamilyTuning` with its spec
model) plus one :func:`register` line, here for the built-in ones."""

from __future__ import annotations

from typing import Any

from optimizer.tuning.fbff import FbffTuning
from optimizer.tuning.gfbi import GfbiTuning
from optimizer.tuning.higs import HigsTuning
from optimizer.tuning.method import ControllerSpecBase, FamilyTuning
from optimizer.tuning.pid import PidTuning

__all__ = ["register", "families", "tuning_class", "parse_controller", "tuning_for"]

DEFAULT_FAMILY = "pid"

_FAMILIES: dict[str, type[FamilyTuning]] = {}


def register(tuning: type[FamilyTuning]) -> type[FamilyTuning]:
    """Make ``tuning.family`` a valid ``controller.family`` (usable as a class decorator)."""
    _FAMILIES[tuning.family] = tuning
    return tuning


def families() -> tuple[str, ...]:
    """The registered family names, in registration order."""
    return tuple(_FAMILIES)


def tuning_class(family: str) -> type[FamilyTuning]:
    """The plan of ``family``; ``ValueError`` ``"family: ..."`` naming the known ones."""
    try:
        return _FAMILIES[family]
    except (KeyError, TypeError):
        known = ", ".join(map(repr, _FAMILIES))
        raise ValueError(f"family: unknown family {family!r}; known: {known}") from None


def parse_controller(data: Any) -> ControllerSpecBase:
    """A ``[controller]`` section (mapping or model) as its family's spec model
    (``family`` defaults to ``"pid"``); pydantic's ``ValidationError`` on bad fields."""
    if isinstance(data, ControllerSpecBase):
        return data
    if not isinstance(data, dict):
        raise ValueError(f"expected a table/object, got {type(data).__name__}")
    model = tuning_class(data.get("family", DEFAULT_FAMILY)).spec_model
    return model.model_validate(data)


def tuning_for(spec: ControllerSpecBase) -> FamilyTuning:
    """The plan that tunes a job with this ``[controller]`` section."""
    return tuning_class(spec.family)(spec)


register(PidTuning)
register(HigsTuning)
register(GfbiTuning)
register(FbffTuning)
