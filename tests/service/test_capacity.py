"""The annotators' hot path made cheap (issue 12, capacity) without losing what it guarantees.

Statement budgets per call (the round trips that made PostgreSQL's CPU per label), sign-in still checked on every
call, the in-memory frame sheets, pooled connections that died, and `lorel serve --workers 2` under concurrent
annotators on SQLite and PostgreSQL. Speed itself is measured by benchmarks/load_service.py --capacity.
"""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from sqlalchemy import event, func, select, text

from .conftest import bearer, free_port, seed

LOREL = str(Path(sys.executable).with_name("lorel"))


class StatementLog:
    """The statements an engine sends (a round trip each) and its commits; BEGIN is left out (SQLite's is a
    statement of app.db's, PostgreSQL's is sent by the driver)."""

    def __init__(self, store):
        self.engines, self.sql = store.engines(), []  # the async engine of the hot routes too (app.db.Store.run_write)
        for engine in self.engines:
            event.listen(engine, "before_cursor_execute", self._stmt)
            event.listen(engine, "commit", self._commit)

    def _stmt(self, conn, cursor, statement, *a):
        word = statement.split(None, 1)[0].upper()
        if word != "BEGIN":
            self.sql.append(word)

    def _commit(self, conn):
        self.sql.append("COMMIT")

    def take(self) -> list[str]:
        out, self.sql = self.sql, []
        return out

    def close(self):
        for engine in self.engines:
            event.remove(engine, "before_cursor_execute", self._stmt)
            event.remove(engine, "commit", self._commit)


def test_one_label_costs_a_bounded_number_of_statements(client, store, seeded):
    """next, frames and submit: sign-in shares the route's transaction (and frames' one statement); no pings.
    Before this change a label took 36 statements on PostgreSQL (the token looked up in a transaction of its own
    per call, a ping per connection checkout, the ORM's get / lock / query / flush)."""
    h = bearer(seeded.annotator_tokens[0])
    client.post("/api/tasks/next", headers=h)  # warm: statements compiled, sheets in memory
    log = StatementLog(store)
    try:
        r = client.post("/api/tasks/next", headers=h)
        nxt = log.take()
        task = r.json()["task"]
        assert r.status_code == 200 and task["resumed"]
        pg = store.engine.dialect.name == "postgresql"
        if pg:  # all of it in one call, its own transaction (migration 0008)
            assert nxt == ["SELECT"], nxt
        else:  # the live lease of the warm-up call: sign-in+lock, then progress with the lease and its episode
            assert nxt == ["SELECT", "SELECT", "COMMIT"], nxt
        r = client.get(task["episode"]["frames_url"], headers=h)
        frames = log.take()
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        assert frames.count("SELECT") == 1 and "INSERT" not in frames, frames
        r = client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h, json={"instruction": "open it"})
        sub = log.take()
        assert r.status_code == 201, r.text
        if pg:  # all of it in one call, its own transaction (migration 0007)
            assert sub == ["SELECT"], sub
        else:  # sign-in+lock, assignment+episode lock+own label+progress, the writes
            assert sub == ["SELECT", "SELECT", "INSERT", "UPDATE", "UPDATE", "COMMIT"], sub
        r = client.post("/api/tasks/next", headers=h)
        fresh = log.take()
        assert r.status_code == 200 and not r.json()["task"]["resumed"]
        if pg:
            assert fresh == ["SELECT"], fresh
        else:  # sign-in+lock, progress with the live lease (none) and the first candidate, lease if it has room
            assert fresh == ["SELECT", "SELECT", "INSERT", "COMMIT"], fresh
    finally:
        log.close()


class StatementText(StatementLog):
    """The statements' text, not only their first word."""

    def _stmt(self, conn, cursor, statement, *a):
        self.sql.append(statement)


