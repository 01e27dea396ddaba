"""Admin API: datasets and progress, the annotation table with filters and bulk review, statistics,
agreement, users and crowd studies. Every route needs an admin token (401 anonymous, 403 annotator)."""

from __future__ import annotations

import collections
import re
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi import Path as PathParam
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from .. import queue
from ..db import redacted
from ..deps import AdminDep, SettingsDep, StoreDep
from ..export import label_instruction, matches_nothing, nothing_clause
from ..ingest import IngestError, ingest_folder
from ..models import Annotation, Annotator, Dataset, Episode, Review, Study, utcnow
from ..schemas import (AdminAnnotationOut, AdminUserOut, AgreementOut, AnnotationPage,
                       AnnotatorStats, ConfigOut, DatasetIn, DatasetOut, DatasetPatch, IngestIn, IngestOut,
                       InstructionCount, Message, ReviewIn, ReviewOut, ReviewRecord, StudyIn, StudyKeyOut, StudyOut,
                       UserIn, UserTokenOut)
from ..similarity import normalise
from ..users import UserError, add_study, add_user, issue_token, revoke_tokens
from .common import user_out

router = APIRouter(prefix="/api/admin", tags=["admin"])
ERRORS = {401: {"model": Message}, 403: {"model": Message}, 404: {"model": Message}, 409: {"model": Message}}
Id = Annotated[int, PathParam(ge=1, le=2**31 - 1)]
OptId = Annotated[int | None, Query(ge=1, le=2**31 - 1)]


# --- datasets ------------------------------------------------------------------------------------------------

def _dataset_out(s, ds: Dataset, target: int) -> DatasetOut:
    c = queue.episode_counts(s, ds.id, target)
    return DatasetOut(id=ds.id, name=ds.name, description=ds.description, open_for_labelling=ds.open_for_labelling,
                      created_at=ds.created_at, episodes=c["episodes"], complete=c["complete"],
                      live_leases=c["live_leases"], procedural_labels=c["procedural_labels"],
                      by_human_labels=c["by_human_labels"])


@router.get("/datasets", response_model=list[DatasetOut], responses=ERRORS)
def list_datasets(_: AdminDep, store: StoreDep, settings: SettingsDep) -> list[DatasetOut]:
    with store.reading() as s:
        return [_dataset_out(s, ds, settings.annotations_per_episode)
                for ds in s.scalars(select(Dataset).order_by(Dataset.id))]


@router.post("/datasets", response_model=DatasetOut, status_code=201, responses=ERRORS)
def create_dataset(body: DatasetIn, _: AdminDep, store: StoreDep, settings: SettingsDep) -> DatasetOut:
    with store.writing() as s:
        if s.scalar(select(Dataset.id).where(Dataset.name == body.name)) is not None:
            raise HTTPException(409, f"a dataset named {body.name!r} already exists")
        ds = Dataset(name=body.name, description=body.description)
        s.add(ds)
        s.flush()
        return _dataset_out(s, ds, settings.annotations_per_episode)


@router.patch("/datasets/{dataset_id}", response_model=DatasetOut, responses=ERRORS)
def patch_dataset(dataset_id: Id, body: DatasetPatch, _: AdminDep, store: StoreDep,
                  settings: SettingsDep) -> DatasetOut:
    with store.writing() as s:
        ds = s.get(Dataset, dataset_id)
        if ds is None:
            raise HTTPException(404, f"no dataset {dataset_id}")
        ds.open_for_labelling = body.open_for_labelling
        s.flush()
        return _dataset_out(s, ds, settings.annotations_per_episode)


def safe_data_path(data_dir: Path, rel: str) -> Path:
    """A path inside the data dir, or a 422: no absolute paths, no '..', no links out."""
    if "\x00" in rel or rel.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", rel):
        raise HTTPException(422, "the folder must be a path relative to the data dir")
    if any(part == ".." for part in re.split(r"[\\/]", rel)):
        raise HTTPException(422, "the folder may not contain '..'")
    root = data_dir.resolve()
    p = (root / rel).resolve()
    if p != root and root not in p.parents:
        raise HTTPException(422, "the folder must be inside the data dir")
    return p


