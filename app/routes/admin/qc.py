"""Admin: the reward model checks the crowd (flagged labels), gold episodes and each annotator's agreement
with them, the studies' gold and queue-order options (docs/crowd-checks.md)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import HTTPException, Query
from pydantic import BaseModel, Field
from sqlalchemy import func, select

from ...deps import AdminDep, StoreDep
from ...models import Annotation, Episode, GoldEpisode, Study
from ...schemas import Strict
from .base import ERRORS, Id, OptId, admin_router

router = admin_router()


class ScoredLabel(BaseModel):
    annotation_id: int
    episode_id: int
    episode_key: str
    dataset_id: int
    annotator_id: int
    annotator: str
    instruction: str
    excluded: bool
    own_score: float = Field(description="R(s0, sT, label) on the label's own episode")
    other_max: float = Field(description="the best score of the label on another episode")
    other_mean: float
    others: int
    other_episode_id: int | None = Field(None, description="the episode that fits the label best besides its own")
    higher_elsewhere: int = Field(description="other episodes that score above the label's own")
    flagged: bool
    reasons: list[str]
    frames_url: str = Field(description="the episode's frame sheet (row = camera, column = frame)")
    num_frames: int
    frame_width: int
    frame_height: int
    views: int


class ScoredPage(BaseModel):
    model: str | None = Field(description="the checkpoint the scores come from (app.qc.model_key)")
    total: int = Field(description="scored labels")
    flagged: int = Field(description="of them, flagged at this threshold and margin")
    threshold: float
    margin: float
    items: list[ScoredLabel]


@router.get("/qc/labels", response_model=ScoredPage, responses=ERRORS)
def scored_labels(_: AdminDep, store: StoreDep, dataset_id: OptId = None,
                  model: Annotated[str | None, Query(max_length=200)] = None,
                  threshold: Annotated[float, Query(ge=0, le=1)] = 0.5,
                  margin: Annotated[float, Query(ge=0, le=1)] = 0.3,
                  flagged: bool = True,
                  sort: Literal["own_score", "gap", "other_max", "annotator", "annotation_id"] = "own_score",
                  desc: bool = False,
                  limit: Annotated[int, Query(ge=1, le=500)] = 100,
                  offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0) -> ScoredPage:
    """Labels scored by `lorel qc score`, flagged ones only unless flagged=false. A label is flagged when its own
    score is below the threshold or another episode scores it more than the margin above its own."""
    from ...qc import scored_labels as query

    page = query(store, model=model, dataset_id=dataset_id, threshold=threshold, margin=margin,
                 flagged_only=flagged, sort=sort, descending=desc, limit=limit, offset=offset)
    return ScoredPage(**page, threshold=threshold, margin=margin)


# --- gold -------------------------------------------------------------------------------------------------------

class GoldIn(Strict):
    episode_ids: list[Annotated[int, Field(ge=1, le=2**31 - 1)]] | None = Field(None, min_length=1, max_length=10_000)
    dataset_id: int | None = Field(None, ge=1, le=2**31 - 1, description="with count: draw episodes of it")
    count: int | None = Field(None, ge=1, le=10_000)
    seed: int = Field(0, ge=0, le=2**31 - 1)
    instruction: str | None = Field(None, min_length=1, max_length=1000,
                                    description="the gold label; default: each episode's procedural label")


class GoldRemoveIn(Strict):
    episode_ids: list[Annotated[int, Field(ge=1, le=2**31 - 1)]] = Field(min_length=1, max_length=10_000)


class GoldEpisodeOut(BaseModel):
    episode_id: int
    episode_key: str
    dataset_id: int
    instruction: str
    source: str
    labels: int = Field(description="human labels on it")


class GoldChange(BaseModel):
    added: int
    removed: int
    gold_episodes: int


class AnnotatorGold(BaseModel):
    annotator_id: int
    annotator: str
    platform: str | None
    study_id: int | None
    gold_labels: int
    mean_similarity: float = Field(description="mean cosine of MiniLM embeddings, label vs gold label")
    min_similarity: float
    mean_reward: float | None = Field(description="mean R(s0, sT, label) on gold episodes, where `lorel qc score` "
                                                  "scored them")
    reward_labels: int
    paused: bool


class StudyChecksIn(Strict):
    gold_rate: float | None = Field(None, ge=0, le=1, description="share of a worker's tasks that are gold")
    gold_pause_below: float | None = Field(None, ge=-1, le=1, description="pause below this mean similarity")
    clear_pause: bool = Field(False, description="no pause threshold")
    gold_min_labels: int | None = Field(None, ge=1, le=1000)
    label_order: Literal["default", "informative", "service"] | None = Field(
        None, description="service: follow LOREL_QUEUE_ORDER")


class StudyChecksOut(BaseModel):
    id: int
    gold_rate: float
    gold_pause_below: float | None
    gold_min_labels: int
    label_order: str | None


def _gold_count(s) -> int:
    return s.scalar(select(func.count(GoldEpisode.episode_id)))


@router.get("/gold", response_model=list[GoldEpisodeOut], responses=ERRORS)
def list_gold(_: AdminDep, store: StoreDep) -> list[GoldEpisodeOut]:
    with store.reading() as s:
        counts = dict(s.execute(select(Annotation.episode_id, func.count(Annotation.id))
                                .join(GoldEpisode, GoldEpisode.episode_id == Annotation.episode_id)
                                .where(Annotation.source == "human").group_by(Annotation.episode_id)).all())
        rows = s.execute(select(GoldEpisode, Episode.key, Episode.dataset_id)
                         .join(Episode, Episode.id == GoldEpisode.episode_id).order_by(GoldEpisode.episode_id)).all()
    return [GoldEpisodeOut(episode_id=g.episode_id, episode_key=key, dataset_id=ds, instruction=g.instruction,
                           source=g.source, labels=counts.get(g.episode_id, 0)) for g, key, ds in rows]


@router.post("/gold", response_model=GoldChange, responses={**ERRORS, 422: {"description": "invalid input"}})
def add_gold(body: GoldIn, caller: AdminDep, store: StoreDep) -> GoldChange:
    """Mark episodes as gold (ids, or `count` drawn from a dataset), with their procedural label or the given one."""
    from ...gold import GoldError, add_gold as add, pick_episodes

    if (body.episode_ids is None) == (body.dataset_id is None or body.count is None):
        raise HTTPException(422, "give either episode_ids, or dataset_id and count")
    try:
        with store.writing() as s:
            ids = body.episode_ids or pick_episodes(s, body.dataset_id, body.count, body.seed)
            added = add(s, ids, created_by=caller.user.name, instruction=body.instruction)
            total = _gold_count(s)
    except GoldError as exc:
        raise HTTPException(409 if "have no procedural" in str(exc) or "fewer than" in str(exc) else 404,
                            str(exc)) from exc
    return GoldChange(added=added, removed=0, gold_episodes=total)


@router.post("/gold/remove", response_model=GoldChange, responses=ERRORS)
def remove_gold(body: GoldRemoveIn, _: AdminDep, store: StoreDep) -> GoldChange:
    from ...gold import remove_gold as remove

    with store.writing() as s:
        n = remove(s, body.episode_ids)
        total = _gold_count(s)
    return GoldChange(added=0, removed=n, gold_episodes=total)


@router.get("/gold/annotators", response_model=list[AnnotatorGold], responses=ERRORS)
def gold_agreement(_: AdminDep, store: StoreDep, study_id: OptId = None) -> list[AnnotatorGold]:
    """Each annotator's agreement with the gold labels, lowest first; paused: their study's threshold pauses them."""
    from ...gold import annotator_agreement

    return [AnnotatorGold(**d) for d in annotator_agreement(store, study_id=study_id)]


def _checks_out(st: Study) -> StudyChecksOut:
    return StudyChecksOut(id=st.id, gold_rate=st.gold_rate, gold_pause_below=st.gold_pause_below,
                          gold_min_labels=st.gold_min_labels, label_order=st.label_order)


@router.get("/studies/{study_id}/checks", response_model=StudyChecksOut, responses=ERRORS)
def get_study_checks(study_id: Id, _: AdminDep, store: StoreDep) -> StudyChecksOut:
    with store.reading() as s:
        st = s.get(Study, study_id)
        if st is None:
            raise HTTPException(404, f"no study {study_id}")
        return _checks_out(st)


@router.patch("/studies/{study_id}/checks", response_model=StudyChecksOut, responses=ERRORS)
def study_checks(study_id: Id, body: StudyChecksIn, _: AdminDep, store: StoreDep) -> StudyChecksOut:
    """Set a study's gold rate, pause threshold and queue order (fields left out stay as they are)."""
    with store.writing() as s:
        st = s.get(Study, study_id)
        if st is None:
            raise HTTPException(404, f"no study {study_id}")
        if body.gold_rate is not None:
            st.gold_rate = body.gold_rate
        if body.clear_pause:
            st.gold_pause_below = None
        elif body.gold_pause_below is not None:
            st.gold_pause_below = body.gold_pause_below
        if body.gold_min_labels is not None:
            st.gold_min_labels = body.gold_min_labels
        if body.label_order is not None:
            st.label_order = None if body.label_order == "service" else body.label_order
        s.flush()
        return _checks_out(st)
