"""Who am I, and how far along."""

from __future__ import annotations

from fastapi import APIRouter

from .. import queue
from ..deps import CallerDep, SettingsDep, StoreDep
from ..schemas import Message, MeOut
from .common import progress_out, user_out

router = APIRouter(prefix="/api", tags=["annotate"])


@router.get("/me", response_model=MeOut, responses={401: {"model": Message}})
def me(caller: CallerDep, store: StoreDep, settings: SettingsDep) -> MeOut:
    study = caller.study
    with store.reading() as s:
        prog = queue.progress(s, caller.user, target=settings.annotations_per_episode,
                              dataset_id=study.dataset_id if study is not None else None, study=study)
    return MeOut(user=user_out(caller.user), progress=progress_out(prog),
                 annotations_per_episode=settings.annotations_per_episode,
                 max_instruction_chars=settings.max_instruction_chars)
