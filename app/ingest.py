"""Register a folder of MCAP episodes as a dataset (idempotent; damaged files are reported and skipped).

Each file is read completely before it is registered, so a catalogued episode is known to be
playable; its frame sheet is written to the cache on the way. Files are committed in small
batches, so an interrupted ingest keeps what it finished and a rerun adds only the rest.

A dataset holds each file content once (a unique index on dataset and sha256): a copy of a known
file under another name, e.g. the data dir ingested again from a folder above it, is reported and
skipped. Folders must lie under the episodes root (settings.ingest_root), so a slip of the path
cannot register the data dir, the cache or the exports (docs/service-integrity.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from tqdm import tqdm

from lorel.data.episode import EpisodeFileError, EpisodeReader, file_sha256
from lorel.data.labels import DO_NOTHING

from .db import Store
from .media import cache_path, write_sheet
from .models import Annotation, Dataset, Episode
from .users import procedural_annotator

BATCH = 50


class IngestError(ValueError):
    pass


@dataclass
class IngestReport:
    dataset: str
    dataset_id: int
    files: int = 0
    added: int = 0
    already_present: int = 0
    procedural_labels_added: int = 0
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def episode_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*.mcap") if p.is_file() and not p.name.startswith("."))


def get_or_create_dataset(store: Store, name: str, *, source_dir: str | None = None, description: str = "",
                          open_for_labelling: bool = True) -> int:
    with store.writing() as s:
        ds = s.scalar(select(Dataset).where(Dataset.name == name))
        if ds is None:
            ds = Dataset(name=name, source_dir=source_dir, description=description,
                         open_for_labelling=open_for_labelling)
            s.add(ds)
            s.flush()
        return ds.id


def _read(path: Path, digest: str, cache_dir: Path) -> tuple[dict, str]:
    """Everything the catalogue stores about one file; raises EpisodeFileError when it is unusable."""
    with EpisodeReader(path) as r:
        ep = r.read()
    cam0 = ep.frames[r.cameras[0]]
    write_sheet(cache_dir, digest, ep)
    meta = {k: v for k, v in r.metadata.items() if k not in ("cameras", "frames", "steps", "fps")}
    return dict(path=str(path.resolve()), cameras=list(r.cameras), num_frames=r.num_frames, num_steps=r.num_steps,
                fps=r.fps, frame_height=int(cam0.shape[1]), frame_width=int(cam0.shape[2]),
                source=str(meta.get("source", "")), content_hash=digest, meta=meta), \
        meta.get("procedural_label")


_ROW_FIELDS = ("cameras", "num_frames", "num_steps", "fps", "frame_height", "frame_width", "source", "meta")


def _known(store: Store, path: Path, digest: str, cache_dir: Path) -> tuple[dict, str | None] | None:
    """The catalogue row of an identical file (same sha256) already read in full, if its frame sheet is cached:
    the same file ingested into another dataset need not be decoded again."""
    if not cache_path(cache_dir, digest).is_file():
        return None
    with store.reading() as s:
        row = s.execute(select(*[getattr(Episode, f) for f in _ROW_FIELDS])
                        .where(Episode.content_hash == digest).limit(1)).first()
    if row is None:
        return None
    out = dict(row._asdict(), path=str(path.resolve()), content_hash=digest)
    return out, out["meta"].get("procedural_label")


def ingest_folder(store: Store, folder: str | Path, *, dataset: str | None = None, procedural_labels: bool = False,
                  open_for_labelling: bool = True, description: str = "", progress: bool = True) -> IngestReport:
    folder = Path(folder)
    if not folder.is_dir():
        raise IngestError(f"{folder}: not a folder")
    root = store.settings.ingest_root
    if folder.resolve() != root and root not in folder.resolve().parents:
        raise IngestError(f"{folder}: not under the episodes root {root}; move or link the episodes there, or set "
                          f"LOREL_EPISODES_ROOT")
    files = episode_files(folder)
    name = dataset or folder.resolve().name
    if not name or len(name) > 100:
        raise IngestError("a dataset name must have 1 to 100 characters")
    ds_id = get_or_create_dataset(store, name, source_dir=str(folder.resolve()), description=description,
                                  open_for_labelling=open_for_labelling)
    rep = IngestReport(dataset=name, dataset_id=ds_id, files=len(files))
    if not files:
        rep.problems.append(f"{folder}: no .mcap files")
        return rep
    with store.reading() as s:
        known = {k: h for k, h in s.execute(select(Episode.key, Episode.content_hash)
                                            .where(Episode.dataset_id == ds_id))}
    key_of_hash = {h: k for k, h in known.items()}
    cache = store.settings.cache_dir
    bar = tqdm(total=len(files), desc="ingest", unit="ep", disable=not progress)
    for start in range(0, len(files), BATCH):
        batch = []
        for path in files[start:start + BATCH]:
            key = path.relative_to(folder).with_suffix("").as_posix()
            bar.update()
            try:
                digest = file_sha256(path)
            except OSError as exc:
                rep.problems.append(f"{path}: {exc}")
                continue
            if key in known:
                if digest != known[key]:
                    rep.problems.append(f"{path}: differs from the file ingested under the same name "
                                        f"(sha256 {known[key][:12]}, now {digest[:12]}); left as it was")
                    continue
                rep.already_present += 1
                if procedural_labels:
                    batch.append((key, None, _label_of(path, rep)))
                continue
            if digest in key_of_hash:
                rep.problems.append(f"{path}: the same file as episode {key_of_hash[digest]!r} of dataset {name!r} "
                                    f"(sha256 {digest[:12]}); not added twice")
                continue
            try:
                row, label = _known(store, path, digest, cache) or _read(path, digest, cache)
            except (EpisodeFileError, OSError) as exc:
                rep.problems.append(str(exc) if isinstance(exc, EpisodeFileError) else f"{path}: {exc}")
                continue
            key_of_hash[digest] = key
            batch.append((key, row, label if procedural_labels else None))
        if batch:
            try:
                _commit(store, ds_id, batch, rep)
            except IntegrityError as exc:  # another ingest into this dataset committed the same files first
                raise IngestError(f"dataset {name!r}: another ingest added some of these files at the same time; "
                                  f"run this one again (it resumes where it stopped)") from exc
    bar.close()
    return rep


def _label_of(path: Path, rep: IngestReport) -> str | None:
    try:
        with EpisodeReader(path) as r:
            return r.metadata.get("procedural_label")
    except EpisodeFileError as exc:
        rep.problems.append(str(exc))
        return None


def _commit(store: Store, ds_id: int, batch: list, rep: IngestReport) -> None:
    with store.writing() as s:
        proc = procedural_annotator(s) if any(label is not None for *_, label in batch) else None
        for key, row, label in batch:
            ep_id = None
            if row is not None:
                ep = Episode(dataset_id=ds_id, key=key, **row)
                s.add(ep)
                s.flush()
                ep_id = ep.id
                rep.added += 1
            if label is None:
                continue
            if ep_id is None:
                ep_id = s.scalar(select(Episode.id).where(Episode.dataset_id == ds_id, Episode.key == key))
            has = s.scalar(select(Annotation.id).where(Annotation.episode_id == ep_id,
                                                       Annotation.annotator_id == proc.id))
            if has is None:
                s.add(Annotation(episode_id=ep_id, annotator_id=proc.id, text=str(label),
                                 did_nothing=(label == DO_NOTHING), cant_tell=False, source="procedural"))
                rep.procedural_labels_added += 1
