"""Errors as JSON `{code, message}` with the right status, never a traceback."""

from __future__ import annotations

import logging
from collections.abc import Mapping

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.storage import InsufficientStorage, StorageError

log = logging.getLogger("pano3d.api")


class ErrorBody(BaseModel):
    code: str
    message: str


class ApiError(Exception):
    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers


def not_found(what: str) -> ApiError:
    return ApiError(404, "not_found", what)


def _json(status: int, code: str, message: str, headers: Mapping[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"code": code, "message": message}, status_code=status, headers=headers)


_HTTP_CODES = {
    400: "bad_request",
    404: "not_found",
    405: "method_not_allowed",
    413: "too_large",
    415: "unsupported_media_type",
}


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return _json(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err["loc"] if p != "body") or "request"
            parts.append(f"{where}: {err['msg']}")
        return _json(422, "invalid_request", "; ".join(parts))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return _json(exc.status_code, _HTTP_CODES.get(exc.status_code, "http_error"), message, exc.headers)

    @app.exception_handler(redis.exceptions.MaxConnectionsError)
    async def _busy(_: Request, exc: redis.exceptions.MaxConnectionsError) -> JSONResponse:
        log.warning("Redis pool full: %s", exc)
        return _json(
            503,
            "busy",
            "the server is busy (all its job database connections are in use); retry in a second",
            {"Retry-After": "1"},
        )

    @app.exception_handler(redis.RedisError)
    async def _redis(_: Request, exc: redis.RedisError) -> JSONResponse:
        log.warning("Redis error: %s", exc)
        return _json(
            503, "unavailable", "the job database (Redis) is not reachable; try again shortly", {"Retry-After": "5"}
        )

    @app.exception_handler(InsufficientStorage)
    async def _full(_: Request, exc: InsufficientStorage) -> JSONResponse:
        log.warning("refused for lack of disk space: %s", exc)
        return _json(507, "insufficient_storage", str(exc), {"Retry-After": "60"})

    @app.exception_handler(StorageError)
    async def _storage(_: Request, exc: StorageError) -> JSONResponse:
        log.warning("storage error: %s", exc)
        return _json(503, "unavailable", "the file storage is not reachable; try again shortly", {"Retry-After": "5"})

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _json(500, "internal", f"the server failed unexpectedly ({type(exc).__name__}); its log has the details")
