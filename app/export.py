"""Store -> dataset snapshot (lorel.data.snapshot format), with the admin's filters applied and recorded.

One label row per kept annotation, human and procedural alike, flags kept as columns so training
can decide; excluded annotations are always left out. The filters go into the snapshot manifest
and, with who/when/counts/hash, into the exports table.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from lorel.data.episode import EpisodeFileError
from lorel.data.labels import DO_NOTHING
from lorel.data.snapshot import EpisodeRef, LabelRow, Snapshot, SnapshotError, write_snapshot

from .db import Store
from .models import Annotation, Annotator, Dataset, Episode, Export
from .textnorm import nothing_clause

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


class ExportError(ValueError):
    pass


class ExportFilters(BaseModel):
    model_config = ConfigDict(extra="forbid")

    sources: list[Literal["human", "procedural"]] = Field(default_factory=lambda: ["human", "procedural"],
                                                          min_length=1, max_length=2)
    drop_did_nothing: bool = False
    drop_cant_tell: bool = False
    drop_nothing_phrases: bool = Field(False, description="drop labels whose text contains a 'nothing' phrase")
    episodes: Literal["all", "labelled", "complete"] = Field(
        "all", description="all episodes (dynamics needs them), only those with a kept label, or only those "
                           "with annotations_per_episode kept labels")


def label_instruction(text: str, did_nothing: bool) -> str:
    """A flagged 'did nothing' label with no text is the foundation's 'do nothing' row."""
    return DO_NOTHING if did_nothing and not text.strip() else text


def kept_annotations(s: Session, dataset_id: int, f: ExportFilters, phrases: list[str]):
    q = (select(Annotation, Annotator.name).join(Episode, Episode.id == Annotation.episode_id)
         .join(Annotator, Annotator.id == Annotation.annotator_id)
         .where(Episode.dataset_id == dataset_id, Annotation.excluded.is_(False),
                Annotation.source.in_(f.sources)))
    if f.drop_did_nothing:
        q = q.where(Annotation.did_nothing.is_(False))
    if f.drop_cant_tell:
        q = q.where(Annotation.cant_tell.is_(False))
    if f.drop_nothing_phrases and phrases:
        q = q.where(~nothing_clause(phrases))
    return s.execute(q.order_by(Annotation.episode_id, Annotation.id)).all()


def export_dataset(store: Store, dataset: str | int, out: str | Path, filters: ExportFilters | None = None, *,
                   created_by: str, created_by_id: int | None = None, progress: bool = False) -> Export:
    f = filters or ExportFilters()
    settings = store.settings
    out = Path(out)
    if (out / "manifest.json").exists():
        raise ExportError(f"{out}: a snapshot already exists there (snapshots are immutable); choose a new name")
    with store.reading() as s:
        q = select(Dataset).where(Dataset.id == dataset if isinstance(dataset, int) else Dataset.name == dataset)
        ds = s.scalar(q)
        if ds is None:
            raise ExportError(f"no dataset {dataset!r}")
        episodes = s.execute(select(Episode.id, Episode.key, Episode.path).where(Episode.dataset_id == ds.id)
                             .order_by(Episode.id)).all()
        rows = kept_annotations(s, ds.id, f, settings.nothing_phrases)
    key_of = {eid: key for eid, key, _ in episodes}
    per_episode: dict[int, int] = {}
    for ann, _ in rows:
        per_episode[ann.episode_id] = per_episode.get(ann.episode_id, 0) + 1
    if f.episodes == "labelled":
        chosen = [e for e in episodes if per_episode.get(e[0])]
    elif f.episodes == "complete":
        chosen = [e for e in episodes if per_episode.get(e[0], 0) >= settings.annotations_per_episode]
    else:
        chosen = list(episodes)
    chosen_ids = {e[0] for e in chosen}
    if not chosen:
        raise ExportError(f"dataset {ds.name!r}: no episodes match the filters {f.model_dump()}")
    labels = [LabelRow(episode_id=key_of[a.episode_id], instruction=label_instruction(a.text, a.did_nothing),
                       annotator=name, source=a.source, did_nothing=a.did_nothing, cant_tell=a.cant_tell)
              for a, name in rows if a.episode_id in chosen_ids]
    recorded = {**f.model_dump(), "excluded": "left out",
                "nothing_phrases": settings.nothing_phrases if f.drop_nothing_phrases else [],
                "annotations_per_episode": settings.annotations_per_episode}
    try:
        write_snapshot(out, [EpisodeRef(key, path) for _, key, path in chosen], labels,
                       source=f"lorel-store:{ds.name}", filters=recorded, progress=progress,
                       extra={"store": {"dataset": ds.name, "dataset_id": ds.id, "exported_by": created_by}})
    except (SnapshotError, EpisodeFileError) as exc:
        raise ExportError(str(exc)) from exc
    snap = Snapshot(out)
    with store.writing() as s:
        rec = Export(dataset_id=ds.id, created_by_id=created_by_id, created_by=created_by, path=str(out.resolve()),
                     filters=recorded, counts=snap.manifest["counts"], content_hash=snap.content_hash)
        s.add(rec)
        s.flush()
        return rec
