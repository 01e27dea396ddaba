"""SQLAlchemy models of the store. Alembic revisions in migrations/ must match these (a test checks)."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import (JSON, Boolean, CheckConstraint, DateTime, Float, ForeignKey, Index, Integer, LargeBinary,
                        MetaData, String, Text, TypeDecorator, UniqueConstraint, false)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from .textnorm import normalise_text

ROLES = ("annotator", "admin", "planner")  # planner: robot/plan clients, POST /api/plan only
SOURCES = ("human", "procedural")
ASSIGNMENT_STATES = ("leased", "submitted", "released")
REVIEW_ACTIONS = ("exclude", "restore")
PLATFORMS = ("mturk", "prolific", "other")
PROCEDURAL_ANNOTATOR = "procedural"
GOLD_SOURCES = ("procedural", "admin")
LABEL_ORDERS = ("default", "informative")


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(TypeDecorator):
    """Aware UTC datetimes on every backend (SQLite keeps no zone, so it is stored naive UTC and re-attached)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        value = value.astimezone(dt.timezone.utc)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=dt.timezone.utc) if value.tzinfo is None else value.astimezone(dt.timezone.utc)


def _one_of(column: str, values) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention={
        "ix": "ix_%(table_name)s_%(column_0_N_name)s",
        "uq": "uq_%(table_name)s_%(column_0_N_name)s",
        "ck": "ck_%(table_name)s_%(constraint_name)s",
        "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
        "pk": "pk_%(table_name)s",
    })


class Dataset(Base):
    __tablename__ = "datasets"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    source_dir: Mapped[str | None] = mapped_column(Text)
    open_for_labelling: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class Episode(Base):
    __tablename__ = "episodes"
    # The queue's candidate search walks episodes in its order (most labels first, then newest) and stops at
    # the first that fits; these indexes, read backwards, give it that order over all datasets or within one.
    __table_args__ = (UniqueConstraint("dataset_id", "key"), Index(None, "human_labels", "id"),
                      Index(None, "dataset_id", "human_labels", "id"),
                      # one episode per file content in a dataset (docs/service-integrity.md)
                      Index(None, "dataset_id", "content_hash", unique=True))
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(String(200))  # file stem, e.g. ep_00001000
    path: Mapped[str] = mapped_column(Text)  # absolute path of the MCAP file
    cameras: Mapped[list] = mapped_column(JSON)
    num_frames: Mapped[int] = mapped_column(Integer)
    num_steps: Mapped[int] = mapped_column(Integer)
    fps: Mapped[float] = mapped_column(Float)
    frame_height: Mapped[int] = mapped_column(Integer)
    frame_width: Mapped[int] = mapped_column(Integer)
    source: Mapped[str] = mapped_column(String(50), default="")
    content_hash: Mapped[str] = mapped_column(String(64), index=True)
    meta: Mapped[dict] = mapped_column(JSON, default=dict)
    # Human annotations holding a slot (submitted, minus exclusions that freed theirs); only changed while
    # the episode row is locked (see app.queue).
    human_labels: Mapped[int] = mapped_column(Integer, default=0)
    # The episode's assignment rows in state "leased" (expired ones too) and the earliest expiry among them,
    # kept by the database itself (triggers on assignments, migration 0006), whoever writes the rows. The
    # queue's candidate search reads them instead of counting each episode's live leases (app.queue): while
    # open_leases_end lies ahead every counted lease is live.
    open_leases: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    open_leases_end: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)

    dataset: Mapped[Dataset] = relationship()


class Study(Base):
    """A crowd campaign: its key lets platform workers sign in with their external worker id."""

    __tablename__ = "studies"
    __table_args__ = (CheckConstraint(_one_of("platform", PLATFORMS), name="platform"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    platform: Mapped[str] = mapped_column(String(20))
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    dataset_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id", ondelete="SET NULL"))
    episodes_per_worker: Mapped[int] = mapped_column(Integer, default=10)
    completion_code: Mapped[str] = mapped_column(String(100))
    # New worker ids beyond this many are refused (docs/service.md: what a study link trusts).
    max_participants: Mapped[int] = mapped_column(Integer, default=100, server_default="100")
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    # Gold episodes (app.gold): the share of a worker's tasks that are gold, and the mean gold agreement below
    # which a worker with at least gold_min_labels gold labels is paused (None: never paused).
    gold_rate: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    gold_pause_below: Mapped[float | None] = mapped_column(Float)
    gold_min_labels: Mapped[int] = mapped_column(Integer, default=3, server_default="3")
    # None: the service's LOREL_QUEUE_ORDER; "informative": app.label_order's priorities first
    label_order: Mapped[str | None] = mapped_column(String(20))
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class Annotator(Base):
    __tablename__ = "annotators"
    __table_args__ = (CheckConstraint(_one_of("role", ROLES), name="role"),
                      UniqueConstraint("platform", "external_worker_id"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    role: Mapped[str] = mapped_column(String(20), default="annotator")
    external_worker_id: Mapped[str | None] = mapped_column(String(200))
    platform: Mapped[str | None] = mapped_column(String(20))
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"))
    # Crowd workers: hash of the secret their browser got at the first visit; later sessions must show it.
    crowd_secret_hash: Mapped[str | None] = mapped_column(String(64))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class Token(Base):
    """Sign-in tokens, stored as SHA-256 hashes; an annotator may hold several (link, crowd session)."""

    __tablename__ = "tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))  # crowd session
    note: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    expires_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)  # None: never (set at issue, see app.users)

    annotator: Mapped[Annotator] = relationship()


class Assignment(Base):
    """One (episode, annotator) pair ever: an expired lease is re-used if the same pair comes round again."""

    __tablename__ = "assignments"
    __table_args__ = (CheckConstraint(_one_of("state", ASSIGNMENT_STATES), name="state"),
                      UniqueConstraint("episode_id", "annotator_id"),
                      Index(None, "annotator_id", "state"),
                      Index(None, "episode_id", "state"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"))
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"))
    state: Mapped[str] = mapped_column(String(20), default="leased")
    leased_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)
    lease_expires_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)
    submitted_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime)
    study_id: Mapped[int | None] = mapped_column(ForeignKey("studies.id", ondelete="SET NULL"))
    external_assignment_id: Mapped[str | None] = mapped_column(String(200))

    episode: Mapped[Episode] = relationship()


class Annotation(Base):
    __tablename__ = "annotations"
    __table_args__ = (CheckConstraint(_one_of("source", SOURCES), name="source"),
                      UniqueConstraint("episode_id", "annotator_id"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), index=True)
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), index=True)
    assignment_id: Mapped[int | None] = mapped_column(ForeignKey("assignments.id", ondelete="SET NULL"),
                                                      unique=True)
    text: Mapped[str] = mapped_column(Text)  # exactly as typed
    # What the "nothing" filter matches (app.textnorm); filled from text on insert.
    text_norm: Mapped[str] = mapped_column(Text, server_default="", default=lambda ctx: normalise_text(
        ctx.get_current_parameters()["text"]))
    did_nothing: Mapped[bool] = mapped_column(Boolean, default=False)
    cant_tell: Mapped[bool] = mapped_column(Boolean, default=False)
    source: Mapped[str] = mapped_column(String(20), default="human")
    time_spent_ms: Mapped[int | None] = mapped_column(Integer)
    excluded: Mapped[bool] = mapped_column(Boolean, default=False, index=True)  # current state; history in reviews
    # An exclusion that gave the episode's slot back (episodes.human_labels no longer counts this label).
    slot_freed: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)

    episode: Mapped[Episode] = relationship()
    annotator: Mapped[Annotator] = relationship()


