"""Alembic environment: the URL comes from `lorel db upgrade` (app.db) or, for plain alembic, LOREL_ settings."""

from __future__ import annotations

from alembic import context

from app.models import Base

config = context.config


def _url() -> str:
    url = config.attributes.get("lorel_url") or config.get_main_option("sqlalchemy.url")
    if not url:
        from app.settings import Settings

        url = Settings().database_url
    return url


def run_migrations_offline() -> None:
    context.configure(url=_url(), target_metadata=Base.metadata, literal_binds=True, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    from app.db import make_engine

    engine = make_engine(_url(), pool_size=1, max_overflow=0)
    try:
        with engine.connect() as conn:
            # SQLite: the write option makes alembic's transaction BEGIN IMMEDIATE (see app.db).
            conn = conn.execution_options(lorel_write=True)
            context.configure(connection=conn, target_metadata=Base.metadata, render_as_batch=True,
                              compare_type=True)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
