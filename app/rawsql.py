"""The annotators' hot statements sent to the database driver directly, as SQLAlchemy compiled them.

Sent through SQLAlchemy, a trivial statement cost about 390 us of the service's CPU on PostgreSQL's async engine
(connection, execution context, result objects, the greenlet hand-over of its async adaptation) against about
125 us sent to the asyncpg connection of a pooled connection (benchmarks/raw_statement.py); on SQLite the same
layers were about a fifth of the service's CPU a label (benchmarks/load_service.py --profile). The hot routes'
code stays what it was: it calls ``execute(statement, params)`` with SQLAlchemy statements (module constants) and
reads ``one``, ``first``, ``scalar``, ``scalar_one`` or ``all`` of the result. This module gives it a connection
with that much of SQLAlchemy's Connection:

- ``RawConnection`` (PostgreSQL on asyncpg, app.db.Store.run_read): the hot routes' one-statement reads (next and
  submit in one call, migrations 0007 and 0008; the frame sheet's sign-in and visibility check) on a connection
  checked out of the hot routes' pool (its idle ping and HOT_TRANSACTIONS slots as before), in SQLAlchemy's
  greenlet; autocommit (asyncpg opens no transaction).
- ``SQLiteConnection`` (SQLite): the statements of a Session's transaction (``direct(session)``) or of a quick
  read, sent to its sqlite3 connection inside the transaction app.db began.

A statement is compiled once by SQLAlchemy's own dialect, so the SQL text, the order of its parameters and their
bind and result processing (UTC datetimes, JSON, booleans; IN lists expanded at execution) are SQLAlchemy's; only
the execution is not (tests/service/test_rawsql.py compares the rows column by column). Event listeners on the
engine's ``before_cursor_execute`` still see every statement (the tests' statement counts).

Failures on asyncpg: a connection that breaks in use (the server restarted, the network went away, the request was
cancelled mid-statement) is invalidated, never returned to the pool, and the route is answered as for a lost
connection (app.main: 503 with Retry-After); a database error on a live connection propagates as asyncpg's own (a
bug: 500), as SQLAlchemy's would. On SQLite a driver error is raised as SQLAlchemy's (a lock wait that ran out is
its OperationalError: 503).
"""

from __future__ import annotations

import collections
import sqlite3
import threading

from sqlalchemy.exc import DBAPIError

try:  # SQLAlchemy 2.1; 2.0 calls it await_only
    from sqlalchemy.util import await_ as _await
except ImportError:  # pragma: no cover
    from sqlalchemy.util import await_only as _await


class Compiled:
    """One statement as SQLAlchemy's dialect would send it: SQL text, the bind names in their order with their
    bind processors, and its columns' result processors."""

    def __init__(self, statement, dialect):
        c = statement.compile(dialect=dialect)
        self.sql, self.compiled, self.dialect = c.string, c, dialect
        self.names = tuple(c.positiontup or ())
        self.bind = {k: p for k, p in (c._bind_processors or {}).items() if p is not None}
        # IN lists expanded at execution: the SQL text depends on the lengths given (SQLAlchemy's ExpandedState)
        self.expanding = bool(c.literal_execute_params or c.post_compile_params)
        # result processors by position, keyed by the result's column names (SQLite) or by the SQL text sent
        # (asyncpg, whose processors depend on the column types the server gives that text)
        self._procs: dict = {}
        self._rows: dict = {}  # column names -> row class

    def sql_and_values(self, params: dict) -> tuple[str, list]:
        if self.expanding:
            st = self.compiled.construct_expanded_state(params)
            procs = st.processors
            return st.statement, [procs[n](st.parameters[n]) if procs.get(n) is not None else st.parameters[n]
                                  for n in st.positiontup]
        given = self.compiled.construct_params(params)
        return self.sql, [self.bind[n](given[n]) if n in self.bind else given[n] for n in self.names]

    def processors(self, names: tuple, coltypes=None) -> list:
        """The result processors by position for a result with these column names (and, where the dialect's
        processors depend on them, the driver's column types), made once."""
        procs = self._procs.get(names)
        if procs is None:
            columns = self.compiled._result_columns
            if len(columns) == len(names):
                types = [col.type for col in columns]
            else:  # a textual SELECT * that declares some of its columns' types
                named = {col.keyname: col.type for col in columns}
                types = [named.get(n) for n in names]
            coltypes = coltypes or [None] * len(names)
            procs = self._procs[names] = [None if t is None else t._cached_result_processor(self.dialect, ct)
                                          for t, ct in zip(types, coltypes)]
        return procs

    def row(self, names: tuple, values, procs: list):
        cls = self._rows.get(names)
        if cls is None:
            cls = self._rows[names] = collections.namedtuple("Row", names, rename=True)
        return cls(*(v if p is None or v is None else p(v) for p, v in zip(procs, values)))


_COMPILED: dict = {}  # (statement, dialect class) -> Compiled
_LOCK = threading.Lock()
# The hot statements are module constants (a few dozen); a caller that builds statements afresh at every call
# would otherwise grow the cache without end: past this many it starts over.
MAX_COMPILED = 512


