"""GET /docs (Swagger UI) and /redoc (ReDoc) that work offline: no CDN, no external URL in either page.

FastAPI's own pages load their scripts from a CDN, so on a machine without internet they stay blank.
These pages load the same scripts from the ``fastapi-offline`` package (its ``static/`` folder, a
dependency of the ``serve`` extra), served here under ``/docs-assets/``; the favicon is the app's.
The ReDoc bundle fetches one image from the internet at run time (the logo of its "API docs by
Redocly" link); that URL is rewritten to a local icon as the bundle is served.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse, Response

from service.errors import ServiceError

ASSETS_DIR = Path(str(files("fastapi_offline") / "static"))
_ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js")
_OAUTH2_REDIRECT = "/docs/oauth2-redirect"
_REDOC_REMOTE_LOGO = b"https://cdn.redoc.ly/redoc/logo-mini.svg"
_CACHE = {"Cache-Control": "public, max-age=86400"}

router = APIRouter(include_in_schema=False)


def _root(request: Request) -> str:
    return str(request.scope.get("root_path", "")).rstrip("/")


@router.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    root = _root(request)
    return get_swagger_ui_html(
        openapi_url=f"{root}{request.app.openapi_url}", title=f"{request.app.title} - API",
        swagger_js_url=f"{root}/docs-assets/swagger-ui-bundle.js",
        swagger_css_url=f"{root}/docs-assets/swagger-ui.css",
        swagger_favicon_url=f"{root}/favicon.ico", oauth2_redirect_url=f"{root}{_OAUTH2_REDIRECT}",
        # Swagger UI would otherwise send the schema to an online validator for its badge
        swagger_ui_parameters={"validatorUrl": None})


@router.get(_OAUTH2_REDIRECT)
async def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/redoc")
async def redoc(request: Request) -> HTMLResponse:
    root = _root(request)
    return get_redoc_html(openapi_url=f"{root}{request.app.openapi_url}", title=f"{request.app.title} - ReDoc",
                          redoc_js_url=f"{root}/docs-assets/redoc.standalone.js",
                          redoc_favicon_url=f"{root}/favicon.ico", with_google_fonts=False)


@router.get("/docs-assets/{name}")
async def asset(name: str, request: Request) -> Response:
    if name not in _ASSETS:
        raise ServiceError(404, "not_found", f"no such asset: {name}")
    if name == "redoc.standalone.js":
        bundle = (ASSETS_DIR / name).read_bytes()
        local_logo = f"{_root(request)}/static/redoc-logo.svg".encode()
        return Response(bundle.replace(_REDOC_REMOTE_LOGO, local_logo), media_type="text/javascript",
                        headers=_CACHE)
    return FileResponse(ASSETS_DIR / name, headers=_CACHE)
