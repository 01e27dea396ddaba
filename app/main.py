"""The FastAPI app factory: settings -> store (schema checked) -> routers from ROUTE_MODULES + web pages."""

from __future__ import annotations

import importlib
import logging
import os
import signal
import threading
import time
from contextlib import asynccontextmanager
from urllib.parse import parse_qsl, urlencode

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import DBAPIError, OperationalError, TimeoutError as SQLAlchemyTimeoutError

from .db import POOL_SIZE, Store, check_schema, upgrade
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
    "app.routes.demo",
    "app.routes.pages",
]


# Query parameters the access log may show as they are; every other value (study keys, worker and assignment
# ids that crowd platforms append, free-text searches) is written as "-".
LOGGED_PARAMS = frozenset({"dataset_id", "annotator_id", "limit", "offset", "flag", "nothing", "excluded", "source",
                           "revoke_old"})


def redact_query(path: str) -> str:
    base, sep, query = path.partition("?")
    if not sep:
        return path
    pairs = parse_qsl(query, keep_blank_values=True)
    return base + "?" + urlencode([(k, v if k in LOGGED_PARAMS else "-") for k, v in pairs], safe="-")


class RedactAccessLog(logging.Filter):
    """uvicorn's access line is ('%s - "%s %s HTTP/%s" %d', client, method, path?query, version, status)."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if isinstance(args, tuple) and len(args) >= 3 and isinstance(args[2], str) and "?" in args[2]:
            record.args = (*args[:2], redact_query(args[2]), *args[3:])
        return True


def _redact_access_log() -> None:
    log_ = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, RedactAccessLog) for f in log_.filters):
        log_.addFilter(RedactAccessLog())


# Request threads (sync routes) of one worker process: as many as the store's pool holds connections (app.db).
REQUEST_THREADS = POOL_SIZE


@asynccontextmanager
async def _lifespan(app_):
    import anyio.to_thread

    anyio.to_thread.current_default_thread_limiter().total_tokens = REQUEST_THREADS
    try:
        yield
    finally:
        await app_.state.store.aclose()  # the hot routes' async connections belong to this event loop


def create_app(settings: Settings | None = None, store: Store | None = None) -> FastAPI:
    settings = settings or get_settings()
    _redact_access_log()
    if settings.migrate_on_start:
        upgrade(settings.database_url)
    store = store or Store(settings)
    check_schema(store.engine)  # an old or missing schema stops the service here, with the fix in the message
    app = FastAPI(title="LOReL annotation service", version="1",
                  description="Episodes in, crowd labels out: assignment queue, annotator and admin pages, export "
                              "to dataset snapshots. Pages at /annotate and /admin.",
                  max_body_size=settings.max_body_bytes,  # larger bodies get 413, with or without Content-Length
                  lifespan=_lifespan)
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

    @app.exception_handler(DBAPIError)
    async def _lost(_: Request, exc: DBAPIError):
        # The connection died in use (asyncpg reports it as an InterfaceError, not an OperationalError): the
        # transaction was rolled back with it, so the client may retry. Any other database error is a bug: a 500.
        if not exc.connection_invalidated:
            raise exc
        log.warning("database connection lost: %s", exc)
        return JSONResponse({"detail": "the database is busy or unavailable; try again"}, status_code=503,
                            headers={"Retry-After": "1"})

    @app.exception_handler(SQLAlchemyTimeoutError)
    async def _no_connection(_: Request, exc: SQLAlchemyTimeoutError):
        # Every pooled connection (or, on the hot routes, every one of their transaction slots: app.db) stayed in
        # use for the pool's timeout: an answer the client can retry, not a 500; nothing was written.
        log.warning("no free database connection: %s", exc)
        return JSONResponse({"detail": "the service is busy (no free database connection); try again"},
                            status_code=503, headers={"Retry-After": "1"})

    return app


# --- `lorel serve --workers N`: workers end with their parent -----------------------------------------------

SUPERVISOR_ENV = "LOREL_SUPERVISOR_PID"


def watch_parent(parent: int, *, every_s: float = 0.5, grace_s: float = 10.0) -> threading.Thread:
    """End this process when `parent` is gone (a kill -9 of `lorel serve` must not leave workers serving).

    uvicorn's supervisor stops its workers when it is stopped, but a killed supervisor cannot; the workers
    would keep the port. A worker sees its parent go when it is re-parented (getppid changes); it then
    shuts down as on SIGTERM, and is killed outright if that takes longer than grace_s.
    """
    def run():
        while os.getppid() == parent:
            time.sleep(every_s)
        log.warning("the lorel serve process %d is gone; this worker stops", parent)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace_s)
        os._exit(1)

    t = threading.Thread(target=run, name="lorel-parent-watch", daemon=True)
    t.start()
    return t


def create_worker_app() -> FastAPI:
    """The app of one `serve --workers N` worker process (uvicorn's factory)."""
    parent = os.environ.get(SUPERVISOR_ENV)
    if parent:
        watch_parent(int(parent))
    return create_app()


def _jsonable(errors):
    out = []
    for e in errors:
        e = {k: v for k, v in e.items() if k in ("type", "loc", "msg")}
        e["loc"] = [str(p) for p in e.get("loc", ())]
        out.append(e)
    return out
