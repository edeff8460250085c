"""Request body size, enforced while the body streams in.

A pure ASGI middleware: a declared `Content-Length` over the limit is answered 413 at
once, before any byte is read; otherwise the bytes of every `http.request` message are
counted as the app reads them, so a chunked upload (no Content-Length) is cut off at
the limit too - checking the header alone would let it through, and a check in a
route would come after the framework has already spooled the whole body to disk.
"""

from __future__ import annotations

from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class BodyTooLarge(HTTPException):
    """Raised from `receive`; an HTTPException so FastAPI's body parsing passes it on
    (it turns other exceptions into 400) and the error handler answers it as JSON."""

    def __init__(self, limit: int):
        super().__init__(413, too_large_message(limit))


def too_large_message(limit: int) -> str:
    return (
        f"the request body is larger than the limit of {limit / 2**20:g} MiB (PANO3D_MAX_BODY_BYTES); "
        "send smaller files, e.g. a JPEG panorama or a depth PNG instead of .npy"
    )


class BodySizeLimit:
    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            response = JSONResponse(
                {"code": "too_large", "message": too_large_message(self.max_bytes)},
                status_code=413,
                headers={"Connection": "close"},
            )
            await response(scope, receive, send)
            return
        received = 0

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
            return message

        await self.app(scope, counted, send)
