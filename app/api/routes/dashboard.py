"""The study dashboard: a static page (app/static) that calls the admin API from the browser.

The page keeps the admin key in the tab's sessionStorage and sends it only as a bearer header to
this origin. Its Content-Security-Policy allows scripts, styles and requests from this origin
only, so the page works offline and cannot load from or send to anywhere else.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from app.services.errors import NotFound

router = APIRouter(tags=["dashboard"], include_in_schema=False)

STATIC = Path(__file__).resolve().parents[2] / "static"

CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
    "form-action 'none'; frame-ancestors 'none'; base-uri 'none'"
)
_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}
_ASSETS = {"dashboard.js": "text/javascript; charset=utf-8", "dashboard.css": "text/css; charset=utf-8"}


@router.get("/dashboard")
async def dashboard() -> FileResponse:
    return FileResponse(STATIC / "dashboard.html", media_type="text/html; charset=utf-8", headers=_HEADERS)


@router.get("/dashboard/{name}")
async def asset(name: str) -> FileResponse:
    media = _ASSETS.get(name)
    if media is None:
        raise NotFound(f"no dashboard file {name!r}", code="route_not_found")
    return FileResponse(STATIC / name, media_type=media, headers=_HEADERS)
