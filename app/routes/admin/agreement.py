"""Admin: agreement between the labels of one episode (least similar first)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import Query

from ...deps import AdminDep, StoreDep
from ...schemas import AgreementOut
from .base import ERRORS, OptId, admin_router

router = admin_router()


@router.get("/agreement", response_model=list[AgreementOut], responses=ERRORS)
def agreement(_: AdminDep, store: StoreDep, dataset_id: OptId = None,
              source: Literal["human", "procedural"] | None = "human",
              limit: Annotated[int, Query(ge=1, le=1000)] = 50) -> list[AgreementOut]:
    """Episodes with two or more kept labels, least similar first (cosine of MiniLM sentence embeddings)."""
    from ...similarity import episode_agreement

    return [AgreementOut(**row) for row in episode_agreement(store, dataset_id=dataset_id, source=source, limit=limit)]
