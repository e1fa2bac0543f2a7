"""Request-body limit as ASGI middleware: a body larger than the limit is refused with 413 before it is
buffered. A declared ``Content-Length`` over the limit is refused without reading a byte; a body that
streams past the limit (chunked, or longer than declared) is cut off there."""

from __future__ import annotations

import json
from typing import Any, Awaitable, Callable

Scope = dict[str, Any]
Receive = Callable[[], Awaitable[dict[str, Any]]]
Send = Callable[[dict[str, Any]], Awaitable[None]]


class BodyLimit:
    def __init__(self, app: Callable[[Scope, Receive, Send], Awaitable[None]], max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.max_bytes):
            return await self._refuse(send, f"request body of {declared.decode(errors='replace')[:20]} bytes")
        seen = 0
        refused = False
        started = False

        async def guarded_send(message: dict[str, Any]) -> None:
            nonlocal started
            if refused:
                return  # we answered already: whatever the app says after the cut is dropped
            started = started or message["type"] == "http.response.start"
            await send(message)

        async def limited_receive() -> dict[str, Any]:
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    if not started:
                        await self._refuse(send, f"request body of more than {seen} bytes")
                    refused = True
                    return {"type": "http.disconnect"}  # the app stops reading: nothing more is buffered
            return message

        await self.app(scope, limited_receive, guarded_send)

    async def _refuse(self, send: Send, what: str) -> None:
        body = json.dumps({"error": {"code": "too_large", "reason": f"{what} exceeds the limit of "
                                                                    f"{self.max_bytes} bytes"}}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})