@router.post("/datasets/{dataset_id}/ingest", response_model=IngestOut, responses=ERRORS)
def ingest(dataset_id: Id, body: IngestIn, _: AdminDep, store: StoreDep, settings: SettingsDep) -> IngestOut:
    """Register the .mcap files of a folder under the data dir (idempotent; bad files are listed, not fatal)."""
    folder = safe_data_path(settings.data_dir, body.folder)
    with store.reading() as s:
        ds = s.get(Dataset, dataset_id)
        if ds is None:
            raise HTTPException(404, f"no dataset {dataset_id}")
    if not folder.is_dir():
        raise HTTPException(422, f"no folder {body.folder!r} in the data dir")
    try:
        rep = ingest_folder(store, folder, dataset=ds.name, procedural_labels=body.procedural_labels, progress=False)
    except IngestError as exc:
        raise HTTPException(422, str(exc)) from exc
    data_root = str(settings.data_dir.resolve())
    return IngestOut(**{**rep.as_dict(), "problems": [p.replace(data_root, "<data>") for p in rep.problems]})


# --- annotations -----------------------------------------------------------------------------------------------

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
def review(body: ReviewIn, caller: AdminDep, store: StoreDep) -> ReviewOut:
    """Exclude or restore annotations, with a reason; every change is kept in the reviews table."""
    ids = sorted(set(body.ids))
    want = body.action == "exclude"
    with store.writing() as s:
        found = {a.id: a for a in s.scalars(select(Annotation).where(Annotation.id.in_(ids)).with_for_update())}
        missing = [i for i in ids if i not in found]
        if missing:
            raise HTTPException(404, f"no annotations {missing[:10]}; nothing was changed")
        changed = 0
        now = utcnow()
        for a in found.values():
            if a.excluded != want:
                a.excluded = want
                s.add(Review(annotation_id=a.id, admin_id=caller.user.id, action=body.action, reason=body.reason,
                             created_at=now))
                changed += 1
    return ReviewOut(action=body.action, changed=changed, unchanged=len(ids) - changed)


@router.get("/annotations/{annotation_id}/reviews", response_model=list[ReviewRecord], responses=ERRORS)
def review_history(annotation_id: Id, _: AdminDep, store: StoreDep) -> list[ReviewRecord]:
    with store.reading() as s:
        if s.get(Annotation, annotation_id) is None:
            raise HTTPException(404, f"no annotation {annotation_id}")
        rows = s.execute(select(Review, Annotator.name).outerjoin(Annotator, Annotator.id == Review.admin_id)
                         .where(Review.annotation_id == annotation_id).order_by(Review.id)).all()
    return [ReviewRecord(id=r.id, annotation_id=r.annotation_id, admin=name, action=r.action, reason=r.reason,
                         created_at=r.created_at) for r, name in rows]


# --- statistics ----------------------------------------------------------------------------------------------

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


@router.get("/agreement", response_model=list[AgreementOut], responses=ERRORS)
def agreement(_: AdminDep, store: StoreDep, dataset_id: OptId = None,
              source: Literal["human", "procedural"] | None = "human",
              limit: Annotated[int, Query(ge=1, le=1000)] = 50) -> list[AgreementOut]:
    """Episodes with two or more kept labels, least similar first (cosine of MiniLM sentence embeddings)."""
    from ..similarity import episode_agreement

    return [AgreementOut(**row) for row in episode_agreement(store, dataset_id=dataset_id, source=source, limit=limit)]


# --- users and studies ---------------------------------------------------------------------------------------

@router.get("/users", response_model=list[AdminUserOut], responses=ERRORS)
def list_users(_: AdminDep, store: StoreDep) -> list[AdminUserOut]:
    with store.reading() as s:
        counts = dict(s.execute(select(Annotation.annotator_id, func.count(Annotation.id))
                                .group_by(Annotation.annotator_id)).all())
        return [AdminUserOut(**user_out(a).model_dump(), active=a.active, labels=counts.get(a.id, 0))
                for a in s.scalars(select(Annotator).order_by(Annotator.id))]


