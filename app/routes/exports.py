"""Export a dataset to a snapshot (admin), and the record of past exports."""

from __future__ import annotations

import datetime as dt

from fastapi import APIRouter, HTTPException
from sqlalchemy import select

from ..deps import AdminDep, SettingsDep, StoreDep
from ..export import ExportError, export_dataset, reconcile_exports
from ..models import Dataset, Export
from ..schemas import ExportIn, ExportOut, Message

router = APIRouter(prefix="/api/admin/exports", tags=["admin"])
ERRORS = {401: {"model": Message}, 403: {"model": Message}, 404: {"model": Message}, 409: {"model": Message}}


def _out(e: Export) -> ExportOut:
    return ExportOut(id=e.id, dataset_id=e.dataset_id, created_by=e.created_by, created_at=e.created_at, path=e.path,
                     filters=e.filters, counts=e.counts, content_hash=e.content_hash)


@router.get("", response_model=list[ExportOut], responses=ERRORS)
def list_exports(_: AdminDep, store: StoreDep) -> list[ExportOut]:
    reconcile_exports(store)  # a snapshot whose writer died before recording it is listed, not lost
    with store.reading() as s:
        return [_out(e) for e in s.scalars(select(Export).order_by(Export.id.desc()))]


@router.post("", response_model=ExportOut, status_code=201, responses=ERRORS)
def create_export(body: ExportIn, caller: AdminDep, store: StoreDep, settings: SettingsDep) -> ExportOut:
    """Write a snapshot of the dataset with the filters applied under the data dir's exports/ folder."""
    with store.reading() as s:
        ds = s.get(Dataset, body.dataset_id)
        if ds is None:
            raise HTTPException(404, f"no dataset {body.dataset_id}")
    name = body.name or f"{ds.name}-{dt.datetime.now(dt.timezone.utc):%Y%m%dT%H%M%S%f}"
    out = settings.exports_dir / name
    if out.exists():
        raise HTTPException(409, f"an export named {name!r} already exists; choose another name")
    try:
        rec = export_dataset(store, ds.id, out, body.filters, created_by=caller.user.name,
                             created_by_id=caller.user.id)
    except ExportError as exc:
        raise HTTPException(409, str(exc)) from exc
    return _out(rec)
