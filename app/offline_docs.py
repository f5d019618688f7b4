"""Offline API documentation: ``/docs`` (Swagger UI) and ``/redoc`` (ReDoc) use the assets packaged in
fastapi-offline (see ``app.api.create_app``), and their pages carry a Content-Security-Policy that confines every
fetch to the studio itself. ReDoc's bundle still references its logo on a CDN; with the policy the browser never
sends that request, so the docs pages make no request beyond the studio's own address, online or not."""
from __future__ import annotations

from typing import Any, Awaitable, Callable

from fastapi import FastAPI, Request, Response

DOCS_PATHS = ("/docs", "/redoc")
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data:; font-src 'self' data:; worker-src 'self' blob:; connect-src 'self'")


def confine_docs_pages(app: FastAPI) -> None:
    """Add :data:`DOCS_CSP` to the responses of the docs pages (nothing else changes)."""

    @app.middleware("http")
    async def _docs_policy(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Any:
        response = await call_next(request)
        if request.url.path in DOCS_PATHS:
            response.headers["Content-Security-Policy"] = DOCS_CSP
        return response
