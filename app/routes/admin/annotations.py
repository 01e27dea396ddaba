"""Admin: the annotation table with filters, bulk review (exclude / restore) and its history."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from fastapi import Depends, HTTPException, Query
from sqlalchemy import func, select

from ... import queue
from ...deps import AdminDep, SettingsDep, StoreDep
from ...textnorm import matches_nothing, nothing_clause
from ...models import Annotation, Annotator, Episode, Review
from ...schemas import AdminAnnotationOut, AnnotationPage, ReviewIn, ReviewOut, ReviewRecord
from .base import ERRORS, Id, OptId, admin_router

router = admin_router()


@dataclass
class AnnotationFilter:
    dataset_id: OptId = None
    flag: Annotated[Literal["any", "none", "did_nothing", "cant_tell"] | None,
                    Query(description="any: did nothing or can't tell; none: neither")] = None
    nothing: Annotated[bool | None, Query(description="text contains (true) / lacks (false) a 'nothing' phrase")] = None
    annotator_id: OptId = None
    q: Annotated[str | None, Query(max_length=200, description="case-insensitive text search")] = None
    excluded: Literal["include", "exclude", "only"] = "include"
    source: Literal["human", "procedural"] | None = None

    def apply(self, stmt, phrases: list[str]):
        if self.dataset_id is not None:
            stmt = stmt.where(Episode.dataset_id == self.dataset_id)
        if self.flag == "any":
            stmt = stmt.where(Annotation.did_nothing.is_(True) | Annotation.cant_tell.is_(True))
        elif self.flag == "none":
            stmt = stmt.where(Annotation.did_nothing.is_(False), Annotation.cant_tell.is_(False))
        elif self.flag == "did_nothing":
            stmt = stmt.where(Annotation.did_nothing.is_(True))
        elif self.flag == "cant_tell":
            stmt = stmt.where(Annotation.cant_tell.is_(True))
        if self.nothing is not None:
            clause = nothing_clause(phrases)
            if clause is None:
                stmt = stmt.where(Annotation.id.is_(None)) if self.nothing else stmt
            else:
                stmt = stmt.where(clause if self.nothing else ~clause)
        if self.annotator_id is not None:
            stmt = stmt.where(Annotation.annotator_id == self.annotator_id)
        if self.q:
            esc = self.q.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
            stmt = stmt.where(Annotation.text.ilike(f"%{esc}%", escape="\\"))
        if self.excluded == "exclude":
            stmt = stmt.where(Annotation.excluded.is_(False))
        elif self.excluded == "only":
            stmt = stmt.where(Annotation.excluded.is_(True))
        if self.source is not None:
            stmt = stmt.where(Annotation.source == self.source)
        return stmt


FilterDep = Annotated[AnnotationFilter, Depends()]


def _base():
    return (select(Annotation, Episode.key, Episode.dataset_id, Annotator.name)
            .join(Episode, Episode.id == Annotation.episode_id).join(Annotator, Annotator.id == Annotation.annotator_id))


@router.get("/annotations", response_model=AnnotationPage, responses=ERRORS)
def list_annotations(f: FilterDep, _: AdminDep, store: StoreDep, settings: SettingsDep,
                     limit: Annotated[int, Query(ge=1, le=500)] = 100,
                     offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0) -> AnnotationPage:
    phrases = settings.nothing_phrases
    with store.reading() as s:
        total = s.scalar(f.apply(select(func.count(Annotation.id)).join(Episode, Episode.id == Annotation.episode_id),
                                 phrases))
        rows = s.execute(f.apply(_base(), phrases).order_by(Annotation.id.desc()).limit(limit).offset(offset)).all()
    items = [AdminAnnotationOut(id=a.id, episode_id=a.episode_id, episode_key=key, dataset_id=ds_id,
                                annotator_id=a.annotator_id, annotator=name, instruction=a.text,
                                did_nothing=a.did_nothing, cant_tell=a.cant_tell,
                                nothing_phrase=matches_nothing(a.text, phrases), source=a.source, excluded=a.excluded,
                                time_spent_ms=a.time_spent_ms, created_at=a.created_at)
             for a, key, ds_id, name in rows]
    return AnnotationPage(total=total, items=items)


@router.get("/annotations/ids", response_model=list[int], responses=ERRORS)
def annotation_ids(f: FilterDep, _: AdminDep, store: StoreDep, settings: SettingsDep) -> list[int]:
    """Ids of every annotation matching the filters (at most 10,000), for bulk review."""
    with store.reading() as s:
        stmt = f.apply(select(Annotation.id).join(Episode, Episode.id == Annotation.episode_id),
                       settings.nothing_phrases)
        return list(s.scalars(stmt.order_by(Annotation.id).limit(10_000)))


@router.post("/annotations/review", response_model=ReviewOut, responses=ERRORS)
def review(body: ReviewIn, caller: AdminDep, store: StoreDep, settings: SettingsDep) -> ReviewOut:
    """Exclude or restore annotations, with a reason; every change is kept in the reviews table.

    An exclusion gives the episode's slot back, so the queue offers it to another annotator, unless
    `free_slot` is false (the label was bad, but the episode has had its share of work)."""
    with store.writing() as s:
        r = queue.review(s, body.ids, action=body.action, free_slot=body.free_slot, admin_id=caller.user.id,
                         reason=body.reason, target=settings.annotations_per_episode)
    return ReviewOut(action=body.action, changed=r.changed, unchanged=r.unchanged, slots_freed=r.slots_freed,
                     slots_retaken=r.slots_retaken)


@router.get("/annotations/{annotation_id}/reviews", response_model=list[ReviewRecord], responses=ERRORS)
def review_history(annotation_id: Id, _: AdminDep, store: StoreDep) -> list[ReviewRecord]:
    with store.reading() as s:
        if s.get(Annotation, annotation_id) is None:
            raise HTTPException(404, f"no annotation {annotation_id}")
        rows = s.execute(select(Review, Annotator.name).outerjoin(Annotator, Annotator.id == Review.admin_id)
                         .where(Review.annotation_id == annotation_id).order_by(Review.id)).all()
    return [ReviewRecord(id=r.id, annotation_id=r.annotation_id, admin=name, action=r.action, reason=r.reason,
                         created_at=r.created_at) for r, name in rows]


