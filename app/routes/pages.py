"""The two web pages (static files in web/); they talk to the service only through the JSON API."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, RedirectResponse

router = APIRouter(include_in_schema=False)

# Pages carry no secrets; the token lives in the URL fragment / sessionStorage and goes out as a header.
PAGE_HEADERS = {
    "Cache-Control": "no-cache",
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; "
                               "style-src 'self'; script-src 'self'; connect-src 'self'; form-action *; "
                               "frame-ancestors *",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


@router.get("/")
def root():
    return RedirectResponse("/annotate")


@router.get("/annotate")
def annotate_page(request: Request):
    return FileResponse(request.app.state.settings.web_dir / "annotate.html", headers=PAGE_HEADERS)


@router.get("/admin")
def admin_page(request: Request):
    return FileResponse(request.app.state.settings.web_dir / "admin.html", headers=PAGE_HEADERS)