def test_a_crowd_session_goes_straight_to_its_transaction(client, store, seeded):
    """A crowd session's token says so (app.users.CROWD_TOKEN_PREFIX), so on PostgreSQL its next and submit run
    the transaction without first calling the one-call functions, which would only answer that it needs one; an
    annotator's token still takes the one call. A token with the prefix that the store does not know is refused."""
    from app.users import CROWD_TOKEN_PREFIX, TOKEN_PREFIX

    admin = bearer(seeded.admin_token)
    key = client.post("/api/admin/studies", headers=admin, json={"name": "pilot", "platform": "prolific",
                                                                 "dataset_id": seeded.dataset_id,
                                                                 "episodes_per_worker": 3}).json()["key"]
    crowd = client.post("/api/crowd/session", json={"study": key, "worker_id": "W1"}).json()["token"]
    assert crowd.startswith(CROWD_TOKEN_PREFIX)
    assert seeded.annotator_tokens[0].startswith(TOKEN_PREFIX) and not seeded.annotator_tokens[0].startswith(
        CROWD_TOKEN_PREFIX)
    client.post("/api/tasks/next", headers=bearer(seeded.annotator_tokens[1]))  # the hot routes' engine exists
    log = StatementText(store)
    try:
        pg = store.engine.dialect.name == "postgresql"
        for token, one_call in ((crowd, False), (seeded.annotator_tokens[0], pg)):
            h = bearer(token)
            r = client.post("/api/tasks/next", headers=h)
            nxt = log.take()
            assert r.status_code == 200 and r.json()["task"] is not None, r.text
            r = client.post(f"/api/assignments/{r.json()['task']['assignment_id']}/submit", headers=h,
                            json={"instruction": "open the drawer"})
            sub = log.take()
            assert r.status_code == 201, r.text
            calls = [q for q in nxt + sub if "lorel_next" in q or "lorel_submit" in q]
            assert len(calls) == (2 if one_call else 0), (token[:12], calls)
            if one_call:
                assert len(nxt) == len(sub) == 1
        forged = bearer(CROWD_TOKEN_PREFIX + "x" * 43)
        assert client.post("/api/tasks/next", headers=forged).status_code == 401
        assert client.post("/api/assignments/1/submit", headers=forged, json={"instruction": "x"}).status_code == 401
    finally:
        log.close()


def test_sign_in_is_checked_on_every_hot_call(client, store, seeded):
    """Nothing about a token is cached: revoking it or deactivating its user ends the next call, on each route."""
    from app.models import Annotator
    from app.users import revoke_tokens

    h = bearer(seeded.annotator_tokens[0])
    task = client.post("/api/tasks/next", headers=h).json()["task"]
    ep = task["episode"]
    submit = f"/api/assignments/{task['assignment_id']}/submit"
    assert client.get(ep["frames_url"], headers=h).status_code == 200
    for bad in ({}, bearer("lorel_not-a-real-token"), bearer("x" * 300)):
        assert client.post("/api/tasks/next", headers=bad).status_code == 401
        assert client.get(ep["frames_url"], headers=bad).status_code == 401
        assert client.get(f"/api/episodes/{ep['id']}", headers=bad).status_code == 401
        assert client.post(submit, headers=bad, json={"instruction": "x"}).status_code == 401
    with store.writing() as s:
        revoke_tokens(s, s.get(Annotator, seeded.annotator_ids[0]))
    for r in (client.post("/api/tasks/next", headers=h), client.get(ep["frames_url"], headers=h),
              client.post(submit, headers=h, json={"instruction": "open it"})):
        assert r.status_code == 401 and "revoked" in r.json()["detail"] and r.headers["www-authenticate"] == "Bearer"
    # Deactivated user, fresh token: refused as well; the episode of another annotator stays a 404.
    h2 = bearer(seeded.annotator_tokens[1])
    assert client.get(ep["frames_url"], headers=h2).status_code == 404
    with store.writing() as s:
        s.get(Annotator, seeded.annotator_ids[1]).active = False
    assert client.post("/api/tasks/next", headers=h2).status_code == 401
    with store.reading() as s:  # nothing was stored by the refused calls
        from app.models import Annotation
        assert s.scalar(select(func.count()).select_from(Annotation)) == 0


