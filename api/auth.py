"""Who is calling: the `Authorization: Bearer <key>` of every /v1 request.

With a keys file, a request without a valid key is 401; the caller is the key's id,
which owns the jobs it submits (any other key gets 404 for them). Without one (the
localhost default) every caller is `anonymous`. The per-key rate limit is counted here.
"""

from __future__ import annotations

from dataclasses import dataclass

from fastapi import Request

from api.errors import ApiError
from api.services import app_services
from service.schemas import ANONYMOUS

_CHALLENGE = 'Bearer realm="pano3d"'


@dataclass(frozen=True)
class Caller:
    owner: str  # the key's id, or "anonymous" without keys
    name: str  # the key's name (for logs)


def _unauthorized(message: str, error: str | None = None) -> ApiError:
    challenge = _CHALLENGE + (f', error="{error}"' if error else "")
    return ApiError(401, "unauthorized", message, {"WWW-Authenticate": challenge})


async def caller(request: Request) -> Caller:
    """FastAPI dependency of every /v1 route (`api.deps.CallerDep`)."""
    svc = app_services(request)
    if not svc.keys.enabled:
        who = Caller(ANONYMOUS, ANONYMOUS)
    else:
        scheme, _, token = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise _unauthorized(
                "this service needs an API key: send the header 'Authorization: Bearer <key>' "
                "(an operator creates keys with `pano3d keys create`)"
            )
        record = svc.keys.verify(token.strip())
        if record is None:
            raise _unauthorized(
                "the API key is not valid (mistyped, or revoked); check it or ask for a new one", "invalid_token"
            )
        who = Caller(record.id, record.name)
    await svc.limiter.check(who.owner)
    return who
