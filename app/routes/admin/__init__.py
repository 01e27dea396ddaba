"""Admin API, one module per resource. Every route needs an admin token (401 anonymous, 403 annotator)."""

from fastapi import APIRouter

from . import agreement, annotations, config, datasets, lerobot, qc, stats, studies, users

router = APIRouter()
for _m in (datasets, annotations, stats, agreement, users, studies, config, qc, lerobot):
    router.include_router(_m.router)
