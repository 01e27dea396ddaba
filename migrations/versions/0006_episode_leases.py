"""Each episode's open leases, kept by the database: episodes.open_leases (its assignment rows in state
"leased", expired ones included) and episodes.open_leases_end (the earliest expiry among them), maintained by
triggers on assignments so that every writer (the queue, gold leases, an admin's SQL) keeps them right.

The queue's candidate search reads them instead of counting each episode's live leases with a subquery: at
1,000 annotators that search walked past about 450 leased episodes a call, a subquery each (1.0 ms of
PostgreSQL's time a label; benchmarks/load_service.py --capacity).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15
"""
import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

# PostgreSQL: the episode row is locked first, then counted in a statement of its own, whose snapshot (read
# committed, a volatile function) therefore sees every lease committed before the lock was granted. The row is
# written only when a value changes.
PG_COUNT = """
CREATE FUNCTION lorel_count_leases(ep integer) RETURNS void LANGUAGE plpgsql AS $$
BEGIN
    PERFORM 1 FROM episodes WHERE id = ep FOR UPDATE;
    UPDATE episodes SET open_leases = c.n, open_leases_end = c.first
    FROM (SELECT count(*) AS n, min(lease_expires_at) AS first FROM assignments
          WHERE episode_id = ep AND state = 'leased') AS c
    WHERE episodes.id = ep
      AND (episodes.open_leases, episodes.open_leases_end) IS DISTINCT FROM (c.n, c.first);
END $$
"""
PG_TRIGGER_FN = """
CREATE FUNCTION lorel_assignments_leases() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF TG_OP = 'DELETE' OR (TG_OP = 'UPDATE' AND OLD.episode_id <> NEW.episode_id) THEN
        PERFORM lorel_count_leases(OLD.episode_id);
    END IF;
    IF TG_OP <> 'DELETE' THEN
        PERFORM lorel_count_leases(NEW.episode_id);
    END IF;
    RETURN NULL;
END $$
"""
PG_TRIGGER = """
CREATE TRIGGER lorel_assignments_leases AFTER INSERT OR DELETE OR UPDATE OF state, lease_expires_at, episode_id
ON assignments FOR EACH ROW EXECUTE FUNCTION lorel_assignments_leases()
"""


def _sqlite_count(row: str) -> str:
    """SQLite: one UPDATE of the episode of NEW or OLD (writers are serialised: BEGIN IMMEDIATE, app.db)."""
    leased = f"FROM assignments WHERE episode_id = {row}.episode_id AND state = 'leased'"
    return (f"UPDATE episodes SET open_leases = (SELECT count(*) {leased}), "
            f"open_leases_end = (SELECT min(lease_expires_at) {leased}) WHERE id = {row}.episode_id;")


SQLITE_TRIGGERS = (
    f"CREATE TRIGGER lorel_leases_insert AFTER INSERT ON assignments BEGIN {_sqlite_count('NEW')} END",
    f"CREATE TRIGGER lorel_leases_update AFTER UPDATE OF state, lease_expires_at, episode_id ON assignments "
    f"BEGIN {_sqlite_count('NEW')} {_sqlite_count('OLD')} END",
    f"CREATE TRIGGER lorel_leases_delete AFTER DELETE ON assignments BEGIN {_sqlite_count('OLD')} END",
)
BACKFILL = """
UPDATE episodes SET
    open_leases = (SELECT count(*) FROM assignments a WHERE a.episode_id = episodes.id AND a.state = 'leased'),
    open_leases_end = (SELECT min(a.lease_expires_at) FROM assignments a
                       WHERE a.episode_id = episodes.id AND a.state = 'leased')
"""


def upgrade() -> None:
    with op.batch_alter_table("episodes") as b:
        b.add_column(sa.Column("open_leases", sa.Integer(), nullable=False, server_default="0"))
        b.add_column(sa.Column("open_leases_end", sa.DateTime(timezone=True), nullable=True))
    if op.get_bind().dialect.name == "postgresql":
        for sql in (PG_COUNT, PG_TRIGGER_FN, PG_TRIGGER):
            op.execute(sql)
    else:
        for sql in SQLITE_TRIGGERS:
            op.execute(sql)
    op.execute(BACKFILL)


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS lorel_assignments_leases ON assignments")
        op.execute("DROP FUNCTION IF EXISTS lorel_assignments_leases()")
        op.execute("DROP FUNCTION IF EXISTS lorel_count_leases(integer)")
    else:
        for name in ("insert", "update", "delete"):
            op.execute(f"DROP TRIGGER IF EXISTS lorel_leases_{name}")
    with op.batch_alter_table("episodes") as b:
        b.drop_column("open_leases_end")
        b.drop_column("open_leases")
