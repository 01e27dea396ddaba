"""The hot statements sent to the driver directly (app.rawsql): the same rows as SQLAlchemy's own execution, on
SQLite inside a Session's transaction and on PostgreSQL's asyncpg reads; and on asyncpg a connection that breaks
in use is never handed out again."""

from __future__ import annotations

import asyncio
import datetime as dt

import pytest
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError, OperationalError, ResourceClosedError
from sqlalchemy.util import greenlet_spawn

from app import queue, rawsql
from app.db import Store
from app.models import utcnow
from app.routes.episodes import _VISIBLE
from app.users import _TOKEN_LOOKUP, _TOKEN_LOOKUP_LOCKED, hash_token

from .conftest import make_settings, seed


def _same(a, b):
    """Equal rows: the same column names, equal values of equal types, column by column (a datetime's zone
    included)."""
    if a is None or b is None:
        assert a is b is None
        return
    assert tuple(a._fields) == tuple(b._fields)
    for name, x, y in zip(a._fields, a, b):
        assert type(x) is type(y) and x == y, (name, x, y)
        if isinstance(x, dt.datetime):
            assert x.utcoffset() == y.utcoffset() == dt.timedelta(0), name


def _reads(sd, *, leased_episode: int, assignment: int) -> list[tuple]:
    """(statement, params) of the hot routes' reads, with parameters that find rows."""
    h = hash_token(sd.annotator_tokens[0])
    me, now = sd.annotator_ids[0], utcnow()
    p = {"me": me, "target": 2, "ds": None, "study": None, "now": now}
    st, by_ds = queue._statements(False), queue._statements(True)
    return [
        (_TOKEN_LOOKUP, {"h": h}), (_TOKEN_LOOKUP, {"h": "no such token"}), (_TOKEN_LOOKUP_LOCKED, {"h": h}),
        (_VISIBLE, {"ep": leased_episode, "h": h}), (_VISIBLE, {"ep": 10**6, "h": h}),
        (st["live"], p), (by_ds["live"], {**p, "ds": sd.dataset_id}), (st["progress"], p), (st["need"], p),
        (st["progress_live"], p),
        (st["with_candidate"][("progress_live", "candidate")], {**p, "tried": []}),
        (st["with_candidate"][("progress_live", "candidate")], {**p, "me": sd.annotator_ids[1], "tried": []}),
        (st["candidate"], {**p, "me": sd.annotator_ids[1], "tried": [leased_episode, leased_episode + 1]}),
        (queue._SUBMIT_ROW, {"aid": assignment, "me": me}),
        (queue._submit_row_with_progress(False, False), {"aid": assignment, "me": me, "target": 2, "ds": None}),
        (queue._LIVE_OTHERS, {"ep": leased_episode, "me": me, "now": now}),
    ]


def _lease(store, sd):
    """A live lease of annotator 0: (episode id, assignment id)."""
    with store.writing() as s:
        from app.models import Annotator

        task = queue.next_task(s, s.get(Annotator, sd.annotator_ids[0]), target=2, lease_seconds=600)
        return task.episode.id, task.assignment.id


def _rows(result):
    """All rows; none for a statement that returns none (SQLAlchemy's result then refuses .all())."""
    try:
        return result.all()
    except ResourceClosedError:
        return []