@router.post("/users", response_model=UserTokenOut, status_code=201, responses=ERRORS)
def create_user(body: UserIn, _: AdminDep, store: StoreDep, settings: SettingsDep) -> UserTokenOut:
    try:
        with store.writing() as s:
            a, token = add_user(s, body.name, body.role)
            out = user_out(a)
    except (UserError, IntegrityError) as exc:
        raise HTTPException(409, str(exc) if isinstance(exc, UserError) else "that name is taken") from exc
    return UserTokenOut(user=out, token=token, sign_in_url=sign_in_url(settings, out.role, token))


@router.post("/users/{user_id}/token", response_model=UserTokenOut, responses=ERRORS)
def new_sign_in_link(user_id: Id, _: AdminDep, store: StoreDep, settings: SettingsDep,
                     revoke_old: bool = False) -> UserTokenOut:
    """A fresh sign-in link for a user (tokens are stored hashed, so an old link cannot be shown again)."""
    with store.writing() as s:
        a = s.get(Annotator, user_id)
        if a is None or a.name == "procedural":
            raise HTTPException(404, f"no user {user_id} who can sign in")
        if revoke_old:
            revoke_tokens(s, a)
        token = issue_token(s, a, note="admin link")
        out = user_out(a)
    return UserTokenOut(user=out, token=token, sign_in_url=sign_in_url(settings, out.role, token))


def sign_in_url(settings, role: str, token: str) -> str:
    # The token travels in the URL fragment, which browsers never send to the server or to logs.
    return f"{settings.base_url()}/{'admin' if role == 'admin' else 'annotate'}#token={token}"


def _study_out(st: Study) -> StudyOut:
    return StudyOut(id=st.id, name=st.name, platform=st.platform, dataset_id=st.dataset_id,
                    episodes_per_worker=st.episodes_per_worker, completion_code=st.completion_code, active=st.active)


def study_link(settings, platform: str, key: str) -> str:
    base = f"{settings.base_url()}/annotate?study={key}"
    if platform == "mturk":
        return base  # MTurk appends workerId, assignmentId, hitId, turkSubmitTo to an ExternalQuestion URL
    if platform == "prolific":
        return base + "&PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}"
    return base + "&workerId=WORKER_ID&assignmentId=ASSIGNMENT_ID&returnUrl=RETURN_URL"


@router.get("/studies", response_model=list[StudyOut], responses=ERRORS)
def list_studies(_: AdminDep, store: StoreDep) -> list[StudyOut]:
    with store.reading() as s:
        return [_study_out(st) for st in s.scalars(select(Study).order_by(Study.id))]


@router.post("/studies", response_model=StudyKeyOut, status_code=201, responses=ERRORS)
def create_study(body: StudyIn, _: AdminDep, store: StoreDep, settings: SettingsDep) -> StudyKeyOut:
    try:
        with store.writing() as s:
            if body.dataset_id is not None and s.get(Dataset, body.dataset_id) is None:
                raise HTTPException(404, f"no dataset {body.dataset_id}")
            st, key = add_study(s, body.name, body.platform, dataset_id=body.dataset_id,
                                episodes_per_worker=body.episodes_per_worker, completion_code=body.completion_code)
            out = _study_out(st)
    except (UserError, IntegrityError) as exc:
        raise HTTPException(409, str(exc) if isinstance(exc, UserError) else "that study name is taken") from exc
    return StudyKeyOut(study=out, key=key, link=study_link(settings, out.platform, key))


@router.get("/config", response_model=ConfigOut, responses=ERRORS)
def config(_: AdminDep, settings: SettingsDep) -> ConfigOut:
    return ConfigOut(annotations_per_episode=settings.annotations_per_episode, lease_seconds=settings.lease_seconds,
                     nothing_phrases=settings.nothing_phrases, max_instruction_chars=settings.max_instruction_chars,
                     database=redacted(settings.database_url))

