"""A 'planner' role for robot and client programs that call POST /api/plan.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""
import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

NAME = "ck_annotators_role"


def _annotators(expr: str) -> sa.Table:
    """The annotators table as 0001 made it, with the given role check (SQLite copies the table from this)."""
    return sa.Table(
        "annotators", sa.MetaData(),
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("role", sa.String(20), nullable=False),
        sa.Column("external_worker_id", sa.String(200), nullable=True),
        sa.Column("platform", sa.String(20), nullable=True),
        sa.Column("study_id", sa.Integer(), nullable=True),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(expr, name=NAME),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"], name="fk_annotators_study_id_studies",
                                ondelete="SET NULL"),
        sa.PrimaryKeyConstraint("id", name="pk_annotators"),
        sa.UniqueConstraint("name", name="uq_annotators_name"),
        sa.UniqueConstraint("platform", "external_worker_id", name="uq_annotators_platform_external_worker_id"),
    )


def _role_check(roles: tuple[str, ...]) -> None:
    expr = "role IN (" + ", ".join(f"'{r}'" for r in roles) + ")"
    if op.get_bind().dialect.name == "sqlite":
        # SQLite cannot alter a constraint: the table is copied from an explicit definition with the new check.
        with op.batch_alter_table("annotators", recreate="always", copy_from=_annotators(expr)):
            pass
    else:
        # 0001 named it twice over (the naming convention was applied to a full name): drop either spelling.
        for old in (NAME, "ck_annotators_ck_annotators_role"):
            op.execute(f"ALTER TABLE annotators DROP CONSTRAINT IF EXISTS {old}")
        op.create_check_constraint(op.f(NAME), "annotators", expr)


def upgrade() -> None:
    _role_check(("annotator", "admin", "planner"))


def downgrade() -> None:
    op.execute("DELETE FROM annotators WHERE role = 'planner'")
    _role_check(("annotator", "admin"))
