"""Admin: agreement between the labels of one episode (least similar first)."""

from __future__ import annotations

import collections
from typing import Annotated, Literal

from fastapi import Query
from sqlalchemy import select

from ...deps import AdminDep, StoreDep
from ...models import Annotation, Annotator, Episode
from ...schemas import AgreementLabel, AgreementOut
from .base import ERRORS, OptId, admin_router, normalise

router = admin_router()


@router.get("/agreement", response_model=list[AgreementOut], responses=ERRORS)
def agreement(_: AdminDep, store: StoreDep, dataset_id: OptId = None,
              source: Literal["human", "procedural"] | None = "human",
              limit: Annotated[int, Query(ge=1, le=1000)] = 50) -> list[AgreementOut]:
    """Episodes with two or more kept labels, least similar first (cosine of MiniLM sentence embeddings)."""
    from ...similarity import embed

    with store.reading() as s:
        stmt = (select(Annotation, Episode.key, Annotator.name).join(Episode, Episode.id == Annotation.episode_id)
                .join(Annotator, Annotator.id == Annotation.annotator_id).where(Annotation.excluded.is_(False)))
        if dataset_id is not None:
            stmt = stmt.where(Episode.dataset_id == dataset_id)
        if source is not None:
            stmt = stmt.where(Annotation.source == source)
        by_ep: dict[int, list] = collections.defaultdict(list)
        keys = {}
        for a, key, name in s.execute(stmt.order_by(Annotation.episode_id, Annotation.id)):
            by_ep[a.episode_id].append((a, name))
            keys[a.episode_id] = key
    groups = {e: labels for e, labels in by_ep.items() if len(labels) >= 2}
    if not groups:
        return []

    def as_text(a: Annotation) -> str:  # flags are part of what an annotator said
        if a.did_nothing and not a.text.strip():
            return "the robot did nothing"
        if a.cant_tell and not a.text.strip():
            return "I can't tell what the robot did"
        return normalise(a.text)

    texts = sorted({as_text(a) for labels in groups.values() for a, _ in labels})
    vec = dict(zip(texts, embed(texts)))
    scored = []
    for e, labels in groups.items():
        v = [vec[as_text(a)] for a, _ in labels]
        sims = [float(v[i] @ v[j]) for i in range(len(v)) for j in range(i + 1, len(v))]
        scored.append((sum(sims) / len(sims), e))
    scored.sort()
    return [AgreementOut(episode_id=e, episode_key=keys[e], similarity=round(sim, 4),
                         labels=[AgreementLabel(annotation_id=a.id, annotator=name, instruction=a.text,
                                                did_nothing=a.did_nothing, cant_tell=a.cant_tell)
                                 for a, name in groups[e]])
            for sim, e in scored[:limit]]


