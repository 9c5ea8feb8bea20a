"""GET / (the demo page) and GET /static/{file} (its module, stylesheet and images).

Everything the page loads is served from ``service/static/`` by the service itself: no build step, no CDN.
Only the files shipped in that folder (or below it), listed once at start-up (:data:`SHIPPED`), are served; any
other name is a JSON 404 like any unknown route.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

from service.encoding import excerpt

__all__ = ["router", "STATIC_DIR", "SHIPPED"]

STATIC_DIR = (Path(__file__).resolve().parent.parent / "static").resolve()
"""The page's files (``service/static``)."""

_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".mjs": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml",
          ".png": "image/png", ".ico": "image/x-icon", ".json": "application/json", ".md": "text/markdown"}
_HEADERS = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}

router = APIRouter(include_in_schema=False, tags=["demo"])


def _shipped(root: Path) -> dict[str, Path]:
    """Every servable file below ``root`` by its relative name (POSIX separators): known types only, no hidden
    file or folder, no link leading out of ``root``."""
    files = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if any(p.startswith(".") for p in rel.parts) or path.suffix.lower() not in _TYPES:
            continue
        try:
            real = path.resolve(strict=True)
            real.relative_to(root)
        except (OSError, ValueError):
            continue
        if real.is_file():
            files[rel.as_posix()] = real
    return files


SHIPPED = _shipped(STATIC_DIR)
"""The files served, listed once at import: a request is looked up here and never touches the file system, so no
name (too long, with NUL bytes, ``..``, a folder) can raise; anything not listed is a 404."""


def _file(rel: str) -> FileResponse:
    path = SHIPPED.get(rel)
    if path is None:
        raise HTTPException(404, f"/static/{excerpt(rel)}: no such file")
    return FileResponse(path, media_type=_TYPES[path.suffix.lower()], headers=_HEADERS)


@router.get("/")
def index() -> FileResponse:
    """The demo page: upload a photo, click points, see and edit the estimated lighting."""
    return _file("index.html")


@router.get("/static/{rel:path}")
def static(rel: str) -> FileResponse:
    return _file(rel)
