"""Import and export of the original LOReL code's data layout.

Simulation: ``data.hdf5`` with group ``sim`` holding ``ims`` float32
(N, T, 64, 64, 3) in [0, 1], ``actions`` float32 (N, T, 5), ``state`` float32
(N, T, 15); ``labels.csv`` with "Episode Number", "Text Description".
Robot: the labels CSV has "Text Description 1" and "Text Description 2".
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_path
from .episode import Episode, write_episode
from .snapshot import Snapshot

SIM_GROUP = "sim"


class FormatError(ValueError):
    pass


def read_labels_csv(path: str | os.PathLike) -> dict[int, list[str]]:
    """Episode number -> descriptions (one for sim, two for the robot layout)."""
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        if "Episode Number" not in cols:
            raise FormatError(f"{path}: no 'Episode Number' column (has {cols})")
        text_cols = [c for c in ("Text Description", "Text Description 1", "Text Description 2") if c in cols]
        if not text_cols:
            raise FormatError(f"{path}: no 'Text Description' column (has {cols})")
        out: dict[int, list[str]] = {}
        for line, row in enumerate(reader, start=2):
            try:
                n = int(float(row["Episode Number"]))
            except (TypeError, ValueError):
                raise FormatError(f"{path}, line {line}: bad episode number {row['Episode Number']!r}") from None
            out.setdefault(n, []).extend(row[c] for c in text_cols if row.get(c) not in (None, ""))
    return out


def import_hdf5(h5_path, labels_path, out_dir, *, group: str = SIM_GROUP, camera: str = "lorel_front",
                source: str = "hdf5", progress: bool = True) -> dict:
    import h5py

    h5_path, out_dir = Path(h5_path), Path(out_dir)
    labels = read_labels_csv(labels_path) if labels_path else {}
    try:
        f = h5py.File(h5_path, "r")
    except OSError as exc:
        raise FormatError(f"{h5_path}: not a readable HDF5 file ({exc})") from exc
    with f:
        if group not in f:
            raise FormatError(f"{h5_path}: no group '{group}' (has {list(f.keys())})")
        g = f[group]
        for k in ("ims", "actions", "state"):
            if k not in g:
                raise FormatError(f"{h5_path}: group '{group}' lacks dataset '{k}'")
        ims, acts, sts = g["ims"], g["actions"], g["state"]
        n = ims.shape[0]
        if ims.ndim != 5 or ims.shape[-1] != 3 or acts.shape[0] != n or sts.shape[0] != n:
            raise FormatError(f"{h5_path}: inconsistent shapes ims {ims.shape}, actions {acts.shape}, "
                              f"state {sts.shape}")
        out_dir.mkdir(parents=True, exist_ok=True)
        rows = []
        for i in tqdm(range(n), desc="import", unit="ep", disable=not progress):
            im = np.asarray(ims[i])
            frames = np.clip(np.rint(im * 255.0), 0, 255).astype(np.uint8) if im.dtype.kind == "f" else im
            texts = labels.get(i, [])
            meta = {"source": source, "env_id": "LorelTabletop-v0", "seed": i, "imported_from": str(h5_path),
                    "episode_number": i}
            if texts:
                meta["procedural_label"] = texts[0]
                meta["descriptions"] = texts
            ep = Episode(frames={camera: frames}, actions=np.asarray(acts[i], np.float32),
                         states=np.asarray(sts[i], np.float32), metadata=meta)
            write_episode(out_dir / f"ep_{i:08d}.mcap", ep)
            rows.extend((i, t) for t in texts)
    with open(out_dir / "labels.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode_id", "file", "instruction"])
        for i, t in rows:
            w.writerow([f"ep_{i:08d}", f"ep_{i:08d}.mcap", t])
    return {"episodes": n, "labels": len(rows)}


def export_hdf5(snapshot_path, out_dir, *, group: str = SIM_GROUP, camera_index: int = 0,
                frames: int | None = None, robot_labels: bool = False) -> dict:
    """Write a snapshot back in the original layout (frames as float32 in [0, 1])."""
    import h5py

    snap = Snapshot(snapshot_path)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n, _, t_frames = snap.frames.shape[:3]
    t_act = snap.actions.shape[1]
    t = frames or min(t_frames, max(t_act, 1))
    with atomic_path(out_dir / "data.hdf5") as tmp, h5py.File(tmp, "w") as f:
        g = f.create_group(group)
        ims = g.create_dataset("ims", (n, t) + snap.frames.shape[3:], np.float32, chunks=(1, t) + snap.frames.shape[3:])
        for i in range(n):
            ims[i] = snap.frames[i, camera_index, :t].astype(np.float32) / 255.0
        acts = np.zeros((n, t, snap.actions.shape[2]), np.float32)
        acts[:, : min(t, t_act)] = snap.actions[:, : min(t, t_act)]
        g.create_dataset("actions", data=acts)
        g.create_dataset("state", data=np.asarray(snap.states[:, :t], np.float32))
    by_ep: dict[int, list[str]] = {}
    for r in snap.labels:
        by_ep.setdefault(r["episode_index"], []).append(r["instruction"])
    with open(out_dir / "labels.csv", "w", newline="") as f:
        w = csv.writer(f)
        if robot_labels:
            w.writerow(["Episode Number", "Text Description 1", "Text Description 2"])
            for i in sorted(by_ep):
                texts = by_ep[i] + [""] * 2
                w.writerow([i, texts[0], texts[1]])
        else:
            w.writerow(["Episode Number", "Text Description"])
            for i in sorted(by_ep):
                for text in by_ep[i]:
                    w.writerow([i, text])
    return {"episodes": n, "frames": t, "labels": sum(len(v) for v in by_ep.values())}
