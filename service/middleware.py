"""The HTTP middleware, pure ASGI (so they also see 404s, and bodies before routing): request context (ids, access
log, request metrics, the last resort for bugs), security headers, CORS, API keys, body limit;
:func:`middleware_stack` puts them in order."""

from __future__ import annotations

import hmac
import logging
import time
import uuid

from starlette.middleware import Middleware
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from kinopt.core.errors import ErrorDetail
from kinopt.service.errors import ServiceErrorCode, error_response
from kinopt.service.handlers import internal_error_response
from kinopt.service.logs import request_id_var
from kinopt.service.metrics import Metrics
from kinopt.service.settings import Settings

access_log = logging.getLogger("kinopt.access")

PUBLIC_PATHS = frozenset({"/healthz", "/readyz", "/openapi.json", "/docs"})
PUBLIC_PREFIXES = ("/docs/static/",)  # Swagger UI's own files (``service.routers.docs``)
# Every answer is JSON or plain text unless a route sets its own policy (the viewer and docs pages): nothing
# may be loaded, run or framed from it.
API_CSP = "default-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
_UNAUTHORIZED = ErrorDetail(
    ServiceErrorCode.UNAUTHORIZED,
    "a valid API key is required (Authorization: Bearer <key> or X-API-Key)",
    "authorization",
)


class RequestContextMiddleware:
    """Request id (``X-Request-ID`` in, or generated; always echoed), access log line, request metrics. An
    exception that no handler took (a bug) is answered here as the generic 500 naming the request id: let
    through, the server would log it again and close the connection, so a keep-alive client's next request
    would fail too."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        given = headers.get(b"x-request-id", b"").decode("latin-1")
        rid = given if 0 < len(given) <= 128 and given.isprintable() else uuid.uuid4().hex
        token = request_id_var.set(rid)
        status = 500
        t0 = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode("latin-1"))]
            await send(message)

        started = False

        async def send_tracked(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send_with_id(message)

        self.metrics.in_progress.inc()
        try:
            await self.app(scope, receive, send_tracked)
        except Exception as exc:
            if started:  # too late for a 500: the answer is cut short (logged with the traceback)
                access_log.error("error after the answer started", exc_info=exc)
            else:
                await internal_error_response(exc)(scope, receive, send_with_id)
        finally:
            self.metrics.in_progress.dec()
            elapsed = time.perf_counter() - t0
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(route, method, str(status)).inc()
            self.metrics.latency.labels(route, method).observe(elapsed)
            access_log.info(
                "%s %s %d %.1f ms",
                method,
                scope.get("path", ""),
                status,
                1000 * elapsed,
                extra={"route": route, "status": status, "duration_ms": round(1000 * elapsed, 2)},
            )
            request_id_var.reset(token)


class SecurityHeadersMiddleware:
    """``X-Content-Type-Options: nosniff`` on every answer, and :data:`API_CSP` on those without their own
    ``Content-Security-Policy``."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {name.lower() for name, _ in headers}
                if b"x-content-type-options" not in names:
                    headers.append((b"x-content-type-options", b"nosniff"))
                if b"content-security-policy" not in names:
                    headers.append((b"content-security-policy", API_CSP.encode()))
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, send_with_headers)


class BodyLimitMiddleware:
    """413 for bodies over ``max_bytes`` (declared by Content-Length or streamed)."""

    def __init__(self, app: ASGIApp, max_bytes: int, asset_bytes: int | None = None) -> None:
        self.app, self.default_bytes = app, max_bytes
        self.asset_bytes = max_bytes if asset_bytes is None else asset_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        # Uploaded assets (POST /v1/assets) have their own, larger limit.
        limit = self.asset_bytes if scope.get("path") == "/v1/assets" else self.default_bytes
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await self._refuse(scope, receive, send, limit)
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await self._refuse(scope, receive, send, limit)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body, replayed = b"".join(chunks), False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send, limit: int) -> None:
        message = f"request bodies are limited to {limit} bytes"
        response = error_response(413, ErrorDetail(ServiceErrorCode.PAYLOAD_TOO_LARGE, message, "body"))
        await response(scope, receive, send)


class ApiKeyMiddleware:
    """When keys are configured: 401 unless ``Authorization: Bearer <key>`` or ``X-API-Key: <key>`` matches one
    (``hmac.compare_digest`` against every key: the time taken does not tell how much of a key was right)."""

    def __init__(self, app: ASGIApp, keys: list[str]) -> None:
        self.app = app
        self.keys = [k.encode() for k in keys]

    def _valid(self, presented: bytes) -> bool:
        ok = False
        for key in self.keys:
            ok |= hmac.compare_digest(presented, key)
        return ok

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = str(scope.get("path", ""))
        public = path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES)
        if scope["type"] != "http" or public or scope.get("method") == "OPTIONS":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        presented = headers.get(b"x-api-key", b"")
        auth = headers.get(b"authorization", b"")
        if not presented and auth[:7].lower() == b"bearer ":
            presented = auth[7:].strip()
        if presented and self._valid(presented):
            await self.app(scope, receive, send)
            return
        response = error_response(401, _UNAUTHORIZED, headers={"WWW-Authenticate": 'Bearer realm="kinopt"'})
        await response(scope, receive, send)


def middleware_stack(settings: Settings, metrics: Metrics) -> list[Middleware]:
    """Outermost first: the request context (ids, logs, metrics) sees everything, then the security headers (on
    every answer, refusals included), then CORS, then the key check (before any body is read, so
    unauthenticated clients learn nothing about limits), then the body limit."""
    stack = [Middleware(RequestContextMiddleware, metrics=metrics), Middleware(SecurityHeadersMiddleware)]
    if settings.cors_origin_list:
        stack.append(
            Middleware(
                CORSMiddleware,
                allow_origins=settings.cors_origin_list,
                allow_methods=["GET", "POST", "DELETE"],
                allow_headers=["*"],
            )
        )
    if settings.api_key_list:
        stack.append(Middleware(ApiKeyMiddleware, keys=settings.api_key_list))
    stack.append(
        Middleware(
            BodyLimitMiddleware, max_bytes=settings.max_body_bytes, asset_bytes=settings.max_asset_bytes
        )
    )
    return stack
