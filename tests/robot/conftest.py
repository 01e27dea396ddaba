"""The robot tests use the service's store fixtures (a migrated SQLite template, PostgreSQL when reachable)."""

from tests.service.conftest import pg_database, sqlite_template  # noqa: F401  (fixtures)