def test_sqlite_rows_equal_sqlalchemys(sqlite_url, tmp_path, small_episode_dir):
    """Inside a write transaction on SQLite (BEGIN IMMEDIATE), every hot read and the writes with RETURNING give
    what SQLAlchemy's execution gives on the same state (each run rolled back); the sent statements are seen by the
    engine's listeners."""
    from sqlalchemy import event

    store = Store(make_settings(sqlite_url, tmp_path / "data"))
    try:
        sd = seed(store, small_episode_dir)
        ep, aid = _lease(store, sd)
        reads = _reads(sd, leased_episode=ep, assignment=aid)
        now = utcnow()
        writes = [
            (queue._lease_if_room("sqlite"), {"ep": ep, "me": sd.annotator_ids[1], "now": now, "labels": 0,
                                               "target": 2, "expires": now + dt.timedelta(seconds=60),
                                               "study": None, "ext": "x"}),
            (queue._INSERT_ANNOTATION, {"ep": ep, "me": sd.annotator_ids[0], "aid": aid, "text": "open it",
                                        "did_nothing": False, "cant_tell": True, "ms": 5, "now": now,
                                        "text_norm": "open it"}),
            (queue._SUBMITTED, {"aid": aid, "now": now}), (queue._ONE_MORE_LABEL, {"ep": ep}),
        ] + reads[3:8]  # reads after the writes, in the same transaction: they see them

        def run(make):
            out = []
            s = store.write()
            try:
                s.begin()
                conn = make(s)
                for stmt, params in reads + writes:
                    out.append(_rows(conn.execute(stmt, params)))
            finally:
                s.rollback()
                s.close()
            return out

        seen = []
        listen = lambda conn, cursor, statement, *a: seen.append(statement)  # noqa: E731
        event.listen(store.engine, "before_cursor_execute", listen)
        direct = run(rawsql.direct)
        event.remove(store.engine, "before_cursor_execute", listen)
        ours = run(lambda s: s.connection())
        assert seen[0] == "BEGIN IMMEDIATE" and len(seen) == 1 + len(reads + writes), seen
        assert [len(r) for r in direct] == [len(r) for r in ours]
        assert sum(len(r) for r in ours[:len(reads)]) >= 12  # the reads found rows
        for a_rows, b_rows in zip(direct, ours):
            for a, b in zip(a_rows, b_rows):
                _same(a, b)
        assert isinstance(direct[3][0].meta, dict) and direct[3][0].active is True  # JSON, boolean
    finally:
        store.dispose()


def test_sqlite_errors_are_sqlalchemys(sqlite_url, tmp_path, small_episode_dir):
    """A driver error comes out as SQLAlchemy's exception class (app.main answers OperationalError 503)."""
    store = Store(make_settings(sqlite_url, tmp_path / "data"))
    try:
        with store.writing() as s:
            with pytest.raises(OperationalError):
                rawsql.direct(s).execute(text("SELECT * FROM no_such_table"))
    finally:
        store.dispose()


# --- PostgreSQL over asyncpg -------------------------------------------------------------------------------------

@pytest.fixture
def pg_store(pg_url, tmp_path, small_episode_dir):
    store = Store(make_settings(pg_url, tmp_path / "data"), pool_size=2, max_overflow=0)
    sd = seed(store, small_episode_dir)
    yield store, sd
    store.dispose()


def _run(coro):
    return asyncio.new_event_loop().run_until_complete(coro)


async def _raw(store, fn, *args):
    engine, _, _ = store._async_engine()
    assert engine.dialect.driver == "asyncpg"
    return await greenlet_spawn(rawsql.run, engine.sync_engine, fn, args)


async def _sqlalchemy(store, fn, *args):
    _, quick, _ = store._async_engine()
    async with quick.connect() as conn:
        return await conn.run_sync(fn, *args)


def test_asyncpg_rows_equal_sqlalchemys(pg_store):
    """Every hot read (a Core select with JSON columns, UTC datetimes and a study's outer-join NULLs; IN lists;
    next in one call, a textual SELECT * declaring two columns' types) gives column by column the values and types
    of SQLAlchemy's own execution on the same asyncpg engine."""
    store, sd = pg_store
    h = hash_token(sd.annotator_tokens[0])

    async def go():
        def leased(conn):
            return conn.execute(queue._NEXT_CALL, {"h": h, "target": 2, "lease_seconds": 60.0, "ds": None,
                                                   "ext": None, "now": None}).one()

        first = await _raw(store, leased)  # a new lease
        again = await _sqlalchemy(store, leased)  # the same lease, resumed
        assert first.status == again.status == "leased" and not first.resumed and again.resumed
        keep = [i for i, k in enumerate(first._fields) if k != "resumed"]
        assert [first[i] for i in keep] == [again[i] for i in keep]
        assert isinstance(first.meta, dict) and first.lease_expires_at.tzinfo is not None
        reads = _reads(sd, leased_episode=first.id, assignment=first.lease_id)
        found = 0
        for stmt, params in reads:
            def rows(conn, stmt=stmt, params=params):
                return _rows(conn.execute(stmt, params))

            a, b = await _raw(store, rows), await _sqlalchemy(store, rows)
            assert len(a) == len(b)
            for x, y in zip(a, b):
                _same(x, y)
            found += len(a)
        assert found >= 12
    _run(go())


