"""GET / (the demo page) and GET /static/{file} (its module, stylesheet and images).

Everything the page loads is served from ``service/static/`` by the service itself: no build step, no CDN.
Only files directly inside that folder (or below it) are served; anything else is a JSON 404 like any unknown route.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

__all__ = ["router", "STATIC_DIR"]

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
"""The page's files (``service/static``)."""

_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".mjs": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml",
          ".png": "image/png", ".ico": "image/x-icon", ".json": "application/json", ".md": "text/markdown"}
_HEADERS = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}

router = APIRouter(include_in_schema=False, tags=["demo"])


def _file(rel: str) -> FileResponse:
    root = STATIC_DIR
    try:
        path = (root / rel).resolve()
        path.relative_to(root)
    except (ValueError, OSError):
        raise HTTPException(404, f"/static/{rel}: no such file") from None
    media = _TYPES.get(path.suffix.lower())
    if media is None or not path.is_file() or any(p.startswith(".") for p in path.relative_to(root).parts):
        raise HTTPException(404, f"/static/{rel}: no such file")
    return FileResponse(path, media_type=media, headers=_HEADERS)


@router.get("/")
def index() -> FileResponse:
    """The demo page: upload a photo, click points, see and edit the estimated lighting."""
    return _file("index.html")


@router.get("/static/{rel:path}")
def static(rel: str) -> FileResponse:
    return _file(rel)
