"""Admin: instruction frequencies and per-annotator statistics."""

from __future__ import annotations

import collections
import statistics
from typing import Annotated, Literal

from fastapi import Query
from sqlalchemy import select

from ...deps import AdminDep, StoreDep
from ...export import label_instruction
from ...models import Annotation, Annotator, Episode
from ...schemas import AnnotatorStats, InstructionCount
from ...similarity import normalise
from .base import ERRORS, OptId, admin_router

router = admin_router()


@router.get("/stats/instructions", response_model=list[InstructionCount], responses=ERRORS)
def top_instructions(_: AdminDep, store: StoreDep, dataset_id: OptId = None,
                     source: Literal["human", "procedural"] | None = None,
                     limit: Annotated[int, Query(ge=1, le=500)] = 25) -> list[InstructionCount]:
    """Most frequent instructions (lower-cased, spacing normalised), excluded labels left out."""
    with store.reading() as s:
        stmt = (select(Annotation.text, Annotation.did_nothing).join(Episode, Episode.id == Annotation.episode_id)
                .where(Annotation.excluded.is_(False)))
        if dataset_id is not None:
            stmt = stmt.where(Episode.dataset_id == dataset_id)
        if source is not None:
            stmt = stmt.where(Annotation.source == source)
        counts = collections.Counter(normalise(label_instruction(t, dn)) for t, dn in s.execute(stmt))
    counts.pop("", None)
    return [InstructionCount(instruction=t, count=c) for t, c in counts.most_common(limit)]


@router.get("/stats/annotators", response_model=list[AnnotatorStats], responses=ERRORS)
def annotator_stats(_: AdminDep, store: StoreDep, dataset_id: OptId = None) -> list[AnnotatorStats]:
    with store.reading() as s:
        stmt = (select(Annotator.id, Annotator.name, Annotator.role, Annotator.platform, Annotation.time_spent_ms,
                       Annotation.did_nothing, Annotation.cant_tell, Annotation.excluded)
                .join(Annotation, Annotation.annotator_id == Annotator.id)
                .join(Episode, Episode.id == Annotation.episode_id))
        if dataset_id is not None:
            stmt = stmt.where(Episode.dataset_id == dataset_id)
        per: dict[int, dict] = {}
        for aid, name, role, platform, ms, dn, ct, ex in s.execute(stmt):
            d = per.setdefault(aid, dict(annotator_id=aid, annotator=name, role=role, platform=platform, labels=0,
                                         did_nothing=0, cant_tell=0, excluded=0, times=[]))
            d["labels"] += 1
            d["did_nothing"] += bool(dn)
            d["cant_tell"] += bool(ct)
            d["excluded"] += bool(ex)
            if ms is not None:
                d["times"].append(ms / 1000)
    out = []
    for d in sorted(per.values(), key=lambda d: -d["labels"]):
        times = d.pop("times")
        out.append(AnnotatorStats(**d, median_time_s=statistics.median(times) if times else None))
    return out


