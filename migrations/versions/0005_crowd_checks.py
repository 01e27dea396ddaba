"""The reward model checks the crowd: label scores, gold episodes and their leases, episode priorities for the
informative queue order, and the studies' gold and order options (app.qc, app.gold, app.label_order).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-14
"""
import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    with op.batch_alter_table("studies") as b:
        b.add_column(sa.Column("gold_rate", sa.Float(), nullable=False, server_default="0"))
        b.add_column(sa.Column("gold_pause_below", sa.Float(), nullable=True))
        b.add_column(sa.Column("gold_min_labels", sa.Integer(), nullable=False, server_default="3"))
        b.add_column(sa.Column("label_order", sa.String(20), nullable=True))
    op.create_table(
        "label_scores",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("annotation_id", sa.Integer(), nullable=False),
        sa.Column("model", sa.String(200), nullable=False),
        sa.Column("own_score", sa.Float(), nullable=False),
        sa.Column("other_max", sa.Float(), nullable=False),
        sa.Column("other_mean", sa.Float(), nullable=False),
        sa.Column("others", sa.Integer(), nullable=False),
        sa.Column("other_episode_id", sa.Integer(), nullable=True),
        sa.Column("higher_elsewhere", sa.Integer(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.ForeignKeyConstraint(["annotation_id"], ["annotations.id"], ondelete="CASCADE",
                                name="fk_label_scores_annotation_id_annotations"),
        sa.ForeignKeyConstraint(["other_episode_id"], ["episodes.id"], ondelete="SET NULL",
                                name="fk_label_scores_other_episode_id_episodes"),
        sa.PrimaryKeyConstraint("id", name="pk_label_scores"),
        sa.UniqueConstraint("annotation_id", "model", name="uq_label_scores_annotation_id_model"),
    )
    op.create_index("ix_label_scores_annotation_id", "label_scores", ["annotation_id"])
    op.create_table(
        "gold_episodes",
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("instruction", sa.Text(), nullable=False),
        sa.Column("source", sa.String(20), nullable=False),
        sa.Column("created_by", sa.String(200), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.CheckConstraint("source IN ('procedural', 'admin')", name="ck_gold_episodes_source"),
        sa.ForeignKeyConstraint(["episode_id"], ["episodes.id"], ondelete="CASCADE",
                                name="fk_gold_episodes_episode_id_episodes"),
        sa.PrimaryKeyConstraint("episode_id", name="pk_gold_episodes"),
    )
    op.create_table(
        "gold_assignments",
        sa.Column("assignment_id", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["assignment_id"], ["assignments.id"], ondelete="CASCADE",
                                name="fk_gold_assignments_assignment_id_assignments"),
        sa.PrimaryKeyConstraint("assignment_id", name="pk_gold_assignments"),
    )
    op.create_table(
        "episode_priorities",
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("priority", sa.Float(), nullable=False),
        sa.Column("reason", sa.String(200), nullable=False),
        sa.Column("method", sa.String(200), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.ForeignKeyConstraint(["episode_id"], ["episodes.id"], ondelete="CASCADE",
                                name="fk_episode_priorities_episode_id_episodes"),
        sa.PrimaryKeyConstraint("episode_id", name="pk_episode_priorities"),
    )
    op.create_index("ix_episode_priorities_priority", "episode_priorities", ["priority"])


def downgrade() -> None:
    op.drop_index("ix_episode_priorities_priority", table_name="episode_priorities")
    op.drop_table("episode_priorities")
    op.drop_table("gold_assignments")
    op.drop_table("gold_episodes")
    op.drop_index("ix_label_scores_annotation_id", table_name="label_scores")
    op.drop_table("label_scores")
    with op.batch_alter_table("studies") as b:
        b.drop_column("label_order")
        b.drop_column("gold_min_labels")
        b.drop_column("gold_pause_below")
        b.drop_column("gold_rate")
