"""Request bodies decoded strictly: a JSON number must be finite.

Python's ``json`` accepts ``NaN``, ``Infinity`` and ``-Infinity`` and turns ``1e400`` into ``inf``;
those reach pydantic as floats and, where a field allows them, the job. Here each becomes a
:class:`NonFinite` marker instead, which no field accepts, so the 422 names the field
(``services.api.errors`` words the message). Used as the routers' ``route_class``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Request, Response
from fastapi.routing import APIRoute

__all__ = ["NonFinite", "FiniteJsonRoute", "loads"]


class NonFinite:
    """A JSON number literal that is not a finite double, as written (``NaN``, ``1e400``)."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text

    def __repr__(self) -> str:
        return self.text


def _float(text: str) -> float | NonFinite:
    x = float(text)
    return x if math.isfinite(x) else NonFinite(text)


def loads(body: bytes) -> Any:
    """``json.loads`` with every non-finite number as a :class:`NonFinite`."""
    return json.loads(body, parse_float=_float, parse_constant=NonFinite)


class _FiniteJsonRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            self._json = loads(await self.body())
        return self._json


class FiniteJsonRoute(APIRoute):
    """An APIRoute whose JSON body is decoded by :func:`loads`."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def strict(request: Request) -> Response:
            return await handler(_FiniteJsonRequest(request.scope, request.receive))

        return strict
