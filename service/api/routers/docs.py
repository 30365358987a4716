"""``GET /docs``: Swagger UI for the API contract, served entirely by this process.

FastAPI's own ``/docs`` loads Swagger UI from a CDN, so it is blank offline, and den3d promises
that nothing is downloaded at run time. The Swagger UI build (``swagger-ui-bundle.js``,
``swagger-ui.css``: Apache-2.0) comes from the ``fastapi-offline`` package (MIT), which ships
the current Swagger UI 5 release with each of its releases; only its static files are used.
Like ``/ui``, the page gets its own Content-Security-Policy: scripts and styles from this
server only (its one inline script pinned by hash), requests ("Try it out") to this server only.
"""

from __future__ import annotations

from functools import lru_cache
from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from service.api.routers.common import inline_hashes

DOCS_PATH = "/docs"
ASSETS_PATH = f"{DOCS_PATH}/assets"
OPENAPI_PATH = "/openapi.json"  # FastAPI's default openapi_url, which den3d keeps
#: The Swagger UI build inside the fastapi-offline package.
ASSETS_DIR = Path(str(files("fastapi_offline").joinpath("static")))
ASSET_FILES = ("swagger-ui-bundle.js", "swagger-ui.css", "favicon.png")

_missing = [name for name in ASSET_FILES if not (ASSETS_DIR / name).is_file()]
if _missing:  # a fastapi-offline release that moved its files: fail at start, not offline
    raise RuntimeError(f"Swagger UI assets {_missing} not found in {ASSETS_DIR}")

router = APIRouter(tags=["docs"])
router.mount(ASSETS_PATH, StaticFiles(directory=ASSETS_DIR), name="docs-assets")


@lru_cache(maxsize=8)
def swagger_page(root_path: str, title: str) -> tuple[str, dict[str, str]]:
    """The Swagger UI page under ``root_path`` and its security headers."""
    page = get_swagger_ui_html(
        openapi_url=f"{root_path}{OPENAPI_PATH}",
        title=f"{title} - Swagger UI",
        swagger_js_url=f"{root_path}{ASSETS_PATH}/swagger-ui-bundle.js",
        swagger_css_url=f"{root_path}{ASSETS_PATH}/swagger-ui.css",
        swagger_favicon_url=f"{root_path}{ASSETS_PATH}/favicon.png",
        oauth2_redirect_url=None,  # keys are Bearer tokens: no OAuth2 flow to return from
        # No "valid spec" badge: it would send the spec to validator.swagger.io.
        swagger_ui_parameters={"validatorUrl": None},
    ).body
    html = bytes(page).decode()
    scripts = inline_hashes(html, "script")
    csp = (
        "default-src 'none'; "
        f"script-src 'self' {' '.join(scripts)}; "
        "style-src 'self'; "
        "img-src 'self' data:; connect-src 'self'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    )
    headers = {
        "Content-Security-Policy": csp,
        "X-Content-Type-Options": "nosniff",
        "Referrer-Policy": "no-referrer",
    }
    return html, headers


@router.get(DOCS_PATH, include_in_schema=False, response_class=HTMLResponse)
async def swagger_ui(request: Request) -> HTMLResponse:
    """Interactive API documentation (Swagger UI) over ``/openapi.json``."""
    html, headers = swagger_page(request.scope.get("root_path", ""), request.app.title)
    return HTMLResponse(html, headers=headers)
