"""Admin: datasets, their labelling progress, and ingest of episode folders under the data dir."""

from __future__ import annotations

import re
from pathlib import Path

from fastapi import HTTPException
from sqlalchemy import select

from ... import queue
from ...deps import AdminDep, SettingsDep, StoreDep
from ...ingest import IngestError, ingest_folder
from ...models import Dataset
from ...schemas import DatasetIn, DatasetOut, DatasetPatch, IngestIn, IngestOut
from .base import ERRORS, Id, admin_router

router = admin_router()
PROBLEMS_SHOWN = 50  # a folder of 100,000 bad files must not make a 20 MB answer; `lorel ingest` lists them all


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
    shown = [p.replace(data_root, "<data>") for p in rep.problems[:PROBLEMS_SHOWN]]
    return IngestOut(**{**rep.as_dict(), "problems": shown, "problems_total": len(rep.problems)})


