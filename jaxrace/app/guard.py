"""The app's guard against other web pages: state-changing requests need the ``X-Jaxrace: 1``
header, and every answer carries a strict Content-Security-Policy."""
from __future__ import annotations

from starlette.responses import JSONResponse

CSRF_HEADER = "x-jaxrace"


class GuardMiddleware:
    """Refuses state-changing requests without the ``X-Jaxrace`` header (403): a cross-site
    form or image cannot set it, so only the app's own page (and tools that mean it) can
    upload, start or stop anything. Adds a strict Content-Security-Policy to every answer."""

    CSP = ("default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; "
           "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'")

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        if scope["method"] not in ("GET", "HEAD") and headers.get(CSRF_HEADER) != "1":
            response = JSONResponse({"error": "missing the X-Jaxrace: 1 header (requests that "
                                              "change anything come from the app's page)"},
                                    status_code=403)
            return await response(scope, receive, send)

        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                message["headers"] = list(message["headers"]) + [
                    (b"content-security-policy", self.CSP.encode()),
                    (b"x-content-type-options", b"nosniff"),
                    (b"referrer-policy", b"no-referrer")]
            await send(message)

        return await self.app(scope, receive, send_with_headers)
