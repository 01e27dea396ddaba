"""Admin: a recorded export as a LeRobot v3 dataset (lorel.data.lerobot), beside its snapshot."""

from __future__ import annotations

from fastapi import HTTPException
from pydantic import BaseModel, ConfigDict

from ...deps import AdminDep, StoreDep
from .base import ERRORS, Id, admin_router

router = admin_router()


class LeRobotOut(BaseModel):
    model_config = ConfigDict(extra="allow")  # export_lerobot's counts (episodes, frames, tasks, ...) pass through

    export_id: int
    out: str
    created: bool


@router.post("/exports/{export_id}/lerobot", response_model=LeRobotOut, responses=ERRORS)
def export_lerobot(export_id: Id, _: AdminDep, store: StoreDep, keep_flagged: bool = False) -> LeRobotOut:
    """Write the export's LeRobot dataset (each kept label's instruction as its episode's task; "did nothing" /
    "can't tell" labels left out unless keep_flagged); an export that has one already returns it."""
    from ...export import ExportError, lerobot_of_export

    try:
        return LeRobotOut(**lerobot_of_export(store, export_id, keep_flagged=keep_flagged))
    except LookupError as exc:
        raise HTTPException(404, str(exc)) from exc
    except ExportError as exc:
        raise HTTPException(409, str(exc)) from exc
