"""Dataset snapshots: the immutable folder that training reads.

Layout (``lorel-snapshot/1``)::

    manifest.json   format, created, source, filters, counts, shapes, cameras, content_hash
    frames.npy      uint8   (N, V, T, H, W, 3)   memory-mappable
    actions.npy     float32 (N, T-1, A)
    states.npy      float32 (N, T, S)
    episodes.csv    index, episode_id, path, sha256   (path as the writer named it: relative for store exports)
    labels.csv      episode_index, episode_id, instruction, annotator, source, did_nothing, cant_tell

One row of labels.csv per (episode, instruction); an episode can have several
(two annotators) or none. The content hash covers every file but the manifest.
A snapshot is written to a temporary folder ``.NAME.tmp-PID`` and renamed into
place, so a folder with a manifest is always complete. The writer holds an
advisory lock on ``.NAME.tmp-PID.lock`` while it works, so a later writer can
tell the leftovers of a killed one (lock free) from a live one and removes them.
"""

from __future__ import annotations

import collections
import csv
import datetime as dt
import fcntl
import hashlib
import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_dir, temp_dir
from .episode import EpisodeFileError, EpisodeReader, file_sha256
from .labels import DO_NOTHING

FORMAT = "lorel-snapshot/1"
DATA_FILES = ("frames.npy", "actions.npy", "states.npy", "episodes.csv", "labels.csv")
LABEL_FIELDS = ("episode_index", "episode_id", "instruction", "annotator", "source", "did_nothing", "cant_tell")


class SnapshotError(ValueError):
    pass


@dataclass(frozen=True)
class EpisodeRef:
    """One episode to snapshot. ``path`` is read; ``name`` (default: path) is what episodes.csv records, so a
    store export can record a path relative to its dataset instead of the server's layout. With ``sha256``
    the file must still have that content (the one its labels were made on)."""

    episode_id: str
    path: str
    sha256: str | None = None
    name: str | None = None


@dataclass(frozen=True)
class LabelRow:
    episode_id: str
    instruction: str
    annotator: str = "procedural"
    source: str = "procedural"
    did_nothing: bool = False
    cant_tell: bool = False


def _hash_files(folder: Path) -> str:
    h = hashlib.sha256()
    for name in DATA_FILES:
        h.update(name.encode())
        h.update(file_sha256(folder / name).encode())
    return h.hexdigest()


_TMP_RE = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)$")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _lock_free(lock: Path) -> bool | None:
    """True when nobody holds the writer lock (its writer is gone), None when there is no lock file."""
    try:
        fd = os.open(lock, os.O_RDWR)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    finally:
        os.close(fd)  # closing drops a lock we took
    return True


