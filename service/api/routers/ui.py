"""``GET /ui``: the teacher's and operator's page, one self-contained HTML page over the JSON API.

Teach from three uploaded views, review recent recognitions (with their views) and correct
them, rename / merge / delete categories and forget examples, compare a candidate version with
the active one per category and promote or discard it, roll back.

The page itself is public (it holds no data); its data calls send the key typed into it
(kept in the tab's sessionStorage) as a Bearer token, so the usual roles apply. Its inline
script and style are pinned by hash in a Content-Security-Policy: no other script can run on a
page that handles API keys, and it can talk only to this server. The views' PNGs need the key
too, so the page fetches them and shows them as ``blob:`` object URLs (``img-src``).
"""

from __future__ import annotations

from functools import lru_cache
from importlib.resources import files

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

from service.api.routers.common import inline_hashes

router = APIRouter(tags=["ui"])


@lru_cache(maxsize=1)
def dashboard() -> tuple[str, dict[str, str]]:
    """The page and its security headers (the CSP names the hashes of its inline blocks)."""
    html = files("service.api").joinpath("static/dashboard.html").read_text(encoding="utf-8")
    scripts = inline_hashes(html, "script")
    styles = inline_hashes(html, "style")
    csp = (
        "default-src 'none'; "
        f"script-src {' '.join(scripts)}; style-src {' '.join(styles)}; "
        "connect-src 'self'; img-src 'self' data: blob:; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    )
    headers = {
        "Content-Security-Policy": csp,
        "X-Content-Type-Options": "nosniff",
        "Referrer-Policy": "no-referrer",
        "Cache-Control": "no-store",
    }
    return html, headers


@router.get("/ui", include_in_schema=False, response_class=HTMLResponse)
async def ops_dashboard() -> HTMLResponse:
    """Teach, recent recognitions and corrections, candidates, versions, categories, changes."""
    html, headers = dashboard()
    return HTMLResponse(html, headers=headers)
