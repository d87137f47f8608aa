"""The browser page at /ui for field staff and operators.

One HTML page (a Jinja2 template) and one plain-JS file: everything the page shows or changes goes
through the public /v1 API from the browser (`fetch` with the key in `X-API-Key`), so the page can
do nothing a key could not do with curl. The page itself needs no key (it holds no data).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

HERE = Path(__file__).resolve().parent
STATIC_DIR = HERE / "static"
templates = Jinja2Templates(directory=HERE / "templates")

router = APIRouter(include_in_schema=False)


def _asset_version() -> str:
    """Changes when a static file changes, so browsers fetch the new script and style sheet."""
    return str(max(int(p.stat().st_mtime) for p in STATIC_DIR.iterdir()))


@router.get("/ui", response_class=HTMLResponse)
def page(request: Request) -> HTMLResponse:
    """The page; its views (identify, trees, a tree, enroll, a job) are picked by the URL fragment."""
    return templates.TemplateResponse(request, "index.html", {"version": _asset_version()})


@router.get("/ui/")
def page_slash() -> RedirectResponse:
    return RedirectResponse("/ui", status_code=308)


def install_ui(app: FastAPI) -> None:
    """Serve the page at /ui and its script and style sheet under /ui/static."""
    app.include_router(router)
    app.mount("/ui/static", StaticFiles(directory=STATIC_DIR), name="ui-static")
