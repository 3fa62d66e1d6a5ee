"""422 bodies that name the field: FastAPI's ``{"detail": [{"loc", "msg", "type"}]}`` format,
with a model validator's ``"field: reason"`` message moved into ``loc``.

A pydantic model validator reports at the model's own path (``["body", "frf"]``) with the message
``"Value error, f_max_hz: must be > f_min_hz"``; the client wants ``["body", "frf", "f_max_hz"]``
and ``"must be > f_min_hz"``.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import HTTPException, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from services.api.json_body import NonFinite
from services.jobs.spec import SpecError

_PREFIX = "Value error, "


def refine_error(err: dict[str, Any]) -> dict[str, Any]:
    """One pydantic error with a ``"field: reason"`` message split into ``loc`` and ``msg``; a
    non-finite number (:class:`~services.api.json_body.NonFinite`) said so, its input as
    written."""
    loc = list(err.get("loc", ()))
    msg = str(err.get("msg", ""))
    if isinstance(err.get("input"), NonFinite):
        text = err["input"].text
        return {"loc": loc, "msg": f"must be a finite number, got {text}", "type": "finite_number",
                "input": text}  # fmt: skip
    if msg.startswith(_PREFIX):
        msg = msg[len(_PREFIX) :]
        head, sep, rest = msg.partition(": ")
        if sep and head and " " not in head:
            loc.extend(head.split("/")[0].split("."))
            msg = rest
    out = {"loc": loc, "msg": msg, "type": err.get("type", "value_error")}
    if "input" in err:
        out["input"] = err["input"]
    return out


async def validation_handler(request: Request, exc: RequestValidationError) -> JSONResponse:
    return JSONResponse(
        status_code=422, content={"detail": [_echo(refine_error(e)) for e in exc.errors()]}
    )


def _echo(err: dict[str, Any]) -> dict[str, Any]:
    """``err`` as JSON, its ``input`` kept only when that is strict JSON: a NaN inside an echoed
    object would otherwise turn the 422 into a 500."""
    try:
        out = jsonable_encoder(err)
        json.dumps(out, allow_nan=False)
    except (TypeError, ValueError):
        out = jsonable_encoder({k: v for k, v in err.items() if k != "input"})
    return out


def spec_error_422(exc: SpecError) -> HTTPException:
    """A :class:`SpecError` found after parsing (a service rule) as the same 422 body."""
    detail = [{"loc": ["body", *path.split(".")], "msg": msg, "type": "value_error"}
              for path, msg in exc.errors]  # fmt: skip
    return HTTPException(422, detail)
