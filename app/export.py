"""Store -> dataset snapshot (lorel.data.snapshot format), with the admin's filters applied and recorded.

One label row per kept annotation, human and procedural alike, flags kept as columns so training
can decide; excluded annotations are always left out. The filters go into the snapshot manifest
and, with who/when/counts/hash, into the exports table.

What leaves the server identifies nobody and nothing of its layout (docs/service-integrity.md): the
annotator column holds a stable pseudonym (an HMAC of the store's annotator id under a key that this
deployment keeps in its store), raw platform ids stay in the store for payment; episodes.csv paths are
relative to the dataset's folder. Every file is checked against the sha256 it had at ingest, so labels
are never exported beside a different video. A snapshot whose writer died after its rename but before
its record is adopted (folder and record reconciled), and a killed writer's temporary folder removed.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import re
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from lorel.data.episode import EpisodeFileError
from lorel.data.labels import DO_NOTHING
from lorel.data.snapshot import EpisodeRef, LabelRow, Snapshot, SnapshotError, clean_stale_temps, write_snapshot

from .db import Store, keyed_digest
from .models import PROCEDURAL_ANNOTATOR, Annotation, Annotator, Dataset, Episode, Export
from .textnorm import nothing_clause

PSEUDONYM_SECRET = "annotator_pseudonym"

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


def pseudonym(key: bytes, annotator_id: int) -> str:
    """The export name of an annotator: stable for this deployment, meaningless without its key."""
    return "a-" + keyed_digest(key, f"annotator:{annotator_id}")[:16]


def export_names(store: Store, annotators: dict[int, str]) -> dict[int, str]:
    """Store id -> the name exports use: 'procedural' for the simulator's labels, a pseudonym for people."""
    key = store.secret(PSEUDONYM_SECRET)
    return {i: name if name == PROCEDURAL_ANNOTATOR else pseudonym(key, i) for i, name in annotators.items()}


def deployment_id(store: Store) -> str:
    """Marks the snapshots this store wrote (so it adopts only its own), without revealing the key."""
    return keyed_digest(store.secret(PSEUDONYM_SECRET), "deployment")[:16]


def relative_path(path: str, key: str, source_dir: str | None) -> str:
    """The file's path relative to its dataset folder (the key plus .mcap where it lies elsewhere)."""
    if source_dir:
        try:
            return Path(path).relative_to(source_dir).as_posix()
        except ValueError:
            pass
    return f"{key}.mcap"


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


def _record_of(store: Store, out: Path) -> Export | None:
    with store.reading() as s:
        return s.scalar(select(Export).where(Export.path == str(out.resolve())).order_by(Export.id).limit(1))


def adopt_snapshot(store: Store, out: Path) -> Export | None:
    """Record a complete snapshot that this store wrote but never recorded (its writer was killed between the
    rename and the insert). None when the folder is not such a snapshot; raises ExportError when it is ours
    but damaged."""
    try:
        snap = Snapshot(out)
    except SnapshotError:
        return None
    mine = snap.manifest.get("store") or {}
    if not isinstance(mine, dict) or mine.get("deployment") != deployment_id(store):
        return None
    with store.reading() as s:
        ds = s.get(Dataset, mine.get("dataset_id")) if isinstance(mine.get("dataset_id"), int) else None
    if ds is None or ds.name != mine.get("dataset"):
        return None
    try:
        snap.verify()
    except SnapshotError as exc:
        raise ExportError(f"{out}: an unrecorded snapshot of dataset {ds.name!r} that does not verify ({exc}); "
                          f"move it away and export again") from exc
    try:
        created = dt.datetime.fromisoformat(snap.manifest["created"])
    except (KeyError, TypeError, ValueError):
        created = dt.datetime.now(dt.timezone.utc)
    by_id = mine.get("exported_by_id")
    return _record(store, out, snap, lambda s: Export(
        dataset_id=ds.id, created_by=str(mine.get("exported_by", "unknown"))[:200],
        created_by_id=by_id if isinstance(by_id, int) and s.get(Annotator, by_id) else None, created_at=created,
        path=str(out.resolve()), filters=snap.manifest.get("filters", {}), counts=snap.manifest["counts"],
        content_hash=snap.content_hash))


def _record(store: Store, out: Path, snap: Snapshot, make) -> Export:
    """Insert the record of a snapshot unless it has one: the writer and a reconcile that found the folder
    first may both try, and the folder must end with one record."""
    path = str(out.resolve())
    with store.writing() as s:  # SQLite: the write lock serialises this; PostgreSQL: a lock on the path
        if not store.is_sqlite:
            s.execute(text("SELECT pg_advisory_xact_lock(:k)"),
                      {"k": int.from_bytes(hashlib.sha256(path.encode()).digest()[:8], "big", signed=True)})
        rec = s.scalar(select(Export).where(Export.path == path, Export.content_hash == snap.content_hash)
                       .order_by(Export.id).limit(1))
        if rec is None:
            rec = make(s)
            s.add(rec)
            s.flush()
        return rec


def reconcile_exports(store: Store, folder: str | Path | None = None) -> dict:
    """Make a folder of exports (default: the data dir's exports/) agree with the exports table: remove the
    temporary folders of killed writers, record the snapshots that lack a record. Returns what it did."""
    folder = Path(folder) if folder is not None else store.settings.exports_dir
    removed = clean_stale_temps(folder)
    adopted = []
    if folder.is_dir():
        with store.reading() as s:
            recorded = set(s.scalars(select(Export.path)))
        for d in sorted(folder.iterdir()):
            if d.is_dir() and not d.name.startswith(".") and str(d.resolve()) not in recorded \
                    and (d / "manifest.json").is_file():
                try:
                    rec = adopt_snapshot(store, d)
                except ExportError:
                    continue  # left for the admin; an export to that name says why
                if rec is not None:
                    adopted.append(rec.id)
    return {"removed_temporary": [p.name for p in removed], "adopted_exports": adopted}


