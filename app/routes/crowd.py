"""Crowd platforms: a study link signs platform workers in by their external worker id."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from sqlalchemy.exc import IntegrityError

from ..deps import StoreDep
from ..schemas import CrowdSessionIn, CrowdSessionOut, Message
from ..users import crowd_annotator, issue_token, study_for_key
from .common import user_out

router = APIRouter(prefix="/api/crowd", tags=["annotate"])


@router.post("/session", response_model=CrowdSessionOut, responses={401: {"model": Message}})
def crowd_session(body: CrowdSessionIn, store: StoreDep) -> CrowdSessionOut:
    """Exchange a study key and a worker id (as MTurk / Prolific pass them) for an annotator token."""
    for attempt in range(2):  # two first visits of one worker at once: the loser retries and finds the winner's row
        try:
            with store.writing() as s:
                study = study_for_key(s, body.study)
                if study is None:
                    raise HTTPException(401, "unknown or closed study link")
                a = crowd_annotator(s, study, body.worker_id)
                token = issue_token(s, a, note=f"crowd {body.assignment_id or ''}", study=study)
                return CrowdSessionOut(token=token, user=user_out(a), study=study.name, platform=study.platform,
                                       goal=study.episodes_per_worker)
        except IntegrityError:
            if attempt:
                raise
    raise AssertionError("unreachable")
