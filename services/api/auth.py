"""Who may call: the optional bearer token, and without one a same-origin check.

With a token (``SETTLE_API_TOKEN``) every protected route needs ``Authorization: Bearer <token>``
(401 otherwise). Without one, a browser on the operator's PC is the risk: any web page can post a
form to ``http://127.0.0.1:8000/jobs``. So a state-changing request (POST, PUT, PATCH, DELETE)
without a token is refused (403) when it carries an ``Origin`` other than the server's own, or a
``Host`` that is neither loopback nor one of ``allowed_hosts`` (a DNS-rebound name). Tools like
curl send no ``Origin`` and pass.
"""

from __future__ import annotations

import secrets
from typing import Annotated
from urllib.parse import urlsplit

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

_bearer = HTTPBearer(auto_error=False, description="the value of SETTLE_API_TOKEN")


async def require_token(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """Dependency for every protected router; a no-op when no token is configured. ``async``
    (it never blocks): a sync dependency is a thread-pool round trip per request, and each hop
    waits for the GIL behind the job thread."""
    expected: str | None = request.app.state.settings.token
    if expected is None:
        return
    if creds is None or creds.scheme.lower() != "bearer":
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing bearer token (Authorization: Bearer <SETTLE_API_TOKEN>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    # constant-time compare: the token must not leak through response timing
    if not secrets.compare_digest(creds.credentials.encode(), expected.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "invalid bearer token",
            headers={"WWW-Authenticate": 'Bearer error="invalid_token"'},
        )


LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})
_UNSAFE = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def _hostname(netloc: str) -> str:
    return (urlsplit(f"//{netloc}").hostname or "").lower()


async def require_same_origin(request: Request) -> None:
    """Dependency for every protected router; a no-op with a token or for safe methods
    (``async`` for the reason of :func:`require_token`)."""
    settings = request.app.state.settings
    if settings.token is not None or request.method not in _UNSAFE:
        return
    host = request.headers.get("host", "")
    allowed = LOOPBACK_HOSTS | {h.lower() for h in settings.allowed_hosts}
    if _hostname(host) not in allowed:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"Host {host!r} is not this service's (without SETTLE_API_TOKEN only loopback and "
            "--allowed-host names may change state)",
        )
    origin = request.headers.get("origin")
    if origin is not None and urlsplit(origin).netloc.lower() != host.lower():
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"Origin {origin!r} is not this service's: cross-site requests may not change state "
            "without SETTLE_API_TOKEN",
        )