def _compiled(statement, dialect) -> Compiled:
    key = (statement, type(dialect))
    comp = _COMPILED.get(key)
    if comp is None:
        comp = Compiled(statement, dialect)
        with _LOCK:
            if len(_COMPILED) >= MAX_COMPILED:
                _COMPILED.clear()
            _COMPILED[key] = comp
    return comp


class Result:
    """The rows of one statement, read as SQLAlchemy's Result is by the hot routes."""

    def __init__(self, rows: list):
        self._rows = rows

    def one(self):
        if len(self._rows) != 1:
            raise LookupError(f"expected one row, got {len(self._rows)}")
        return self._rows[0]

    def first(self):
        return self._rows[0] if self._rows else None

    def scalar(self):
        return self._rows[0][0] if self._rows else None

    def scalar_one(self):
        return self.one()[0]

    def all(self) -> list:
        return list(self._rows)


def _notify(engine, conn, sql: str, values: list) -> None:
    listeners = engine.dispatch.before_cursor_execute
    if listeners:
        listeners(conn, None, sql, values, None, False)


# --- PostgreSQL over asyncpg ------------------------------------------------------------------------------------

class RawConnection:
    """A pooled asyncpg connection offered as the part of SQLAlchemy's Connection that one-statement reads use
    (autocommit: asyncpg opens no transaction). Used inside a greenlet (``run``)."""

    def __init__(self, pooled, engine):
        self.engine = engine  # the async engine's sync face (app.queue._store_key)
        self.dialect = engine.dialect
        self.driver = pooled.driver_connection
        self.broken = False

    def execute(self, statement, params: dict | None = None) -> Result:
        comp = _compiled(statement, self.dialect)
        sql, values = comp.sql_and_values(params or {})
        _notify(self.engine, self, sql, values)
        try:
            procs = comp._procs.get(sql)
            if procs is None:  # the column types the server gives the statement (asked once: the statement's)
                attrs = _await(self.driver.prepare(sql)).get_attributes()
                procs = comp._procs[sql] = comp.processors(tuple(a.name for a in attrs), [a.type.oid for a in attrs])
            records = _await(self.driver.fetch(sql, *values))
        except BaseException as exc:
            if _breaks(exc, self.driver):
                self.broken = True
                if isinstance(exc, Exception):  # not a cancellation: that goes on as it is
                    raise ConnectionBroken(sql, values, exc) from exc
            raise
        return Result([comp.row(tuple(r.keys()), r, procs) for r in records])


def run(engine, fn, args):
    """``fn(RawConnection, *args)`` on a connection checked out of ``engine``'s pool (the sync face of an async
    engine on asyncpg), inside a greenlet (sqlalchemy.util.greenlet_spawn): the connection goes back to the pool
    afterwards, or is invalidated if it broke in use."""
    pooled = engine.raw_connection()
    conn = RawConnection(pooled, engine)
    try:
        return fn(conn, *args)
    finally:
        if conn.broken:
            pooled.invalidate()
        pooled.close()


class ConnectionBroken(DBAPIError):
    """The connection failed in use: app.main answers it as a lost connection (503, Retry-After)."""

    def __init__(self, sql, values, orig):
        super().__init__(sql, values, orig, connection_invalidated=True)


def _breaks(exc: BaseException, driver) -> bool:
    """Whether ``exc``, raised by a statement on asyncpg connection ``driver``, leaves the connection unusable: it
    broke (asyncpg's connection errors, OS errors), it is closed, or the statement was interrupted (cancelled: its
    reply may still be on the wire)."""
    import asyncpg

    if not isinstance(exc, Exception):  # cancelled, interrupted
        return True
    if isinstance(exc, (asyncpg.exceptions.InterfaceError, asyncpg.exceptions.PostgresConnectionError,
                        ConnectionError, OSError, TimeoutError)):
        return True
    return driver.is_closed()


# --- SQLite ------------------------------------------------------------------------------------------------------

class SQLiteConnection:
    """A SQLAlchemy Connection on SQLite with the statements sent to its sqlite3 connection directly, inside
    whatever transaction the Connection holds (app.db issues BEGIN IMMEDIATE / BEGIN itself; outside one a single
    statement runs on its own, as on an autocommit connection). Driver errors are raised as SQLAlchemy's."""

    def __init__(self, conn):
        self.engine, self.dialect = conn.engine, conn.dialect
        self.driver = conn.connection.driver_connection

    def execute(self, statement, params: dict | None = None):
        comp = _compiled(statement, self.dialect)
        sql, values = comp.sql_and_values(params or {})
        _notify(self.engine, self, sql, values)
        cur = self.driver.cursor()
        try:
            cur.execute(sql, values)
            records = cur.fetchall()
            names = tuple(d[0] for d in cur.description) if cur.description else ()
        except sqlite3.Error as exc:
            raise DBAPIError.instance(sql, values, exc, sqlite3.Error, dialect=self.dialect) from exc
        finally:
            cur.close()
        procs = comp.processors(names)
        return Result([comp.row(names, r, procs) for r in records])


def direct(s):
    """The connection of Session ``s``'s transaction for Core statements: on SQLite one that sends them to the
    driver directly (SQLiteConnection), elsewhere SQLAlchemy's own."""
    conn = s.connection()
    return SQLiteConnection(conn) if conn.dialect.name == "sqlite" else conn
