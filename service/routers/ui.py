"""GET /: the web page (HTML, JS and CSS from ``service/static/``, package data; no build step, no CDN).

Also serves the page's files under ``/static/``, the favicon, and the packaged demo pair under
``/demo/`` for the page's "try the demo pair" button. Only files that exist in those folders are
served (a fixed set of names, so neither a path trick nor an unknown name reaches the disk).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from service.errors import ServiceError

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
DEMO_DIR = Path(__file__).resolve().parent.parent / "demo"
DEMO_FILES = ("left.png", "right.png", "calib.txt")
_NO_CACHE = {"Cache-Control": "no-cache"}  # revalidate: a new version of the page shows at once

router = APIRouter(include_in_schema=False)


def _static_names() -> set[str]:
    return {p.name for p in STATIC_DIR.iterdir() if p.is_file()}


@router.get("/")
async def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html; charset=utf-8", headers=_NO_CACHE)


@router.get("/favicon.ico")
async def favicon() -> FileResponse:
    return FileResponse(STATIC_DIR / "favicon.svg", media_type="image/svg+xml",
                        headers={"Cache-Control": "public, max-age=86400"})


@router.get("/static/{name}")
async def static_file(name: str) -> FileResponse:
    if name not in _static_names():
        raise ServiceError(404, "not_found", f"no such file: /static/{name}")
    return FileResponse(STATIC_DIR / name, headers=_NO_CACHE)


@router.get("/demo/{name}")
async def demo_file(name: str) -> FileResponse:
    if name not in DEMO_FILES:
        raise ServiceError(404, "not_found", f"no such demo file: {name} (there are {', '.join(DEMO_FILES)})")
    return FileResponse(DEMO_DIR / name, headers=_NO_CACHE)