def test_expired_token_refused_inside_the_transaction(client, store, seeded):
    from app.models import Token

    h = bearer(seeded.annotator_tokens[0])
    assert client.post("/api/tasks/next", headers=h).status_code == 200
    with store.writing() as s:
        for t in s.scalars(select(Token).where(Token.annotator_id == seeded.annotator_ids[0])):
            t.expires_at = dt.datetime.now(dt.timezone.utc) - dt.timedelta(seconds=1)
    assert client.post("/api/tasks/next", headers=h).status_code == 401


def test_sheet_memory_is_bounded_and_serves_the_file_bytes(tmp_path):
    from app.media import SheetMemory

    m = SheetMemory(max_bytes=100)
    m.put("a", b"x" * 40)
    m.put("b", b"y" * 40)
    assert m.get("a") == b"x" * 40  # a is now the most recent
    m.put("c", b"z" * 40)  # over 100: the least recently used (b) goes
    assert m.get("b") is None and m.get("a") is not None and m.get("c") is not None and m.size == 80
    m.put("huge", b"h" * 101)  # larger than the whole budget: not kept
    assert m.get("huge") is None and m.size == 80
    m.put("a", b"x" * 10)  # replaced: the size follows
    assert m.size == 50


def test_frames_from_memory_equal_the_cached_file_and_answer_304(client, store, seeded):
    from app.media import cache_path

    h = bearer(seeded.annotator_tokens[0])
    ep = client.post("/api/tasks/next", headers=h).json()["task"]["episode"]
    first = client.get(ep["frames_url"], headers=h)
    again = client.get(ep["frames_url"], headers=h)
    with store.reading() as s:
        from app.models import Episode
        content_hash = s.get(Episode, ep["id"]).content_hash
    assert first.content == again.content == cache_path(store.settings.cache_dir, content_hash).read_bytes()
    assert first.headers["etag"] == f'"{content_hash}"' and "immutable" in first.headers["cache-control"]
    r = client.get(ep["frames_url"], headers={**h, "If-None-Match": first.headers["etag"]})
    assert r.status_code == 304 and not r.content


def test_a_dead_pooled_connection_is_replaced(pg_url, tmp_path, small_episode_dir, monkeypatch):
    """PostgreSQL ended every connection of the service (a restart, an admin's pg_terminate_backend). An idle pooled
    connection is tested before use, so the next call succeeds; one that dies while in use fails that call with 503
    and Retry-After, and the calls after it succeed: no restart of the service either way."""
    from fastapi.testclient import TestClient

    import app.db
    from app.db import Store
    from app.main import create_app

    from .conftest import make_settings

    store = Store(make_settings(pg_url, tmp_path / "data"), pool_size=3, max_overflow=0)
    sd = seed(store, small_episode_dir)
    h = bearer(sd.annotator_tokens[0])

    def kill_backends():
        with store.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as c:
            c.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = current_database() "
                           "AND pid <> pg_backend_pid()"))

    try:
        with TestClient(create_app(store.settings, store)) as client:
            assert client.get("/api/me", headers=h).status_code == 200
            assert client.post("/api/tasks/next", headers=h).status_code == 200  # the hot routes' async pool too
            # Idle connections: pinged at checkout, a dead one swapped for a new one; nobody sees an error.
            monkeypatch.setattr(app.db, "PING_AFTER_IDLE_S", 0.0)
            kill_backends()
            time.sleep(0.2)
            assert [client.get("/api/me", headers=h).status_code for _ in range(5)] == [200] * 5
            assert [client.post("/api/tasks/next", headers=h).status_code for _ in range(5)] == [200] * 5
            # Without the idle ping (connections busy all along): one 503 at most, then recovered.
            monkeypatch.setattr(app.db, "PING_AFTER_IDLE_S", 3600.0)
            kill_backends()
            time.sleep(0.2)
            codes = [client.post("/api/tasks/next", headers=h) for _ in range(6)]
            assert all(r.status_code in (200, 503) for r in codes), [r.status_code for r in codes]
            failed = [r for r in codes if r.status_code == 503]
            assert len(failed) <= 3 and all(r.headers["retry-after"] == "1" for r in failed)
            assert codes[-1].status_code == 200 and codes[-2].status_code == 200
    finally:
        store.dispose()


