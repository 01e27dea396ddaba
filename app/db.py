"""Engine, sessions and schema version: one place that knows how SQLite and PostgreSQL differ.

SQLite serialises writers: write transactions start with ``BEGIN IMMEDIATE`` (the database's write
lock is taken up front, so two queue operations can never interleave), reads stay ``DEFERRED`` and,
in WAL mode, run beside a writer. PostgreSQL uses row locks in app.queue instead.

Durability: SQLite runs WAL with ``synchronous=FULL`` by default, so a commit (an acknowledged label)
is on disk before the client hears of it, power loss included; PostgreSQL does that with its default
``synchronous_commit=on``. docs/service-integrity.md states what is promised and what FULL costs.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import os
import secrets
import threading
import time
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path

from sqlalchemy import create_engine, event, inspect, select
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import TimeoutError as PoolTimeout
from sqlalchemy.ext.asyncio import AsyncSession, create_async_engine
from sqlalchemy.orm import sessionmaker
from sqlalchemy.util import greenlet_spawn

from . import rawsql
from .settings import REPO_ROOT, Settings

MIGRATIONS_DIR = REPO_ROOT / "migrations"


class SchemaError(RuntimeError):
    """The database schema is not the one this code needs."""


SYNCHRONOUS = ("FULL", "EXTRA", "NORMAL")

# Connections a service process keeps, one per request thread (app.main.REQUEST_THREADS), so none is made and
# closed per request once all threads are busy: with 10 kept (and anyio's 40 threads) most requests under load
# opened a PostgreSQL backend (a fork, several ms of CPU) and the CPU per label doubled (benchmarks/load_service.py
# --capacity). On a small machine more threads only queue on the GIL and the database; a request that finds them
# all busy waits in the event loop instead.
POOL_SIZE, POOL_OVERFLOW = 24, 8
# At most this many hot-route transactions at once in a worker (the others wait their turn, first come first served).
# Each statement's wait goes back to the event loop, which then runs a step of every other ready request: with
# hundreds in flight a transaction took that many turns to finish and held its locks and connection as long
# (results/speed/capacity/README.md has the p99 with and without). Six keep two cores and the database busy while
# one waits for a round trip.
HOT_TRANSACTIONS = 6


def make_engine(url: str, *, pool_size: int = POOL_SIZE, max_overflow: int = POOL_OVERFLOW,
                synchronous: str = "FULL", pool_timeout: float = 30.0) -> Engine:
    if synchronous not in SYNCHRONOUS:
        raise ValueError(f"SQLite synchronous must be one of {', '.join(SYNCHRONOUS)}, not {synchronous!r}")
    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 60},
                               pool_size=pool_size, max_overflow=max_overflow, pool_timeout=pool_timeout)

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn, _record):
            dbapi_conn.isolation_level = None  # we issue BEGIN ourselves (below)
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=60000")
            cur.execute(f"PRAGMA synchronous={synchronous}")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn):
            conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("lorel_write")
                                 else "BEGIN")

        return engine
    engine = create_engine(url, pool_size=pool_size, max_overflow=max_overflow, pool_timeout=pool_timeout)
    _ping_when_idle(engine)
    return engine


# A pooled connection idle longer than this is tested before use. SQLAlchemy's pool_pre_ping tests every checkout,
# a round trip per request that was a tenth of PostgreSQL's work per label (benchmarks/load_service.py --profile).
# Under load connections are never idle that long; a connection that died while in use (the server restarted
# under load) raises a disconnect error instead, which answers that request 503 and makes SQLAlchemy drop every
# connection of the pool, so the service recovers without a restart either way.
PING_AFTER_IDLE_S = 2.0


def _ping_when_idle(engine: Engine) -> None:
    from sqlalchemy import exc

    @event.listens_for(engine, "checkin")
    def _checkin(_dbapi_conn, record):
        record.info["lorel_idle_since"] = time.monotonic()

    @event.listens_for(engine, "checkout")
    def _checkout(dbapi_conn, record, _proxy):
        since = record.info.get("lorel_idle_since")
        if since is None or time.monotonic() - since < PING_AFTER_IDLE_S:
            return
        try:
            with dbapi_conn.cursor() as cur:
                cur.execute("SELECT 1")
            dbapi_conn.rollback()
        except Exception as e:  # noqa: BLE001 - any failure: this connection is gone; the pool makes a new one
            raise exc.DisconnectionError(f"pooled connection is dead: {e}") from e


class Store:
    """The database of one service: engine plus a read and a write session factory."""

    def __init__(self, settings: Settings, *, pool_size: int = POOL_SIZE, max_overflow: int = POOL_OVERFLOW,
                 pool_timeout: float = 30.0):
        """``pool_timeout``: how long a request waits for a free connection before it is answered 503 (app.main)."""
        self.settings = settings
        self._pool = dict(pool_size=pool_size, max_overflow=max_overflow, pool_timeout=pool_timeout)
        self.engine = make_engine(settings.database_url, synchronous=settings.sqlite_synchronous, **self._pool)
        self.is_sqlite = self.engine.dialect.name == "sqlite"
        self.read = sessionmaker(self.engine, expire_on_commit=False)
        self.write = sessionmaker(self.engine.execution_options(lorel_write=True), expire_on_commit=False)
        # One-statement reads on PostgreSQL skip BEGIN and ROLLBACK (two round trips). Not on SQLite: its driver
        # would be put back to its own implicit transactions afterwards, which app.db's BEGIN IMMEDIATE rules out.
        self._quick = self.engine if self.is_sqlite else self.engine.execution_options(isolation_level="AUTOCOMMIT")
        # SQLite: this process's hot write transactions (run_write, in request threads) take turns on a lock of
        # their own, so at most one of them at a time waits in SQLite's busy handler for the write lock (which
        # polls with sleeps of up to 100 ms); the others are woken as soon as the one before commits.
        self._hot_writer = threading.Lock()
        # (event loop, AsyncEngine, its AUTOCOMMIT view, HOT_TRANSACTIONS semaphore): PostgreSQL's hot routes
        self._async: tuple | None = None

    @contextmanager
    def writing(self):
        """A write transaction: committed on success, rolled back on any error."""
        with self.write() as s, s.begin():
            yield s

    @contextmanager
    def reading(self):
        with self.read() as s:
            yield s

    def quick_read(self):
        """A connection for one read statement (its result is consistent on its own; no transaction around it)."""
        return self._quick.connect()

    # --- the annotators' hot routes on PostgreSQL: no thread hand-off ----------------------------------------------
    # A sync route runs in a worker thread, and under load those threads and the event loop fight over the GIL:
    # next, frames and submit cost about a quarter more CPU a label that way at saturation than the same code run
    # in the event loop over an async driver (benchmarks/label_cpu.py; results/speed/capacity/README.md): asyncpg
    # where installed, psycopg's otherwise (async_url).
    # The route's body stays the sync code it always was: SQLAlchemy runs it in a greenlet on the loop, and each
    # statement's wait goes back to the loop, so a lock wait or a slow database holds no thread and blocks nobody
    # else. SQLite keeps threads: its driver blocks (a BEGIN IMMEDIATE may wait for the write lock), which must
    # not happen on the loop.

    def _async_engine(self):
        loop = asyncio.get_running_loop()
        if self._async is None or self._async[0] is not loop:
            # One engine per event loop: a pooled async connection belongs to the loop that opened it. A service
            # has one loop; a second one (a test client started again) gets its own pool, the old one is dropped.
            self._drop_async()
            # One kept connection per hot transaction that may run (HOT_TRANSACTIONS), no overflow: an overflow
            # connection is closed when it comes back, so bursts would open and close PostgreSQL backends (a
            # fork, several ms of CPU, each time).
            url = async_url(self.settings.database_url, self.settings.async_driver)
            engine = create_async_engine(url, pool_timeout=self._pool["pool_timeout"], pool_size=HOT_TRANSACTIONS,
                                         max_overflow=0, connect_args=_generic_plans(url))
            _ping_when_idle(engine.sync_engine)
            engine.sync_engine.pool.lorel_counts_with = self.engine  # app.queue.NeedCount: one store, one count
            self._async = (loop, engine, engine.execution_options(isolation_level="AUTOCOMMIT"),
                           asyncio.Semaphore(HOT_TRANSACTIONS))
        return self._async[1:]

    async def run_write(self, fn, *args):
        """``fn(session, *args)`` in a write transaction (as ``writing``), from a coroutine: committed when it
        returns, rolled back when it raises."""
        if self.is_sqlite:
            import anyio.to_thread

            return await anyio.to_thread.run_sync(self._write_sync, fn, args)
        engine, _, running = self._async_engine()
        async with self._turn(running), AsyncSession(engine, expire_on_commit=False) as s, s.begin():
            return await s.run_sync(fn, *args)

    async def run_read(self, fn, *args):
        """``fn(connection, *args)`` on a connection for one read statement (as ``quick_read``), from a coroutine.
        On asyncpg the connection is app.rawsql's: the part of a Connection such reads use, sent to the driver
        directly."""
        if self.is_sqlite:
            import anyio.to_thread

            return await anyio.to_thread.run_sync(self._read_sync, fn, args)
        engine, quick, running = self._async_engine()
        if engine.dialect.driver == "asyncpg":  # the statement straight to the driver (app.rawsql)
            async with self._turn(running):
                return await greenlet_spawn(rawsql.run, engine.sync_engine, fn, args)
        async with self._turn(running), quick.connect() as conn:
            return await conn.run_sync(fn, *args)

    @asynccontextmanager
    async def _turn(self, running):
        """One of the HOT_TRANSACTIONS slots, waited for as long as the pool's timeout: an overload waits here (the
        pool behind holds one connection per slot), and past the timeout it is answered 503 (app.main)."""
        if not running.locked():  # a free slot: taken at once, no timer to set up
            await running.acquire()
        else:
            try:
                async with asyncio.timeout(self._pool["pool_timeout"]):
                    await running.acquire()
            except TimeoutError:
                raise PoolTimeout(f"no free hot transaction slot in {self._pool['pool_timeout']:g} s "
                                  f"({HOT_TRANSACTIONS} all busy)") from None
        try:
            yield
        finally:
            running.release()

    def _write_sync(self, fn, args):
        with self._hot_writer, self.writing() as s:
            return fn(s, *args)

    def _read_sync(self, fn, args):  # SQLite's (PostgreSQL's reads are async)
        with self.quick_read() as conn:
            return fn(rawsql.SQLiteConnection(conn), *args)

    def engines(self) -> list[Engine]:
        """The engines this store sends statements through (the async one's sync face, once a hot route made it):
        for event listeners such as the tests' statement counts."""
        return [self.engine] + ([self._async[1].sync_engine] if self._async is not None else [])

    async def aclose(self):
        """Close the async pool's connections (the service's shutdown: they belong to its event loop)."""
        if self._async is not None:
            engine = self._async[1]
            self._async = None
            await engine.dispose()

    def _drop_async(self):
        """Forget the async engine without its event loop: the pool is dropped, its connections close when
        collected."""
        if self._async is not None:
            self._async[1].sync_engine.dispose(close=False)
            self._async = None

    def dispose(self):
        self.engine.dispose()
        self._drop_async()

    def secret(self, name: str) -> bytes:
        """A per-deployment secret kept in the store, made on first use (the same for every worker and host)."""
        from .models import ServiceSecret

        with self.reading() as s:
            value = s.scalar(select(ServiceSecret.value).where(ServiceSecret.name == name))
        if value is None:
            with self.writing() as s:
                insert_ignore(s, ServiceSecret, [dict(name=name, value=secrets.token_hex(32))])
            with self.reading() as s:  # whoever inserted first decided it
                value = s.scalar(select(ServiceSecret.value).where(ServiceSecret.name == name))
        return bytes.fromhex(value)


def _generic_plans(url: str) -> dict:
    """Connection arguments that make PostgreSQL reuse one plan per prepared statement (plan_cache_mode
    force_generic_plan) on the hot routes' connections. Left to itself (auto) it planned the candidate search
    afresh at every call, 0.3 ms of the database's CPU a label, for a plan no better than the generic one (the
    same index read backwards; results/speed/capacity/README.md). The hot statements' other plans were generic
    already."""
    from sqlalchemy.engine import make_url

    setting = {"plan_cache_mode": "force_generic_plan"}
    if make_url(url).get_driver_name() == "asyncpg":
        return {"server_settings": setting}
    return {"options": " ".join(f"-c {k}={v}" for k, v in setting.items())}


def async_url(url: str, driver: str = "auto") -> str:
    """The URL of the hot routes' async engine (Store.run_write / run_read) for a PostgreSQL ``url``: the same
    database through asyncpg ("auto" where it is installed) or psycopg's async driver. asyncpg parses results in
    C and keeps each connection's prepared statements: at saturation 16-19 % less server CPU a label
    (service plus database) than psycopg's async driver (benchmarks/label_cpu.py). Other URLs are returned as
    they are."""
    from sqlalchemy.engine import make_url

    u = make_url(url)
    if u.get_backend_name() != "postgresql":
        return url
    if driver == "auto":
        import importlib.util

        driver = "asyncpg" if importlib.util.find_spec("asyncpg") is not None else "psycopg"
    if driver not in ("asyncpg", "psycopg"):
        raise ValueError(f"async_driver must be auto, asyncpg or psycopg, got {driver!r}")
    return u.set(drivername=f"postgresql+{driver}").render_as_string(hide_password=False)


def insert_ignore(session, model, rows: list[dict]) -> None:
    """INSERT rows, skipping those whose primary key exists (a concurrent writer's copy is as good as ours)."""
    if not rows:
        return
    if session.get_bind().dialect.name == "sqlite":
        from sqlalchemy.dialects.sqlite import insert
    else:
        from sqlalchemy.dialects.postgresql import insert
    session.execute(insert(model).on_conflict_do_nothing(), rows)  # column defaults (created_at) apply


def keyed_digest(key: bytes, message: str) -> str:
    return hmac.new(key, message.encode(), hashlib.sha256).hexdigest()


# --- schema version (Alembic) -------------------------------------------------------------------------------

def alembic_config(url: str):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    cfg.attributes["lorel_url"] = url
    return cfg


def head_revision() -> str:
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(url: str, revision: str = "head") -> str:
    from alembic import command

    u = make_url(url)
    if u.get_backend_name() == "sqlite" and u.database and u.database != ":memory:":
        Path(u.database).parent.mkdir(parents=True, exist_ok=True)
    command.upgrade(alembic_config(url), revision)
    engine = make_engine(url)
    try:
        return current_revision(engine)
    finally:
        engine.dispose()


def downgrade(url: str, revision: str) -> None:
    from alembic import command

    command.downgrade(alembic_config(url), revision)


def check_schema(engine: Engine) -> None:
    """Refuse to serve a database whose schema is older (or newer) than this code."""
    cur, head = current_revision(engine), head_revision()
    if cur == head:
        return
    where = engine.url.render_as_string(hide_password=True)
    if cur is None:
        tables = [t for t in inspect(engine).get_table_names() if t != "alembic_version"]
        state = "has no lorel schema" if not tables else f"has tables {tables[:4]} but no schema version"
        raise SchemaError(f"database {where} {state}: run `lorel db upgrade` (or `lorel serve`, which upgrades)")
    raise SchemaError(f"database {where} is at schema revision {cur}, this code needs {head}: "
                      f"run `lorel db upgrade`")


def redacted(url: str) -> str:
    return make_url(url).render_as_string(hide_password=True)


def os_user() -> str:
    try:
        return os.getlogin()
    except OSError:
        import getpass

        return getpass.getuser()
