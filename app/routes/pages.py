"""The web pages (static files in web/); they talk to the service only through the JSON API."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, RedirectResponse

router = APIRouter(include_in_schema=False)

# media-src blob: lets the annotator page play episode videos.
_CSP = ("default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; style-src 'self'; "
        "script-src 'self'; connect-src 'self'; form-action *; frame-ancestors {}")
# Pages carry no secrets; the token lives in the URL fragment / sessionStorage and goes out as a header.
PAGE_HEADERS = {
    "Cache-Control": "no-cache",
    # Crowd platforms (an MTurk ExternalQuestion) show the annotator page in a frame.
    "Content-Security-Policy": _CSP.format("*"),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}
# The admin page acts on an admin's token: no other site may frame it (clickjacking).
ADMIN_HEADERS = {**PAGE_HEADERS, "Content-Security-Policy": _CSP.format("'none'"), "X-Frame-Options": "DENY"}


@router.api_route("/", methods=["GET", "HEAD"])
def root():
    return RedirectResponse("/annotate")


@router.api_route("/annotate", methods=["GET", "HEAD"])
def annotate_page(request: Request):
    return FileResponse(request.app.state.settings.web_dir / "annotate.html", headers=PAGE_HEADERS)


@router.api_route("/admin", methods=["GET", "HEAD"])
def admin_page(request: Request):
    return FileResponse(request.app.state.settings.web_dir / "admin.html", headers=ADMIN_HEADERS)


@router.api_route("/try", methods=["GET", "HEAD"])
def try_page(request: Request):
    """Try a command: plan from the demo scene and watch the simulator execute it (app/routes/demo.py). It acts
    on a planner's or the demo admin's token, so, like the admin page, no other site may frame it."""
    return FileResponse(request.app.state.settings.web_dir / "try.html", headers=ADMIN_HEADERS)