# --- several service workers --------------------------------------------------------------------------------------

def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_two_workers_keep_the_queue_invariants(backend, request, tmp_path, small_episode_dir):
    """`lorel serve --workers 2`: each worker is a process with its own pool; every rule of app.queue is kept by the
    database (row locks, SQLite's one writer), so two processes are as correct as one. 12 annotators hammer
    next / frames / submit on 8 episodes x 2 labels; then: no episode over target, nobody twice on one, every
    acknowledged label stored, the counter right, and both workers did work."""
    import httpx

    from app.db import Store
    from app.models import Annotation, Episode

    from .conftest import make_settings

    if backend == "sqlite":
        url = request.getfixturevalue("sqlite_url")
    else:
        url = request.getfixturevalue("pg_url")
    data = tmp_path / "data"
    store = Store(make_settings(url, data), pool_size=2)
    sd = seed(store, small_episode_dir, annotators=12)
    store.dispose()
    port = free_port()
    env = {**os.environ, "LOREL_DATABASE_URL": url, "LOREL_DATA_DIR": str(data), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([LOREL, "serve", "--no-upgrade", "--workers", "2", "--port", str(port), "--log-level",
                             "warning"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    acked, codes, lock = [], Counter(), threading.Lock()
    try:
        deadline = time.time() + 120
        while True:
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            try:
                if httpx.get(f"{base}/annotate", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.time() < deadline, "service did not come up"
            time.sleep(0.2)
        workers = [c for c in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
        assert len(workers) == 2, workers
        cpu0 = {w: _cpu_s(w) for w in workers}

        def annotate(token: str):
            h = bearer(token)
            for _ in range(10):
                # a new connection each round: the workers share the listening socket, so both get some
                with httpx.Client(base_url=base, timeout=30) as c:
                    r = c.post("/api/tasks/next", headers=h)
                    with lock:
                        codes[("next", r.status_code)] += 1
                    task = r.json().get("task") if r.status_code == 200 else None
                    if task is None:
                        return
                    assert c.get(task["episode"]["frames_url"], headers=h).status_code == 200
                    r = c.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h,
                               json={"instruction": f"label by {token[-5:]}"})
                    with lock:
                        codes[("submit", r.status_code)] += 1
                        if r.status_code == 201:
                            acked.append(r.json()["annotation"]["id"])

        threads = [threading.Thread(target=annotate, args=(t,)) for t in sd.annotator_tokens]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        busy = {w: _cpu_s(w) - cpu0[w] for w in workers}
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert set(codes) <= {("next", 200), ("submit", 201)}, codes
    assert all(v > 0.02 for v in busy.values()), busy  # both processes served calls
    check = Store(make_settings(url, data), pool_size=1)
    try:
        with check.reading() as s:
            per_ep = dict(s.execute(select(Annotation.episode_id, func.count()).group_by(Annotation.episode_id)).all())
            pairs = s.execute(select(Annotation.episode_id, Annotation.annotator_id)).all()
            ids = set(s.scalars(select(Annotation.id)))
            counters = dict(s.execute(select(Episode.id, Episode.human_labels)).all())
    finally:
        check.dispose()
    assert len(acked) == len(ids) == 16  # every slot filled, each acknowledged label stored
    assert max(per_ep.values()) == 2 and len(pairs) == len(set(pairs))
    assert all(counters[e] == per_ep.get(e, 0) for e in counters)


# --- "available" without counting every episode on every call ------------------------------------------------------

def _exact_available(store, annotator_id: int, target: int = 2) -> int:
    """The definition, counted the slow way: open episodes under target that this annotator has not labelled."""
    from app.models import Annotation, Dataset, Episode

    with store.reading() as s:
        mine = select(Annotation.episode_id).where(Annotation.annotator_id == annotator_id)
        return s.scalar(select(func.count(Episode.id)).join(Dataset, Dataset.id == Episode.dataset_id)
                        .where(Dataset.open_for_labelling.is_(True), Episode.human_labels < target,
                               Episode.id.not_in(mine)))


def test_available_stays_exact_in_one_process(client, store, seeded):
    """The episodes-needing-labels count is kept between calls (app.queue.NeedCount); every change this process
    makes (labels that complete episodes, an exclusion that reopens one, closing the dataset) shows at once."""
    from app.models import Annotation, Dataset

    hs = [bearer(t) for t in seeded.annotator_tokens]
    seen = []
    for round_ in range(5):
        for i, h in enumerate(hs):
            r = client.post("/api/tasks/next", headers=h).json()
            if r["task"] is None:
                continue
            prog = client.post(f"/api/assignments/{r['task']['assignment_id']}/submit", headers=h,
                               json={"instruction": f"round {round_}"}).json()["progress"]
            seen.append(prog["available"])
            assert prog["available"] == _exact_available(store, seeded.annotator_ids[i]), (round_, i)
            me = client.get("/api/me", headers=hs[(i + 1) % 3]).json()["progress"]
            assert me["available"] == _exact_available(store, seeded.annotator_ids[(i + 1) % 3])
    assert len(set(seen)) > 3  # the figure did move (episodes got their two labels)
    # An exclusion that frees a slot reopens an episode: shown at the next call.
    with store.reading() as s:
        ann = s.scalars(select(Annotation).order_by(Annotation.id)).first()
    r = client.post("/api/admin/annotations/review", headers=bearer(seeded.admin_token),
                    json={"ids": [ann.id], "action": "exclude", "free_slot": True, "reason": "test"})
    assert r.status_code == 200, r.text
    for i, h in enumerate(hs):
        assert client.get("/api/me", headers=h).json()["progress"]["available"] == \
            _exact_available(store, seeded.annotator_ids[i])
    # Closing the dataset (an ORM write of this process): nothing is available any more.
    with store.writing() as s:
        s.get(Dataset, seeded.dataset_id).open_for_labelling = False
    assert [client.get("/api/me", headers=h).json()["progress"]["available"] for h in hs] == [0, 0, 0]


def test_available_follows_other_processes_within_the_ttl(client, store, seeded, monkeypatch):
    """Another process's writes (a second worker, `lorel ingest`) reach the kept count once it is `ttl` old."""
    from app import queue
    from app.db import Store

    monkeypatch.setattr(queue.NEED, "ttl", 0.3)
    h = bearer(seeded.annotator_tokens[0])
    before = client.get("/api/me", headers=h).json()["progress"]["available"]
    other = Store(store.settings, pool_size=1)  # its own pool: as another process, it does not tell ours
    try:
        with other.writing() as s:
            s.execute(text("UPDATE episodes SET human_labels = 2 WHERE id IN "
                           "(SELECT id FROM episodes ORDER BY id LIMIT 3)"))
    finally:
        other.dispose()
    time.sleep(0.35)
    after = client.get("/api/me", headers=h).json()["progress"]["available"]
    assert after == before - 3 == _exact_available(store, seeded.annotator_ids[0])


def test_hot_routes_work_on_each_event_loop(store, seeded):
    """The hot routes' async connections (PostgreSQL) belong to one event loop: a second client of the same store
    (a new loop after the first one's shutdown closed them) and a client without a lifespan (a loop per request)
    get working connections of their own, and a label made on one is seen by the next."""
    from fastapi.testclient import TestClient

    from app.main import create_app

    h = bearer(seeded.annotator_tokens[0])
    app = create_app(store.settings, store)
    with TestClient(app) as first:
        task = first.post("/api/tasks/next", headers=h).json()["task"]
        assert first.get(task["episode"]["frames_url"], headers=h).status_code == 200
    with TestClient(app) as second:
        again = second.post("/api/tasks/next", headers=h).json()["task"]
        assert again["resumed"] and again["assignment_id"] == task["assignment_id"]
        r = second.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h, json={"instruction": "go"})
        assert r.status_code == 201, r.text
    bare = TestClient(app)  # no lifespan: each request runs on an event loop of its own
    for _ in range(2):
        nxt = bare.post("/api/tasks/next", headers=h)
        assert nxt.status_code == 200 and nxt.json()["task"]["episode"]["id"] != task["episode"]["id"]
        assert nxt.json()["progress"]["done"] == 1
    store.dispose()  # as a CLI or test ends: the pools are dropped without their event loop
    with TestClient(app) as third:
        assert third.post("/api/tasks/next", headers=h).json()["task"]["resumed"]


def test_the_hot_routes_driver_follows_the_setting():
    from app.db import async_url

    pg = "postgresql+psycopg://lorel:s%40cret@db:5432/lorel?connect_timeout=5"
    assert async_url(pg) == async_url(pg, "asyncpg") == "postgresql+asyncpg://lorel:s%40cret@db:5432/lorel?connect_timeout=5"
    assert async_url(pg, "psycopg") == pg
    assert async_url("postgresql://u@h/d", "psycopg") == "postgresql+psycopg://u@h/d"
    assert async_url("sqlite:////tmp/x.db") == "sqlite:////tmp/x.db"
    with pytest.raises(ValueError, match="async_driver must be"):
        async_url(pg, "pg8000")


@pytest.mark.parametrize("driver", ["auto", "psycopg"])
def test_hot_routes_label_over_either_async_driver(driver, pg_url, tmp_path, small_episode_dir):
    """asyncpg by default (installed with the postgres and dev extras), psycopg's async driver when asked: next,
    frames and submit label over either, and the label is in the store."""
    from fastapi.testclient import TestClient

    from app.db import Store
    from app.main import create_app
    from app.models import Annotation

    from .conftest import make_settings

    store = Store(make_settings(pg_url, tmp_path / "data", async_driver=driver))
    sd = seed(store, small_episode_dir)
    h = bearer(sd.annotator_tokens[0])
    try:
        with TestClient(create_app(store.settings, store)) as client:
            task = client.post("/api/tasks/next", headers=h).json()["task"]
            assert client.get(task["episode"]["frames_url"], headers=h).status_code == 200
            r = client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h, json={"instruction": "go"})
            assert r.status_code == 201, r.text
            hot = store.engines()[1]
            assert hot.dialect.driver == ("asyncpg" if driver == "auto" else "psycopg") and hot.dialect.is_async, hot.dialect.driver
        with store.reading() as s:
            assert [a.text for a in s.query(Annotation).all()] == ["go"]
    finally:
        store.dispose()


def test_no_free_connection_answers_503(db_url, tmp_path, small_episode_dir):
    """All of the pool's connections in use for its timeout: 503 with Retry-After, and service as usual after."""
    from fastapi.testclient import TestClient

    from app.db import Store
    from app.main import create_app

    from .conftest import make_settings

    store = Store(make_settings(db_url, tmp_path / "data"), pool_size=1, max_overflow=0, pool_timeout=0.3)
    try:
        h = bearer(seed(store, small_episode_dir).annotator_tokens[0])
        with TestClient(create_app(store.settings, store)) as client:
            held = store.engine.connect()  # the pool's only connection
            try:
                r = client.get("/api/me", headers=h)
                assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
                assert "no free database connection" in r.json()["detail"]
            finally:
                held.close()
            assert client.get("/api/me", headers=h).status_code == 200
    finally:
        store.dispose()


def test_hot_routes_wait_their_turn_then_503(pg_url, tmp_path, small_episode_dir):
    """PostgreSQL's hot routes run at most HOT_TRANSACTIONS at once; a request that finds every slot busy for the
    pool's timeout is answered 503 with Retry-After and stores nothing, and one that gets a slot is served."""
    import asyncio

    import httpx

    from app.db import HOT_TRANSACTIONS, Store
    from app.main import create_app

    from .conftest import make_settings

    store = Store(make_settings(pg_url, tmp_path / "data"), pool_timeout=0.3)
    h = bearer(seed(store, small_episode_dir).annotator_tokens[0])
    app = create_app(store.settings, store)

    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://lorel") as c:
            running = store._async_engine()[2]
            for _ in range(HOT_TRANSACTIONS):  # every slot taken, as by six long transactions
                await running.acquire()
            try:
                r = await c.post("/api/tasks/next", headers=h)
                assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
                assert "busy" in r.json()["detail"]
            finally:
                for _ in range(HOT_TRANSACTIONS):
                    running.release()
            r = await c.post("/api/tasks/next", headers=h)
            assert r.status_code == 200 and not r.json()["task"]["resumed"]  # the refused call leased nothing
        await store.aclose()

    try:
        asyncio.run(go())
    finally:
        store.dispose()


def test_submit_refusals_and_late_labels_over_the_route(client, store, seeded):
    """submit's answers through the route on both stores (PostgreSQL: the one-call function of migration 0007,
    SQLite: app.queue.submit): a late label still welcome, a late label whose slot was taken, a full episode,
    an assignment that is no longer leased, an expired token; and each refusal stores nothing."""
    from app.models import Annotation, Assignment, Episode, Token

    h = [bearer(t) for t in seeded.annotator_tokens]
    t0 = client.post("/api/tasks/next", headers=h[0]).json()["task"]
    ep, aid0 = t0["episode"]["id"], t0["assignment_id"]
    past = dt.datetime.now(dt.timezone.utc) - dt.timedelta(seconds=5)
    with store.writing() as s:  # annotator 0's lease ran out; nobody took the slot
        s.get(Assignment, aid0).lease_expires_at = past
    r = client.post(f"/api/assignments/{aid0}/submit", headers=h[0], json={"instruction": "late but welcome"})
    assert r.status_code == 201 and r.json()["progress"]["done"] == 1, r.text
    assert r.json()["annotation"]["duplicate"] is False
    t1 = client.post("/api/tasks/next", headers=h[1]).json()["task"]
    assert t1["episode"]["id"] == ep  # the episode with one label comes first
    with store.writing() as s:  # 1's lease runs out and 2 takes the last slot
        s.get(Assignment, t1["assignment_id"]).lease_expires_at = past
    t2 = client.post("/api/tasks/next", headers=h[2]).json()["task"]
    assert t2["episode"]["id"] == ep
    r = client.post(f"/api/assignments/{t1['assignment_id']}/submit", headers=h[1], json={"instruction": "too late"})
    assert r.status_code == 409 and "others took its place" in r.json()["detail"], r.text
    with store.writing() as s:  # the episode filled up another way (an admin's change): 2's live lease is refused
        s.get(Episode, ep).human_labels = 2
    r = client.post(f"/api/assignments/{t2['assignment_id']}/submit", headers=h[2], json={"instruction": "full"})
    assert r.status_code == 409 and "already has its 2 labels" in r.json()["detail"], r.text
    with store.writing() as s:
        s.get(Episode, ep).human_labels = 1
        s.get(Assignment, t2["assignment_id"]).state = "submitted"  # its label deleted by hand: never again
    r = client.post(f"/api/assignments/{t2['assignment_id']}/submit", headers=h[2], json={"instruction": "again"})
    assert r.status_code == 409 and "is submitted" in r.json()["detail"], r.text
    with store.writing() as s:
        for t in s.scalars(select(Token).where(Token.annotator_id == seeded.annotator_ids[1])):
            t.expires_at = past
    r = client.post(f"/api/assignments/{t1['assignment_id']}/submit", headers=h[1], json={"instruction": "x"})
    assert r.status_code == 401, r.text
    with store.reading() as s:
        assert s.scalars(select(Annotation.text)).all() == ["late but welcome"]
        assert s.get(Episode, ep).human_labels == 1
