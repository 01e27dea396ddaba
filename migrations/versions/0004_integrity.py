"""Data integrity: one episode per file content in a dataset, per-deployment secrets, cached text embeddings.

Duplicates already in a store (the same file ingested twice under two names) cannot simply be deleted:
they may carry labels that crowd workers were paid for. Each extra copy moves, with its labels and
assignments, into a closed dataset ``<name>~dup-0004`` (a third copy into ``~dup-0004-2``, and so on), so
the original dataset keeps one episode per file and nothing stored is lost. See docs/service-integrity.md.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-14
"""
import datetime as dt
from collections import defaultdict

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)
UNIQUE = "ix_episodes_dataset_id_content_hash"


def _separate_duplicates() -> None:
    conn = op.get_bind()
    rows = conn.execute(sa.text("SELECT id, dataset_id, content_hash FROM episodes ORDER BY id")).all()
    groups: dict[tuple, list[int]] = defaultdict(list)
    for eid, ds, digest in rows:
        groups[(ds, digest)].append(eid)
    moves: dict[tuple[int, int], list[int]] = defaultdict(list)  # (dataset, copy number) -> episode ids
    for (ds, _), ids in groups.items():
        for k, eid in enumerate(ids[1:], start=1):
            moves[(ds, k)].append(eid)
    if not moves:
        return
    names = dict(conn.execute(sa.text("SELECT id, name FROM datasets")).all())
    now = dt.datetime.now(dt.timezone.utc)
    if conn.dialect.name == "sqlite":
        now = now.replace(tzinfo=None)  # stored naive UTC, as app.models.UTCDateTime does
    for (ds, k), ids in sorted(moves.items()):
        suffix = "~dup-0004" + ("" if k == 1 else f"-{k}")
        name = names[ds][:100 - len(suffix)] + suffix
        conn.execute(sa.text("INSERT INTO datasets (name, description, source_dir, open_for_labelling, created_at) "
                             "VALUES (:n, :d, NULL, :o, :c)"),
                     dict(n=name, o=False, c=now,
                          d=f"copies of files already in dataset {names[ds]!r} (migration 0004 moved them here "
                            f"with their labels; see docs/service-integrity.md)"))
        new_id = conn.execute(sa.text("SELECT id FROM datasets WHERE name = :n"), dict(n=name)).scalar_one()
        for i in range(0, len(ids), 500):
            conn.execute(sa.text("UPDATE episodes SET dataset_id = :d WHERE id IN :ids")
                         .bindparams(sa.bindparam("ids", expanding=True)), dict(d=new_id, ids=ids[i:i + 500]))


def upgrade() -> None:
    _separate_duplicates()
    op.create_index(UNIQUE, "episodes", ["dataset_id", "content_hash"], unique=True)
    op.create_table(
        "service_secrets",
        sa.Column("name", sa.String(50), nullable=False),
        sa.Column("value", sa.String(128), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("name", name="pk_service_secrets"),
    )
    op.create_table(
        "text_embeddings",
        sa.Column("model", sa.String(200), nullable=False),
        sa.Column("text_sha256", sa.String(64), nullable=False),
        sa.Column("dim", sa.Integer(), nullable=False),
        sa.Column("vec", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("model", "text_sha256", name="pk_text_embeddings"),
    )


def downgrade() -> None:
    # Separated copies stay in their ~dup-0004 datasets: moving them back would re-create the duplicates.
    op.drop_table("text_embeddings")
    op.drop_table("service_secrets")
    op.drop_index(UNIQUE, table_name="episodes")