class Review(Base):
    """Who excluded or restored an annotation, when and why; the latest row decides annotations.excluded."""

    __tablename__ = "reviews"
    __table_args__ = (CheckConstraint(_one_of("action", REVIEW_ACTIONS), name="action"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    annotation_id: Mapped[int] = mapped_column(ForeignKey("annotations.id", ondelete="CASCADE"), index=True)
    admin_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id", ondelete="SET NULL"))
    action: Mapped[str] = mapped_column(String(20))
    reason: Mapped[str] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class Export(Base):
    __tablename__ = "exports"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id", ondelete="CASCADE"), index=True)
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id", ondelete="SET NULL"))
    created_by: Mapped[str] = mapped_column(String(200))  # admin name, or "cli:<os user>"
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
    path: Mapped[str] = mapped_column(Text)
    filters: Mapped[dict] = mapped_column(JSON)
    counts: Mapped[dict] = mapped_column(JSON)
    content_hash: Mapped[str] = mapped_column(String(64))


class ServiceSecret(Base):
    """Per-deployment secrets made on first use, e.g. the key of the pseudonymous annotator ids in exports."""

    __tablename__ = "service_secrets"
    name: Mapped[str] = mapped_column(String(50), primary_key=True)
    value: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class TextEmbedding(Base):
    """Sentence embeddings of label texts for the agreement view, per text encoder (model key) and text hash."""

    __tablename__ = "text_embeddings"
    model: Mapped[str] = mapped_column(String(200), primary_key=True)
    text_sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    dim: Mapped[int] = mapped_column(Integer)
    vec: Mapped[bytes] = mapped_column(LargeBinary)  # float32, unit length
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class LabelScore(Base):
    """The reward model's view of one label (app.qc): R(s0, sT, label) on its own episode and on K others."""

    __tablename__ = "label_scores"
    __table_args__ = (UniqueConstraint("annotation_id", "model"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    annotation_id: Mapped[int] = mapped_column(ForeignKey("annotations.id", ondelete="CASCADE"), index=True)
    model: Mapped[str] = mapped_column(String(200))  # app.qc.model_key of the checkpoint
    own_score: Mapped[float] = mapped_column(Float)
    other_max: Mapped[float] = mapped_column(Float)
    other_mean: Mapped[float] = mapped_column(Float)
    others: Mapped[int] = mapped_column(Integer)  # episodes scored besides its own
    other_episode_id: Mapped[int | None] = mapped_column(ForeignKey("episodes.id", ondelete="SET NULL"))
    higher_elsewhere: Mapped[int] = mapped_column(Integer)  # of the others, how many scored above own
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class GoldEpisode(Base):
    """An episode whose label is known; crowd workers get it like any other (app.gold)."""

    __tablename__ = "gold_episodes"
    __table_args__ = (CheckConstraint(_one_of("source", GOLD_SOURCES), name="source"),)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True)
    instruction: Mapped[str] = mapped_column(Text)
    source: Mapped[str] = mapped_column(String(20))
    created_by: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)


class GoldAssignment(Base):
    """Leases handed out by the gold path: their submit takes no slot of the episode (app.gold)."""

    __tablename__ = "gold_assignments"
    assignment_id: Mapped[int] = mapped_column(ForeignKey("assignments.id", ondelete="CASCADE"), primary_key=True)


class EpisodePriority(Base):
    """How much an episode's label is expected to teach the reward (app.label_order); higher is served first."""

    __tablename__ = "episode_priorities"
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True)
    priority: Mapped[float] = mapped_column(Float, index=True)
    reason: Mapped[str] = mapped_column(String(200), default="")
    method: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=utcnow)
