"""The API's ASGI middleware: the body limit (413) and the request metrics (``/metrics``)."""

from __future__ import annotations

import time

from fastapi import HTTPException
from fastapi.responses import JSONResponse
from prometheus_client import Counter, Histogram

MAX_BODY = 256 * 1024  # bytes: a 12-object scene is about 3 kB
TOO_LARGE = f"request body larger than {MAX_BODY} bytes"

REQUESTS = Counter("mentalsim_api_requests_total", "HTTP requests", ["route", "status"])
LATENCY = Histogram("mentalsim_api_request_seconds", "HTTP request latency", ["route"])


class BodyLimit:
    """Refuse bodies over ``MAX_BODY`` with 413, counting bytes even without Content-Length."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > MAX_BODY:
            response = JSONResponse({"detail": TOO_LARGE}, status_code=413)
            return await response(scope, receive, send)
        seen = 0

        async def counted():
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > MAX_BODY:  # an HTTPException: the body parser lets it through
                raise HTTPException(413, TOO_LARGE)
            return message

        await self.app(scope, counted, send)


class Measure:
    """Count each request by route and status and observe its latency (``/metrics``). Plain
    ASGI, not ``BaseHTTPMiddleware``: that one hides a client's disconnect from the routes
    that stop planning on it (``admission.until_disconnect``)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start, status = time.perf_counter(), 500

        async def sent(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, sent)
        finally:
            route = scope.get("route")  # set in this scope by the router
            name = route.path if route is not None else "unmatched"
            REQUESTS.labels(name, str(status)).inc()
            LATENCY.labels(name).observe(time.perf_counter() - start)
