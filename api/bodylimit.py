"""ASGI middleware that enforces request-body limits while the body streams in, before it is spooled anywhere."""
from __future__ import annotations

import json

from api.problems import CODES, PROBLEM_BASE, PROBLEM_MEDIA_TYPE, Problem


class BodyTooLarge(Problem):
    """Raised from ``receive`` mid-stream; the app's Problem handler answers 413 if no response has started."""

    def __init__(self, limit: int) -> None:
        super().__init__("payload_too_large", f"the request body exceeds {limit} bytes", headers={"Connection": "close"})


class BodyLimitMiddleware:
    """``limit_for(path) -> bytes`` gives the cap per route; a Content-Length above it is refused at once."""

    def __init__(self, app, limit_for) -> None:
        self.app, self.limit_for = app, limit_for

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.limit_for(scope["path"])
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            return await self._reject(scope, send, limit)
        seen = 0
        started = rejected = False

        async def limited_receive():
            nonlocal seen, started, rejected
            if rejected:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    # Answer 413 here: FastAPI turns any exception raised while it reads a JSON body into a 400,
                    # so the app's own response to the exception below is dropped by tracking_send.
                    rejected = True
                    if not started:
                        started = True
                        await self._reject(scope, send, limit)
                    raise BodyTooLarge(limit)
            return message

        async def tracking_send(message):
            nonlocal started
            if rejected:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge:
            if not started:
                await self._reject(scope, send, limit)

    @staticmethod
    async def _reject(scope, send, limit: int) -> None:
        status, title = CODES["payload_too_large"]
        body = json.dumps({"type": PROBLEM_BASE + "payload_too_large", "title": title, "status": status,
                           "code": "payload_too_large", "detail": f"the request body exceeds {limit} bytes",
                           "instance": scope["path"]}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", PROBLEM_MEDIA_TYPE.encode()), (b"connection", b"close"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
