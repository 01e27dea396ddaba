"""The FastAPI app factory: settings -> store (schema checked) -> routers from ROUTE_MODULES + web pages."""

from __future__ import annotations

import importlib
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import OperationalError

from .db import Store, check_schema, upgrade
from .queue import QueueError
from .settings import Settings, get_settings

log = logging.getLogger("lorel.app")

# Routers, one module per resource; each defines `router`. Order matters only for the docs.
ROUTE_MODULES = [
    "app.routes.me",
    "app.routes.tasks",
    "app.routes.episodes",
    "app.routes.video",
    "app.routes.crowd",
    "app.routes.admin",
    "app.routes.exports",
    # >>> planner endpoint (POST /api/plan) goes here: add the line "app.routes.plan", <<<
    "app.routes.plan",
    "app.routes.pages",
]


def create_app(settings: Settings | None = None, store: Store | None = None) -> FastAPI:
    settings = settings or get_settings()
    if settings.migrate_on_start:
        upgrade(settings.database_url)
    store = store or Store(settings, pool_size=20, max_overflow=40)
    check_schema(store.engine)  # an old or missing schema stops the service here, with the fix in the message
    app = FastAPI(title="LOReL annotation service", version="1",
                  description="Episodes in, crowd labels out: assignment queue, annotator and admin pages, export "
                              "to dataset snapshots. Pages at /annotate and /admin.",
                  max_body_size=settings.max_body_bytes)  # larger bodies get 413, with or without Content-Length
    app.state.settings = settings
    app.state.store = store
    for name in ROUTE_MODULES:
        app.include_router(importlib.import_module(name).router)
    app.mount("/static", StaticFiles(directory=settings.web_dir), name="static")

    @app.exception_handler(QueueError)
    async def _queue_error(_: Request, exc: QueueError):
        return JSONResponse({"detail": exc.message}, status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError):
        errors = exc.errors()
        first = errors[0] if errors else {}
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        msg = f"{where}: {first.get('msg', 'invalid')}" if where else first.get("msg", "invalid request")
        return JSONResponse({"detail": msg, "errors": _jsonable(errors)}, status_code=422)

    @app.exception_handler(OperationalError)
    async def _busy(_: Request, exc: OperationalError):
        # SQLite lock wait ran out, or the database went away: the client may retry; nothing was written.
        log.warning("database unavailable: %s", exc)
        return JSONResponse({"detail": "the database is busy or unavailable; try again"}, status_code=503,
                            headers={"Retry-After": "1"})

    return app


def _jsonable(errors):
    out = []
    for e in errors:
        e = {k: v for k, v in e.items() if k in ("type", "loc", "msg")}
        e["loc"] = [str(p) for p in e.get("loc", ())]
        out.append(e)
    return out