def export_dataset(store: Store, dataset: str | int, out: str | Path, filters: ExportFilters | None = None, *,
                   created_by: str, created_by_id: int | None = None, progress: bool = False) -> Export:
    f = filters or ExportFilters()
    settings = store.settings
    out = Path(out)
    with store.reading() as s:
        q = select(Dataset).where(Dataset.id == dataset if isinstance(dataset, int) else Dataset.name == dataset)
        ds = s.scalar(q)
        if ds is None:
            raise ExportError(f"no dataset {dataset!r}")
    recorded = {**f.model_dump(), "excluded": "left out",
                "nothing_phrases": settings.nothing_phrases if f.drop_nothing_phrases else [],
                "annotations_per_episode": settings.annotations_per_episode}
    done = reconcile_exports(store, out.parent)
    if (out / "manifest.json").exists():
        rec = _record_of(store, out)
        if rec is not None and rec.id in done["adopted_exports"] and rec.dataset_id == ds.id \
                and rec.filters == recorded:
            return rec  # this export was interrupted after its snapshot was complete: now it is recorded too
        raise ExportError(f"{out}: a snapshot already exists there"
                          + (f" (export {rec.id})" if rec is not None else "")
                          + " (snapshots are immutable); choose a new name")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out}: exists and is not an empty folder; choose a new name")
    with store.reading() as s:
        episodes = s.execute(select(Episode.id, Episode.key, Episode.path, Episode.content_hash)
                             .where(Episode.dataset_id == ds.id).order_by(Episode.id)).all()
        rows = kept_annotations(s, ds.id, f, settings.nothing_phrases)
    key_of = {e.id: e.key for e in episodes}
    per_episode: dict[int, int] = {}
    for ann, _ in rows:
        per_episode[ann.episode_id] = per_episode.get(ann.episode_id, 0) + 1
    if f.episodes == "labelled":
        chosen = [e for e in episodes if per_episode.get(e.id)]
    elif f.episodes == "complete":
        chosen = [e for e in episodes if per_episode.get(e.id, 0) >= settings.annotations_per_episode]
    else:
        chosen = list(episodes)
    chosen_ids = {e.id for e in chosen}
    if not chosen:
        raise ExportError(f"dataset {ds.name!r}: no episodes match the filters {f.model_dump()}")
    names = export_names(store, {a.annotator_id: name for a, name in rows})
    labels = [LabelRow(episode_id=key_of[a.episode_id], instruction=label_instruction(a.text, a.did_nothing),
                       annotator=names[a.annotator_id], source=a.source, did_nothing=a.did_nothing,
                       cant_tell=a.cant_tell)
              for a, _ in rows if a.episode_id in chosen_ids]
    refs = [EpisodeRef(e.key, e.path, sha256=e.content_hash, name=relative_path(e.path, e.key, ds.source_dir))
            for e in chosen]
    store_info = {"dataset": ds.name, "dataset_id": ds.id, "exported_by": created_by,
                  "exported_by_id": created_by_id, "deployment": deployment_id(store),
                  "annotators": "pseudonymous (HMAC-SHA256 of the store id under this deployment's key)",
                  "paths": "relative to the dataset folder"}
    try:
        write_snapshot(out, refs, labels, source=f"lorel-store:{ds.name}", filters=recorded, progress=progress,
                       extra={"store": store_info})
    except (SnapshotError, EpisodeFileError) as exc:
        raise ExportError(f"dataset {ds.name!r}: {exc}") from exc
    except OSError as exc:
        raise ExportError(f"{out}: cannot write the snapshot ({exc})") from exc
    snap = Snapshot(out)
    return _record(store, out, snap, lambda s: Export(
        dataset_id=ds.id, created_by_id=created_by_id, created_by=created_by, path=str(out.resolve()),
        filters=recorded, counts=snap.manifest["counts"], content_hash=snap.content_hash))


def lerobot_of_export(store: Store, export_id: int, *, keep_flagged: bool = False) -> dict:
    """Write the LeRobot v3 dataset of a recorded export beside its snapshot (``<snapshot>-lerobot``), once: a
    second call returns the dataset already there. The snapshot must still be the one recorded."""
    from lorel.data.lerobot import LeRobotError, export_lerobot

    with store.reading() as s:
        rec = s.get(Export, export_id)
    if rec is None:
        raise LookupError(f"no export {export_id}")
    out = Path(f"{rec.path}-lerobot")
    if (out / "meta" / "info.json").is_file():
        return {"export_id": rec.id, "out": str(out), "created": False}
    try:
        snap = Snapshot(rec.path)
    except SnapshotError as exc:
        raise ExportError(f"export {rec.id}: its snapshot cannot be read ({exc})") from exc
    if snap.content_hash != rec.content_hash:
        raise ExportError(f"export {rec.id}: the snapshot at {rec.path} is not the one recorded (content hash "
                          f"{snap.content_hash[:12]}, recorded {rec.content_hash[:12]})")
    try:
        res = export_lerobot(rec.path, out, keep_flagged=keep_flagged, progress=False)
    except LeRobotError as exc:
        raise ExportError(f"export {rec.id}: {exc}") from exc
    except OSError as exc:
        raise ExportError(f"{out}: cannot write the LeRobot dataset ({exc})") from exc
    return {"export_id": rec.id, **res, "created": True}
