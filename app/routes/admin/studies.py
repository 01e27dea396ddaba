"""Admin: crowd studies (MTurk / Prolific links)."""

from __future__ import annotations

from fastapi import HTTPException
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from ...deps import AdminDep, SettingsDep, StoreDep
from ...links import study_link
from ...models import Dataset, Study
from ...schemas import StudyIn, StudyKeyOut, StudyOut
from ...users import UserError, add_study, study_participants
from .base import ERRORS, admin_router

router = admin_router()


def _study_out(s, st: Study) -> StudyOut:
    return StudyOut(id=st.id, name=st.name, platform=st.platform, dataset_id=st.dataset_id,
                    episodes_per_worker=st.episodes_per_worker, max_participants=st.max_participants,
                    participants=study_participants(s, st), completion_code=st.completion_code, active=st.active)


@router.get("/studies", response_model=list[StudyOut], responses=ERRORS)
def list_studies(_: AdminDep, store: StoreDep) -> list[StudyOut]:
    with store.reading() as s:
        return [_study_out(s, st) for st in s.scalars(select(Study).order_by(Study.id))]


@router.post("/studies", response_model=StudyKeyOut, status_code=201, responses=ERRORS)
def create_study(body: StudyIn, _: AdminDep, store: StoreDep, settings: SettingsDep) -> StudyKeyOut:
    try:
        with store.writing() as s:
            if body.dataset_id is not None and s.get(Dataset, body.dataset_id) is None:
                raise HTTPException(404, f"no dataset {body.dataset_id}")
            st, key = add_study(s, body.name, body.platform, dataset_id=body.dataset_id,
                                episodes_per_worker=body.episodes_per_worker, completion_code=body.completion_code,
                                max_participants=body.max_participants)
            out = _study_out(s, st)
    except (UserError, IntegrityError) as exc:
        raise HTTPException(409, str(exc) if isinstance(exc, UserError) else "that study name is taken") from exc
    return StudyKeyOut(study=out, key=key, link=study_link(settings, out.platform, key))
