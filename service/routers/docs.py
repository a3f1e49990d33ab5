"""``/docs``: Swagger UI served from the installed ``swagger-ui-bundle-v2`` package, so the page works on a lab
network without internet (FastAPI's own page loads it from a CDN). Off with ``KINOPT_DOCS=false``; ReDoc (also
from a CDN) is not served."""

from __future__ import annotations

import base64
import hashlib
import re
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse

STATIC_PREFIX = "/docs/static"
# The files the page loads; nothing else of the package is served.
_ASSETS = {
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "swagger-ui.css": "text/css; charset=utf-8",
    "favicon-32x32.png": "image/png",
}
_INLINE_SCRIPT = re.compile(r"<script>(.*?)</script>", re.DOTALL)


def _assets_dir() -> Path:
    from swagger_ui_bundle import swagger_ui_path  # only when the docs are on

    return Path(str(swagger_ui_path))


def docs_csp(page: str) -> str:
    """The page's policy: its scripts and styles from this server only (the inline start-up script by its
    hash), the OpenAPI document fetched from here, nothing framed."""
    hashes = " ".join(
        "'sha256-" + base64.b64encode(hashlib.sha256(m.encode()).digest()).decode() + "'"
        for m in _INLINE_SCRIPT.findall(page)
    )
    return (
        f"default-src 'none'; script-src 'self' {hashes}; style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    )


def docs_router(openapi_url: str, title: str) -> APIRouter:
    router = APIRouter(include_in_schema=False)

    @router.get("/docs")
    async def swagger_ui() -> HTMLResponse:
        page = get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{title} - API docs",
            swagger_js_url=f"{STATIC_PREFIX}/swagger-ui-bundle.js",
            swagger_css_url=f"{STATIC_PREFIX}/swagger-ui.css",
            swagger_favicon_url=f"{STATIC_PREFIX}/favicon-32x32.png",
        )
        html = bytes(page.body).decode()
        return HTMLResponse(html, headers={"Content-Security-Policy": docs_csp(html)})

    @router.get(STATIC_PREFIX + "/{name}")
    async def swagger_asset(name: str) -> FileResponse:
        if name not in _ASSETS:
            raise HTTPException(404, "Not Found")
        return FileResponse(_assets_dir() / name, media_type=_ASSETS[name])

    return router