def test_a_database_error_keeps_the_connection(pg_store):
    """An error of the statement on a live connection is the database's own, and the connection goes back to the
    pool in working order (the next read runs on the same backend)."""
    import asyncpg

    store, _ = pg_store
    pid = text("SELECT pg_backend_pid()")

    async def go():
        engine, _, _ = store._async_engine()
        before = await _raw(store, lambda conn: conn.execute(pid).scalar_one())
        with pytest.raises(asyncpg.exceptions.DivisionByZeroError):
            await _raw(store, lambda conn: conn.execute(text("SELECT 1 / 0")).one())
        assert engine.sync_engine.pool.checkedout() == 0
        after = {await _raw(store, lambda conn: conn.execute(pid).scalar_one()) for _ in range(4)}
        assert before in after
    _run(go())


def test_a_connection_that_breaks_in_use_is_dropped(pg_store):
    """The backend ends while the statement runs: the caller gets a DBAPIError marked as an invalidated connection
    (app.main answers 503 with Retry-After), the connection is not returned to the pool, and the reads after it
    run on new backends."""
    store, _ = pg_store
    pid = text("SELECT pg_backend_pid()")

    async def go():
        engine, _, _ = store._async_engine()
        first = await _raw(store, lambda conn: conn.execute(pid).scalar_one())
        with pytest.raises(DBAPIError) as info:
            await _raw(store, lambda conn: conn.execute(text("SELECT pg_terminate_backend(pg_backend_pid())")).one())
        assert info.value.connection_invalidated and isinstance(info.value, rawsql.ConnectionBroken)
        assert engine.sync_engine.pool.checkedout() == 0
        later = [await _raw(store, lambda conn: conn.execute(pid).scalar_one()) for _ in range(3)]
        assert first not in later
    _run(go())


def test_a_cancelled_statement_drops_its_connection(pg_store):
    """A request that goes away mid-statement cancels it: the cancellation goes on as it is, and the connection,
    whose reply may still be on the wire, is not reused."""
    store, _ = pg_store
    pid = text("SELECT pg_backend_pid()")

    async def go():
        engine, _, _ = store._async_engine()
        first = await _raw(store, lambda conn: conn.execute(pid).scalar_one())
        task = asyncio.ensure_future(_raw(store, lambda conn: conn.execute(text("SELECT pg_sleep(5)")).all()))
        await asyncio.sleep(0.3)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert engine.sync_engine.pool.checkedout() == 0
        later = await _raw(store, lambda conn: conn.execute(pid).scalar_one())
        assert later != first
    _run(go())


def test_the_compiled_statements_stay_bounded(sqlite_url, tmp_path, monkeypatch):
    """Statements built afresh at every call (not the hot routes' module constants) do not grow the cache of
    compiled statements without end, and each still runs."""
    from sqlalchemy import literal, select

    monkeypatch.setattr(rawsql, "MAX_COMPILED", 8)
    monkeypatch.setattr(rawsql, "_COMPILED", {})
    store = Store(make_settings(sqlite_url, tmp_path / "data"))
    try:
        with store.writing() as s:
            conn = rawsql.direct(s)
            got = [conn.execute(select(literal(i).label("n"))).scalar_one() for i in range(30)]
        assert got == list(range(30)) and len(rawsql._COMPILED) <= 8
    finally:
        store.dispose()
