"""Initial store: datasets, episodes, annotators, tokens, studies, assignments, annotations, reviews, exports.

Revision ID: 0001
Revises:
Create Date: 2025-12-13
"""
import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "datasets",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("description", sa.Text(), nullable=False),
        sa.Column("source_dir", sa.Text(), nullable=True),
        sa.Column("open_for_labelling", sa.Boolean(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_datasets"),
        sa.UniqueConstraint("name", name="uq_datasets_name"),
    )
    op.create_table(
        "episodes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.Column("key", sa.String(200), nullable=False),
        sa.Column("path", sa.Text(), nullable=False),
        sa.Column("cameras", sa.JSON(), nullable=False),
        sa.Column("num_frames", sa.Integer(), nullable=False),
        sa.Column("num_steps", sa.Integer(), nullable=False),
        sa.Column("fps", sa.Float(), nullable=False),
        sa.Column("frame_height", sa.Integer(), nullable=False),
        sa.Column("frame_width", sa.Integer(), nullable=False),
        sa.Column("source", sa.String(50), nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.Column("meta", sa.JSON(), nullable=False),
        sa.Column("human_labels", sa.Integer(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.ForeignKeyConstraint(["dataset_id"], ["datasets.id"], name="fk_episodes_dataset_id_datasets",
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_episodes"),
        sa.UniqueConstraint("dataset_id", "key", name="uq_episodes_dataset_id_key"),
    )
    op.create_index("ix_episodes_content_hash", "episodes", ["content_hash"])
    op.create_index("ix_episodes_dataset_id_human_labels", "episodes", ["dataset_id", "human_labels"])

    op.create_table(
        "studies",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("platform", sa.String(20), nullable=False),
        sa.Column("key_hash", sa.String(64), nullable=False),
        sa.Column("dataset_id", sa.Integer(), nullable=True),
        sa.Column("episodes_per_worker", sa.Integer(), nullable=False),
        sa.Column("completion_code", sa.String(100), nullable=False),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.CheckConstraint("platform IN ('mturk', 'prolific', 'other')", name="ck_studies_platform"),
        sa.ForeignKeyConstraint(["dataset_id"], ["datasets.id"], name="fk_studies_dataset_id_datasets",
                                ondelete="SET NULL"),
        sa.PrimaryKeyConstraint("id", name="pk_studies"),
        sa.UniqueConstraint("key_hash", name="uq_studies_key_hash"),
        sa.UniqueConstraint("name", name="uq_studies_name"),
    )
    op.create_table(
        "annotators",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("role", sa.String(20), nullable=False),
        sa.Column("external_worker_id", sa.String(200), nullable=True),
        sa.Column("platform", sa.String(20), nullable=True),
        sa.Column("study_id", sa.Integer(), nullable=True),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.CheckConstraint("role IN ('annotator', 'admin')", name="ck_annotators_role"),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"], name="fk_annotators_study_id_studies",
                                ondelete="SET NULL"),
        sa.PrimaryKeyConstraint("id", name="pk_annotators"),
        sa.UniqueConstraint("name", name="uq_annotators_name"),
        sa.UniqueConstraint("platform", "external_worker_id", name="uq_annotators_platform_external_worker_id"),
    )
    op.create_table(
        "tokens",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("annotator_id", sa.Integer(), nullable=False),
        sa.Column("token_hash", sa.String(64), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=True),
        sa.Column("note", sa.String(200), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("revoked_at", TS, nullable=True),
        sa.ForeignKeyConstraint(["annotator_id"], ["annotators.id"], name="fk_tokens_annotator_id_annotators",
                                ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"], name="fk_tokens_study_id_studies", ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_tokens"),
        sa.UniqueConstraint("token_hash", name="uq_tokens_token_hash"),
    )
    op.create_index("ix_tokens_annotator_id", "tokens", ["annotator_id"])

    op.create_table(
        "assignments",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("annotator_id", sa.Integer(), nullable=False),
        sa.Column("state", sa.String(20), nullable=False),
        sa.Column("leased_at", TS, nullable=False),
        sa.Column("lease_expires_at", TS, nullable=False),
        sa.Column("submitted_at", TS, nullable=True),
        sa.Column("study_id", sa.Integer(), nullable=True),
        sa.Column("external_assignment_id", sa.String(200), nullable=True),
        sa.CheckConstraint("state IN ('leased', 'submitted', 'released')", name="ck_assignments_state"),
        sa.ForeignKeyConstraint(["annotator_id"], ["annotators.id"],
                                name="fk_assignments_annotator_id_annotators", ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["episode_id"], ["episodes.id"], name="fk_assignments_episode_id_episodes",
                                ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"], name="fk_assignments_study_id_studies",
                                ondelete="SET NULL"),
        sa.PrimaryKeyConstraint("id", name="pk_assignments"),
        sa.UniqueConstraint("episode_id", "annotator_id", name="uq_assignments_episode_id_annotator_id"),
    )
    op.create_index("ix_assignments_annotator_id_state", "assignments", ["annotator_id", "state"])
    op.create_index("ix_assignments_episode_id_state", "assignments", ["episode_id", "state"])

    op.create_table(
        "annotations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("annotator_id", sa.Integer(), nullable=False),
        sa.Column("assignment_id", sa.Integer(), nullable=True),
        sa.Column("text", sa.Text(), nullable=False),
        sa.Column("did_nothing", sa.Boolean(), nullable=False),
        sa.Column("cant_tell", sa.Boolean(), nullable=False),
        sa.Column("source", sa.String(20), nullable=False),
        sa.Column("time_spent_ms", sa.Integer(), nullable=True),
        sa.Column("excluded", sa.Boolean(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.CheckConstraint("source IN ('human', 'procedural')", name="ck_annotations_source"),
        sa.ForeignKeyConstraint(["annotator_id"], ["annotators.id"],
                                name="fk_annotations_annotator_id_annotators", ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["assignment_id"], ["assignments.id"],
                                name="fk_annotations_assignment_id_assignments", ondelete="SET NULL"),
        sa.ForeignKeyConstraint(["episode_id"], ["episodes.id"], name="fk_annotations_episode_id_episodes",
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_annotations"),
        sa.UniqueConstraint("assignment_id", name="uq_annotations_assignment_id"),
        sa.UniqueConstraint("episode_id", "annotator_id", name="uq_annotations_episode_id_annotator_id"),
    )
    op.create_index("ix_annotations_annotator_id", "annotations", ["annotator_id"])
    op.create_index("ix_annotations_episode_id", "annotations", ["episode_id"])
    op.create_index("ix_annotations_excluded", "annotations", ["excluded"])

    op.create_table(
        "reviews",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("annotation_id", sa.Integer(), nullable=False),
        sa.Column("admin_id", sa.Integer(), nullable=True),
        sa.Column("action", sa.String(20), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.CheckConstraint("action IN ('exclude', 'restore')", name="ck_reviews_action"),
        sa.ForeignKeyConstraint(["admin_id"], ["annotators.id"], name="fk_reviews_admin_id_annotators",
                                ondelete="SET NULL"),
        sa.ForeignKeyConstraint(["annotation_id"], ["annotations.id"],
                                name="fk_reviews_annotation_id_annotations", ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_reviews"),
    )
    op.create_index("ix_reviews_annotation_id", "reviews", ["annotation_id"])

    op.create_table(
        "exports",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.Column("created_by_id", sa.Integer(), nullable=True),
        sa.Column("created_by", sa.String(200), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("path", sa.Text(), nullable=False),
        sa.Column("filters", sa.JSON(), nullable=False),
        sa.Column("counts", sa.JSON(), nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.ForeignKeyConstraint(["created_by_id"], ["annotators.id"], name="fk_exports_created_by_id_annotators",
                                ondelete="SET NULL"),
        sa.ForeignKeyConstraint(["dataset_id"], ["datasets.id"], name="fk_exports_dataset_id_datasets",
                                ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name="pk_exports"),
    )
    op.create_index("ix_exports_dataset_id", "exports", ["dataset_id"])


def downgrade() -> None:
    for table in ("exports", "reviews", "annotations", "assignments", "tokens", "annotators", "studies",
                  "episodes", "datasets"):
        op.drop_table(table)