def clean_stale_temps(parent: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Remove the temporary folders (and lock files) that killed writers left in ``parent``; only those of
    snapshot ``name`` when given. A folder whose writer still runs is left alone. Returns what was removed."""
    parent = Path(parent)
    if not parent.is_dir():
        return []
    removed = []
    for entry in sorted(parent.iterdir()):
        base = entry.name[:-len(".lock")] if entry.name.endswith(".lock") else entry.name
        m = _TMP_RE.match(base)
        if m is None or (name is not None and m["name"] != name):
            continue
        if entry.name.endswith(".lock"):
            if not (parent / base).exists() and _lock_free(entry):
                entry.unlink(missing_ok=True)
                removed.append(entry)
            continue
        if not entry.is_dir():
            continue
        free = _lock_free(parent / f"{base}.lock")
        if free is False or (free is None and _pid_alive(int(m["pid"])) and int(m["pid"]) != os.getpid()):
            continue
        shutil.rmtree(entry, ignore_errors=True)
        (parent / f"{base}.lock").unlink(missing_ok=True)
        removed.append(entry)
    return removed


def write_snapshot(
    out: str | os.PathLike,
    episodes: Sequence[EpisodeRef],
    labels: Iterable[LabelRow],
    *,
    source: str = "",
    filters: dict | None = None,
    progress: bool = True,
    extra: dict | None = None,
) -> Path:
    out = Path(out)
    if (out / "manifest.json").exists():
        raise SnapshotError(f"{out}: a snapshot already exists there (snapshots are immutable)")
    if out.is_dir() and any(out.iterdir()):
        raise SnapshotError(f"{out}: the folder is not empty; a snapshot needs a new or empty folder")
    if not episodes:
        raise SnapshotError("no episodes to snapshot")
    labels = list(labels)
    index = {e.episode_id: i for i, e in enumerate(episodes)}
    unknown = sorted({r.episode_id for r in labels} - set(index))
    if unknown:
        raise SnapshotError(f"labels refer to episodes not in the snapshot: {unknown[:5]}")
    with EpisodeReader(episodes[0].path) as r0:
        cams, nf, ns = r0.cameras, r0.num_frames, r0.num_steps
        first = r0.read()
    h, w = first.frames[cams[0]].shape[1:3]
    adim, sdim = first.actions.shape[1], first.states.shape[1]

    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_temps(out.parent, out.name)
    lock = temp_dir(out).with_name(temp_dir(out).name + ".lock")  # beside the folder atomic_dir writes in
    lock_fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(lock_fd)
        raise SnapshotError(f"{out}: another writer in this process is writing it") from None
    try:
        # only an empty folder may stand at `out` (snapshots are immutable); the data is on the disk before the
        # name says "complete", power cuts included
        with atomic_dir(out, replace=False, durable=True) as tmp:
            frames = np.lib.format.open_memmap(tmp / "frames.npy", "w+", np.uint8,
                                               (len(episodes), len(cams), nf, h, w, 3))
            actions = np.lib.format.open_memmap(tmp / "actions.npy", "w+", np.float32, (len(episodes), ns, adim))
            states = np.lib.format.open_memmap(tmp / "states.npy", "w+", np.float32, (len(episodes), nf, sdim))
            hashes, changed, scenes, starts, shares = [], [], set(), collections.Counter(), set()
            for i, ref in enumerate(tqdm(episodes, desc="snapshot", unit="ep", disable=not progress)):
                try:
                    digest = file_sha256(ref.path)
                except OSError as exc:
                    raise SnapshotError(f"{ref.path}: cannot read episode {ref.episode_id} ({exc})") from exc
                hashes.append(digest)
                if ref.sha256 is not None and digest != ref.sha256:
                    changed.append(f"{ref.path} (episode {ref.episode_id}: sha256 {ref.sha256[:12]} when registered, "
                                   f"now {digest[:12]})")
                    continue
                if changed:
                    continue  # the snapshot is refused anyway; only look for more changed files
                with EpisodeReader(ref.path) as r:
                    if r.cameras != cams or r.num_frames != nf or r.num_steps != ns:
                        raise SnapshotError(f"{ref.path}: cameras/length {r.cameras}/{r.num_frames} differ from "
                                            f"the first episode's {cams}/{nf}")
                    ep = r.read()
                scenes.add(ep.metadata.get("mug_slides"))
                starts[ep.metadata.get("start", "collection (unrecorded)")] += 1
                shares.add(ep.metadata.get("eval_starts", 0.0))
                frames[i] = ep.stacked_frames()
                actions[i] = ep.actions
                states[i] = ep.states
            if changed:
                raise SnapshotError(f"{len(changed)} episode file(s) changed on disk since they were registered, so "
                                    f"their labels may not describe them: " + "; ".join(changed[:10])
                                    + (f"; and {len(changed) - 10} more" if len(changed) > 10 else ""))
            frames.flush(), actions.flush(), states.flush()
            del frames, actions, states
            with open(tmp / "episodes.csv", "w", newline="") as f:
                wr = csv.writer(f)
                wr.writerow(["index", "episode_id", "path", "sha256"])
                for i, (ref, hs) in enumerate(zip(episodes, hashes)):
                    wr.writerow([i, ref.episode_id, ref.path if ref.name is None else ref.name, hs])
            with open(tmp / "labels.csv", "w", newline="") as f:
                wr = csv.writer(f)
                wr.writerow(LABEL_FIELDS)
                for r in labels:
                    wr.writerow([index[r.episode_id], r.episode_id, r.instruction, r.annotator, r.source,
                                 int(r.did_nothing), int(r.cant_tell)])
            instructions = [r.instruction for r in labels]
            manifest = {
                "format": FORMAT,
                "created": dt.datetime.now(dt.timezone.utc).isoformat(),
                "source": source,
                "filters": filters or {},
                "counts": {
                    "episodes": len(episodes),
                    "labels": len(labels),
                    "labelled_episodes": len({r.episode_id for r in labels}),
                    "unique_instructions": len(set(instructions)),
                    "did_nothing": sum(r.did_nothing for r in labels),
                    "cant_tell": sum(r.cant_tell for r in labels),
                },
                "cameras": cams,
                "frames_shape": [len(episodes), len(cams), nf, h, w, 3],
                "actions_shape": [len(episodes), ns, adim],
                "states_shape": [len(episodes), nf, sdim],
                "content_hash": _hash_files(tmp),
                # the simulated scene's variant (docs/scene.md), so an evaluation can plan in the scene its models
                # were trained on; null for episodes that do not record one (robot data, older collections)
                "mug_slides": _one_scene(scenes),
                # episodes a collection with --eval-starts began at a task's evaluation start (docs/scene.md)
                **({"starts": dict(sorted(starts.items())), "eval_starts": sorted(shares)}
                   if set(starts) - {"collection (unrecorded)"} else {}),
                **(extra or {}),
            }
            with open(tmp / "manifest.json", "w") as f:
                json.dump(manifest, f, indent=2)
    finally:
        lock.unlink(missing_ok=True)
        os.close(lock_fd)
    return out


def _one_scene(scenes: set) -> str | list | None:
    known = sorted(s for s in scenes if s)
    if not known:
        return None
    return known[0] if len(known) == 1 and None not in scenes else sorted(scenes, key=str)


class Snapshot:
    """Read-only view of a snapshot; frames stay on disk (memory-mapped)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        mf = self.path / "manifest.json"
        if not mf.is_file():
            raise SnapshotError(f"{self.path}: not a snapshot (no manifest.json)")
        try:
            self.manifest = json.loads(mf.read_text())
        except ValueError as exc:
            raise SnapshotError(f"{mf}: unreadable manifest ({exc})") from exc
        if self.manifest.get("format") != FORMAT:
            raise SnapshotError(f"{mf}: unknown format {self.manifest.get('format')!r}")
        for name in DATA_FILES:
            if not (self.path / name).is_file():
                raise SnapshotError(f"{self.path}: missing {name}")
        try:
            self.frames = np.load(self.path / "frames.npy", mmap_mode="r")
            self.actions = np.load(self.path / "actions.npy", mmap_mode="r")
            self.states = np.load(self.path / "states.npy", mmap_mode="r")
        except ValueError as exc:
            raise SnapshotError(f"{self.path}: damaged array file ({exc})") from exc
        if list(self.frames.shape) != self.manifest["frames_shape"]:
            raise SnapshotError(f"{self.path}/frames.npy: shape {self.frames.shape} does not match the manifest")
        with open(self.path / "episodes.csv", newline="") as f:
            self.episodes = list(csv.DictReader(f))
        with open(self.path / "labels.csv", newline="") as f:
            self.labels = [
                dict(r, episode_index=int(r["episode_index"]), did_nothing=r["did_nothing"] == "1",
                     cant_tell=r["cant_tell"] == "1")
                for r in csv.DictReader(f)
            ]

    @property
    def content_hash(self) -> str:
        return self.manifest["content_hash"]

    @property
    def cameras(self) -> list[str]:
        return self.manifest["cameras"]

    @property
    def mug_slides(self) -> str | list | None:
        """The scene variant all its episodes were collected in; a list if they differ; None if unrecorded."""
        return self.manifest.get("mug_slides")

    def __len__(self) -> int:
        return self.frames.shape[0]

    def verify(self) -> None:
        actual = _hash_files(self.path)
        if actual != self.content_hash:
            raise SnapshotError(f"{self.path}: content hash {actual[:12]} does not match manifest "
                                f"{self.content_hash[:12]} (files changed after the snapshot was made)")

    def usable_labels(self, drop_flagged: bool = True) -> list[dict]:
        """Label rows for training: by default without 'did nothing' / 'can't tell' rows."""
        if not drop_flagged:
            return [r for r in self.labels if r["instruction"].strip()]
        return [r for r in self.labels if not (r["did_nothing"] or r["cant_tell"]) and r["instruction"].strip()]


def procedural_rows(episode_dir: str | os.PathLike, *, progress: bool = False) -> tuple[list[EpisodeRef], list[LabelRow], list[str]]:
    """Episodes of a folder with their procedural labels; damaged files are reported, not fatal."""
    refs, rows, problems = [], [], []
    for p in tqdm(sorted(Path(episode_dir).glob("*.mcap")), desc="scan", disable=not progress):
        try:
            with EpisodeReader(p) as r:
                label = r.metadata.get("procedural_label")
        except EpisodeFileError as exc:
            problems.append(str(exc))
            continue
        eid = p.stem
        refs.append(EpisodeRef(eid, str(p.resolve()), name=p.name))  # recorded relative to the folder
        if label is not None:
            rows.append(LabelRow(eid, label, did_nothing=(label == DO_NOTHING)))
    return refs, rows, problems


def snapshot_from_folder(episode_dir, out, *, drop_do_nothing: bool = False, progress: bool = True) -> tuple[Path, list[str]]:
    refs, rows, problems = procedural_rows(episode_dir, progress=progress)
    if not refs:
        raise SnapshotError(f"{episode_dir}: no readable episode files")
    if drop_do_nothing:
        rows = [r for r in rows if not r.did_nothing]
    path = write_snapshot(out, refs, rows, source=str(Path(episode_dir).resolve()),
                          filters={"drop_do_nothing": drop_do_nothing, "label_source": "procedural"},
                          progress=progress)
    return path, problems


__all__ = ["EpisodeRef", "LabelRow", "Snapshot", "SnapshotError", "clean_stale_temps", "write_snapshot",
           "snapshot_from_folder", "procedural_rows"]
