"""Fixtures for the service tests: a store on SQLite and on PostgreSQL, a small ingested dataset, users.

PostgreSQL: LOREL_TEST_POSTGRES_URL (default: the local lorel_test server). Each test run creates its
own database (lorel_t_<pid>_<random>) and drops it at the end, so runs never see each other's rows;
tests within a run get emptied tables. Without a reachable server the PostgreSQL cases are skipped
with the reason printed.
"""

from __future__ import annotations

import os
import secrets
import shutil
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

DEFAULT_PG = "postgresql+psycopg://lorel:lorel@127.0.0.1:5432/lorel_test"
SMALL = 8  # episodes in the small dataset most tests use


def _pg_base_url() -> str:
    return os.environ.get("LOREL_TEST_POSTGRES_URL", DEFAULT_PG)


@pytest.fixture(scope="session")
def pg_database(request):
    """A fresh PostgreSQL database for this run, upgraded to head; (url, None) or (None, reason)."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    base = make_url(_pg_base_url())
    name = f"lorel_t_{os.getpid()}_{secrets.token_hex(3)}"
    try:
        admin = create_engine(base, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as exc:  # no server (a laptop without PostgreSQL): skip those cases, say why
        reason = f"PostgreSQL not reachable at {base.render_as_string(hide_password=True)}: {type(exc).__name__}: " \
                 f"{str(exc).splitlines()[0][:200]}"
        capture = request.config.pluginmanager.getplugin("capturemanager")
        with capture.global_and_fixture_disabled():  # shown even under capture / -q
            print(f"\n[tests/service] skipping the PostgreSQL cases: {reason}")
        yield None, reason
        return
    url = base.set(database=name).render_as_string(hide_password=False)
    from app.db import upgrade

    upgrade(url)
    try:
        yield url, None
    finally:
        with admin.connect() as c:
            c.execute(text(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}' "
                           f"AND pid <> pg_backend_pid()"))
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        admin.dispose()


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory) -> Path:
    """A SQLite file upgraded to head once; each test copies it (faster than migrating per test)."""
    from app.db import upgrade

    p = tmp_path_factory.mktemp("sqlite-template") / "lorel.db"
    upgrade(f"sqlite:///{p}")
    return p


def _empty_pg(url: str) -> None:
    from sqlalchemy import create_engine, text

    from app.models import Base

    eng = create_engine(url)
    with eng.begin() as c:
        names = ", ".join(t.name for t in Base.metadata.sorted_tables)
        c.execute(text(f"TRUNCATE {names} RESTART IDENTITY CASCADE"))
    eng.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path, sqlite_template, pg_database) -> str:
    """A migrated, empty database: the test runs once per backend."""
    if request.param == "sqlite":
        p = tmp_path / "lorel.db"
        shutil.copy(sqlite_template, p)
        return f"sqlite:///{p}"
    url, reason = pg_database
    if url is None:
        pytest.skip(reason)
    _empty_pg(url)
    return url


@pytest.fixture
def sqlite_url(tmp_path, sqlite_template) -> str:
    p = tmp_path / "lorel.db"
    shutil.copy(sqlite_template, p)
    return f"sqlite:///{p}"


@pytest.fixture
def pg_url(pg_database) -> str:
    url, reason = pg_database
    if url is None:
        pytest.skip(reason)
    _empty_pg(url)
    return url


def make_settings(url: str, data_dir: Path, **kw):
    from app.settings import Settings

    return Settings(database_url=url, data_dir=data_dir, **kw)


@pytest.fixture
def settings(db_url, tmp_path):
    return make_settings(db_url, tmp_path / "data")


@pytest.fixture
def store(settings):
    from app.db import Store

    s = Store(settings, pool_size=5, max_overflow=60)
    yield s
    s.dispose()


@pytest.fixture(scope="session")
def small_episode_dir(sim_episode_dir, tmp_path_factory) -> Path:
    """The first 8 of the shared simulated episodes (seeds 1000..1007)."""
    out = tmp_path_factory.mktemp("small-episodes")
    for p in sorted(Path(sim_episode_dir).glob("*.mcap"))[:SMALL]:
        shutil.copy(p, out / p.name)
    return out


@dataclass
class Seeded:
    store: object
    dataset_id: int
    admin_token: str
    annotator_tokens: list[str]
    admin_id: int
    annotator_ids: list[int]


def seed(store, episode_dir: Path, *, annotators: int = 3, procedural: bool = False) -> Seeded:
    from app.ingest import ingest_folder
    from app.users import add_user

    rep = ingest_folder(store, episode_dir, dataset="sim", procedural_labels=procedural, progress=False)
    assert not rep.problems, rep.problems
    with store.writing() as s:
        admin, admin_token = add_user(s, "boss", "admin")
        users = [add_user(s, f"annotator{i}") for i in range(annotators)]
        return Seeded(store, rep.dataset_id, admin_token, [t for _, t in users], admin.id, [a.id for a, _ in users])


@pytest.fixture
def seeded(store, small_episode_dir) -> Seeded:
    return seed(store, small_episode_dir)


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def client(store):
    from fastapi.testclient import TestClient

    from app.main import create_app

    with TestClient(create_app(store.settings, store)) as c:
        yield c


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """The app under uvicorn in a thread, on a loopback port (for the browser test)."""

    def __init__(self, app):
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        deadline = time.time() + 20
        while not self.server.started:
            if time.time() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(10)
