"""Crowd identities and label review: study participant caps, per-worker session secrets, token expiry,
normalised label text for the "nothing" filter, exclusions that free their episode's slot, and indexes for
the queue's order (its candidate search stops at the first episode that fits instead of sorting them all).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14
"""
import datetime as dt

import sqlalchemy as sa
from alembic import op

from app.models import UTCDateTime
from app.textnorm import normalise_text

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

# Tokens issued before this revision had no end; they get the default lifetimes that app.settings has now.
USER_TOKEN_DAYS, CROWD_TOKEN_HOURS = 30, 24


def upgrade() -> None:
    with op.batch_alter_table("studies") as b:
        b.add_column(sa.Column("max_participants", sa.Integer(), nullable=False, server_default="100"))
    with op.batch_alter_table("annotators") as b:
        b.add_column(sa.Column("crowd_secret_hash", sa.String(64), nullable=True))
    with op.batch_alter_table("tokens") as b:
        b.add_column(sa.Column("expires_at", UTCDateTime(), nullable=True))
    with op.batch_alter_table("annotations") as b:
        b.add_column(sa.Column("text_norm", sa.Text(), nullable=False, server_default=""))
        b.add_column(sa.Column("slot_freed", sa.Boolean(), nullable=False, server_default=sa.false()))

    op.drop_index("ix_episodes_dataset_id_human_labels", table_name="episodes")
    op.create_index("ix_episodes_human_labels_id", "episodes", ["human_labels", "id"])
    op.create_index("ix_episodes_dataset_id_human_labels_id", "episodes", ["dataset_id", "human_labels", "id"])

    conn = op.get_bind()
    tokens = sa.table("tokens", sa.column("id", sa.Integer()), sa.column("study_id", sa.Integer()),
                      sa.column("created_at", UTCDateTime()), sa.column("expires_at", UTCDateTime()))
    rows = [{"k": tid, "v": created + (dt.timedelta(hours=CROWD_TOKEN_HOURS) if study is not None
                                       else dt.timedelta(days=USER_TOKEN_DAYS))}
            for tid, study, created in conn.execute(sa.select(tokens.c.id, tokens.c.study_id, tokens.c.created_at))]
    if rows:
        conn.execute(tokens.update().where(tokens.c.id == sa.bindparam("k")).values(expires_at=sa.bindparam("v")), rows)
    ann = sa.table("annotations", sa.column("id", sa.Integer()), sa.column("text", sa.Text()),
                   sa.column("text_norm", sa.Text()))
    rows = [{"k": aid, "v": normalise_text(text)} for aid, text in conn.execute(sa.select(ann.c.id, ann.c.text))]
    if rows:
        conn.execute(ann.update().where(ann.c.id == sa.bindparam("k")).values(text_norm=sa.bindparam("v")), rows)


def downgrade() -> None:
    op.drop_index("ix_episodes_dataset_id_human_labels_id", table_name="episodes")
    op.drop_index("ix_episodes_human_labels_id", table_name="episodes")
    op.create_index("ix_episodes_dataset_id_human_labels", "episodes", ["dataset_id", "human_labels"])
    with op.batch_alter_table("annotations") as b:
        b.drop_column("slot_freed")
        b.drop_column("text_norm")
    with op.batch_alter_table("tokens") as b:
        b.drop_column("expires_at")
    with op.batch_alter_table("annotators") as b:
        b.drop_column("crowd_secret_hash")
    with op.batch_alter_table("studies") as b:
        b.drop_column("max_participants")
