"""LeRobot v3 datasets in and out, written and read from the documented folder layout.

Why not LeRobot's own package: ``lerobot`` 0.4.4 pins torch < 2.11 (ours is 2.13), and the standalone
``lerobot-dataset`` 0.4.4 pins huggingface-hub < 0.36 while our transformers 5 needs >= 2.4, and imports
torchvision, whose PyPI build for torch 2.13 does not load beside the CPU torch build ("operator
torchvision::nms does not exist"). So this module writes and reads the layout itself (pyarrow, pandas,
PyAV), and tests/robot/test_lerobot.py checks it the way LeRobot reads it.

Layout (``codebase_version`` v3.0)::

    meta/info.json                                   fps, features, paths, totals
    meta/stats.json                                  mean/std/min/max/count per feature
    meta/tasks.parquet                               pandas frame: index = task text, column task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: tasks, length, where its rows/videos are
    data/chunk-000/file-000.parquet                  one row per frame: action, observation.state, timestamp,
                                                     frame_index, episode_index, index, task_index
    videos/observation.images.<cam>/chunk-CCC/file-FFF.mp4   AV1 (LeRobot's default codec), one file per episode

Export: one LeRobot episode per kept (episode, instruction) row of a snapshot, the instruction as its task;
our episodes have one action fewer than frames, so the last frame's action is zeros. Import: one episode file
per LeRobot episode, the last action dropped, frames resized to the model resolution with OpenCV (INTER_AREA)
and the decoded video frames kept as JPEG for annotators.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.atomic import atomic_dir
from .episode import Episode, write_episode

CODEBASE_VERSION = "v3.0"
CHUNK = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
IMAGE_PREFIX = "observation.images."


class LeRobotError(ValueError):
    pass


# --- video ---------------------------------------------------------------------------------------------------

def write_mp4(path: Path, frames: np.ndarray, fps: int, codec: str = "libsvtav1") -> None:
    """RGB (T, H, W, 3) -> MP4 with frame i at pts i / fps (LeRobot matches frames by timestamp)."""
    import av

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints a banner per file otherwise; errors still show
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        s = out.add_stream(codec, rate=fps)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        if codec == "libsvtav1":
            s.options = {"preset": "10", "crf": "20"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def read_mp4(path: Path, start: float, end: float, fps: float) -> np.ndarray:
    """Frames with timestamps in [start, end) as RGB (T, H, W, 3); AV1, H.264 and VP9 all decode (PyAV)."""
    import av

    half = 0.5 / fps
    out = []
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        for fr in c.decode(st):
            t = float(fr.pts * st.time_base) if fr.pts is not None else fr.time
            if t < start - half:
                continue
            if t >= end - half:
                break
            out.append(fr.to_ndarray(format="rgb24"))
    return np.stack(out) if out else np.zeros((0, 0, 0, 3), np.uint8)


# --- export --------------------------------------------------------------------------------------------------

def _stats(x: np.ndarray, axis) -> dict:
    return {"mean": x.mean(axis=axis).tolist(), "std": x.std(axis=axis).tolist(), "min": x.min(axis=axis).tolist(),
            "max": x.max(axis=axis).tolist(), "count": [int(np.prod([x.shape[a] for a in axis]))]}


def export_lerobot(snapshot: str | os.PathLike, out: str | os.PathLike, *, fps: int | None = None,
                   keep_flagged: bool = False, robot_type: str | None = None, progress: bool = True) -> dict:
    """A labelled snapshot -> a LeRobot v3 dataset at ``out`` (written to a temporary folder, then renamed)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .snapshot import Snapshot

    snap = Snapshot(snapshot)
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise LeRobotError(f"{out}: exists and is not empty; choose a new folder")
    rows = snap.usable_labels(drop_flagged=not keep_flagged)
    if not rows:
        raise LeRobotError(f"{snapshot}: no labelled episodes to export (flagged labels are left out unless "
                           f"--keep-flagged)")
    first = _first_episode_meta(snap)
    fps = int(fps or round(first.get("fps", 10.0)))
    cams = list(snap.cameras)
    n_ep, n_cam, t, h, w, _ = snap.frames.shape
    adim, sdim = snap.actions.shape[2], snap.states.shape[2]
    tasks = list(dict.fromkeys(r["instruction"] for r in rows))
    task_index = {s: i for i, s in enumerate(tasks)}
    with atomic_dir(out, replace=False) as tmp:  # only an empty folder may stand at `out`
        cols = {k: [] for k in ("action", "observation.state", "timestamp", "frame_index", "episode_index", "index",
                                "task_index")}
        episodes = []
        for e, row in enumerate(tqdm(rows, desc="lerobot", unit="ep", disable=not progress)):
            i = int(row["episode_index"])
            act = np.concatenate([snap.actions[i], np.zeros((1, adim), np.float32)])
            cols["action"] += list(act.astype(np.float32))
            cols["observation.state"] += list(np.asarray(snap.states[i], np.float32))
            cols["timestamp"] += [np.float32(k / fps) for k in range(t)]
            cols["frame_index"] += list(range(t))
            cols["episode_index"] += [e] * t
            cols["index"] += list(range(e * t, (e + 1) * t))
            cols["task_index"] += [task_index[row["instruction"]]] * t
            ep = {"episode_index": e, "tasks": [row["instruction"]], "length": t, "data/chunk_index": 0,
                  "data/file_index": 0, "dataset_from_index": e * t, "dataset_to_index": (e + 1) * t,
                  "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                  "lorel/episode_id": row["episode_id"], "lorel/annotator": row["annotator"],
                  "lorel/source": row["source"]}
            for v, cam in enumerate(cams):
                key = IMAGE_PREFIX + cam
                write_mp4(tmp / VIDEO_PATH.format(video_key=key, chunk_index=e // CHUNK, file_index=e % CHUNK),
                          np.asarray(snap.frames[i, v]), fps)
                ep.update({f"videos/{key}/chunk_index": e // CHUNK, f"videos/{key}/file_index": e % CHUNK,
                           f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": t / fps})
            episodes.append(ep)
        table = pa.table({
            "action": pa.array(cols["action"], pa.list_(pa.float32(), adim)),
            "observation.state": pa.array(cols["observation.state"], pa.list_(pa.float32(), sdim)),
            "timestamp": pa.array(cols["timestamp"], pa.float32()),
            **{k: pa.array(cols[k], pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")}})
        (tmp / "data/chunk-000").mkdir(parents=True)
        pq.write_table(table, tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        (tmp / "meta/episodes/chunk-000").mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(episodes), tmp / EPISODES_PATH)
        pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks, name="task")).to_parquet(
            tmp / "meta/tasks.parquet")
        video_info = {"video.height": h, "video.width": w, "video.codec": "av1", "video.pix_fmt": "yuv420p",
                      "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}
        names = first.get("metadata", {})
        features = {IMAGE_PREFIX + c: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                                       "info": video_info} for c in cams}
        features["observation.state"] = {"dtype": "float32", "shape": [sdim], "names": names.get("state_names")}
        features["action"] = {"dtype": "float32", "shape": [adim], "names": names.get("action_names")}
        for k in ("timestamp",):
            features[k] = {"dtype": "float32", "shape": [1], "names": None}
        for k in ("frame_index", "episode_index", "index", "task_index"):
            features[k] = {"dtype": "int64", "shape": [1], "names": None}
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(episodes),
                "total_frames": len(episodes) * t, "total_tasks": len(tasks), "chunks_size": CHUNK,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
                "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
                "features": features, "lorel": {"snapshot": str(Path(snapshot).resolve()),
                                                "snapshot_hash": snap.content_hash}}
        (tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
        used = sorted({int(r["episode_index"]) for r in rows})
        stats = {"action": _stats(np.concatenate([snap.actions[used].reshape(-1, adim), np.zeros((1, adim))]), (0,)),
                 "observation.state": _stats(np.asarray(snap.states[used]).reshape(-1, sdim), (0,))}
        for v, c in enumerate(cams):
            px = np.asarray(snap.frames[used, v], np.float32).reshape(-1, 3) / 255.0
            s = _stats(px, (0,))
            stats[IMAGE_PREFIX + c] = {k: (np.asarray(val).reshape(3, 1, 1).tolist() if k != "count" else val)
                                       for k, val in s.items()}
        (tmp / "meta/stats.json").write_text(json.dumps(stats))
    return {"out": str(out), "episodes": len(episodes), "frames": len(episodes) * t, "tasks": len(tasks),
            "cameras": cams, "fps": fps}


def _first_episode_meta(snap) -> dict:
    """fps and names from the snapshot's first episode file, if it is still where it was."""
    from .episode import EpisodeFileError, EpisodeReader

    try:
        with EpisodeReader(snap.episodes[0]["path"]) as r:
            return {"fps": r.fps, "metadata": r.metadata}
    except (EpisodeFileError, OSError, KeyError, IndexError):
        return {}


# --- import --------------------------------------------------------------------------------------------------

def import_lerobot(root: str | os.PathLike, out: str | os.PathLike, *, image_size: tuple[int, int] = (64, 64),
                   keep_source: bool = True, progress: bool = True) -> dict:
    """A LeRobot v3 dataset folder -> one episode file per LeRobot episode in ``out`` (resumable)."""
    import cv2

    from .ros2 import resize_area

    root, out = Path(root), Path(out)
    info_path = root / "meta/info.json"
    if not info_path.is_file():
        raise LeRobotError(f"{root}: no meta/info.json (not a LeRobot dataset folder)")
    try:
        info = json.loads(info_path.read_text())
    except ValueError as exc:
        raise LeRobotError(f"{info_path}: not JSON ({exc})") from exc
    if not str(info.get("codebase_version", "")).startswith("v3"):
        raise LeRobotError(f"{info_path}: codebase_version {info.get('codebase_version')!r}; only v3.x is read "
                           f"(convert older datasets with LeRobot's own v2.1 -> v3.0 script)")
    feats = info.get("features", {})
    fps = float(info["fps"])
    cams = {k[len(IMAGE_PREFIX):] if k.startswith(IMAGE_PREFIX) else k.replace(".", "_"): k
            for k, f in feats.items() if f.get("dtype") in ("video", "image")}
    if not cams:
        raise LeRobotError(f"{info_path}: no video or image features, so no cameras")
    try:
        eps = _read_parquets(root / "meta/episodes")
        data = _read_parquets(root / "data")
        tasks = _read_tasks(root / "meta/tasks.parquet")
    except (OSError, ValueError) as exc:  # pyarrow raises ArrowInvalid (a ValueError) for damaged files
        raise LeRobotError(f"{root}: {exc}") from exc
    out.mkdir(parents=True, exist_ok=True)
    by_ep = {}
    ep_col = np.asarray(data["episode_index"])
    for e in sorted(set(ep_col.tolist())):
        by_ep[e] = np.nonzero(ep_col == e)[0]
    written = kept = 0
    for r in tqdm(range(len(eps["episode_index"])), desc="lerobot", unit="ep", disable=not progress):
        e = int(eps["episode_index"][r])
        target = out / f"episode_{e:06d}.mcap"
        if target.exists():
            kept += 1
            continue
        rows = by_ep.get(e)
        if rows is None or not len(rows):
            raise LeRobotError(f"{root}: episode {e} has no rows in data/")
        rows = rows[np.argsort(np.asarray(data["frame_index"])[rows])]
        frames, source, resolution = {}, {}, {}
        for cam, key in cams.items():
            if feats[key]["dtype"] == "video":
                vpath = root / info["video_path"].format(video_key=key, chunk_index=int(eps[f"videos/{key}/chunk_index"][r]),
                                                         file_index=int(eps[f"videos/{key}/file_index"][r]))
                t0 = float(eps[f"videos/{key}/from_timestamp"][r])
                if not vpath.is_file():
                    raise LeRobotError(f"{vpath}: missing (episode {e}, camera {key})")
                imgs = read_mp4(vpath, t0, t0 + len(rows) / fps, fps)
            else:
                imgs = np.stack([cv2.cvtColor(cv2.imdecode(np.frombuffer(data[key][i]["bytes"], np.uint8),
                                                           cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for i in rows])
            if len(imgs) != len(rows):
                raise LeRobotError(f"{root}: episode {e}, camera {key}: {len(imgs)} video frames for {len(rows)} rows")
            frames[cam] = np.stack([resize_area(f, image_size) for f in imgs])
            resolution[cam] = [int(imgs.shape[2]), int(imgs.shape[1])]
            if keep_source:
                source[cam] = [("jpeg", cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR),
                                                     [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()) for f in imgs]
        act = np.asarray([data["action"][i] for i in rows], np.float32) if "action" in data \
            else np.zeros((len(rows), 0), np.float32)
        st = np.asarray([data["observation.state"][i] for i in rows], np.float32) if "observation.state" in data \
            else np.zeros((len(rows), 0), np.float32)
        ti = int(np.asarray(data["task_index"])[rows[0]]) if "task_index" in data else None
        meta = {"source": "lerobot", "lerobot_root": str(root.resolve()), "lerobot_episode_index": e,
                "lerobot_task": tasks.get(ti, "") if ti is not None else "", "lerobot_fps": fps,
                "action_names": feats.get("action", {}).get("names"),
                "state_names": feats.get("observation.state", {}).get("names")}
        if keep_source:
            meta["source_resolution"] = resolution
        write_episode(target, Episode(frames=frames, actions=act[:-1], states=st, metadata=meta,
                                      source_frames=source if keep_source else None), fps=fps)
        written += 1
    return {"episodes_written": written, "episodes_kept": kept, "cameras": list(cams), "fps": fps, "out": str(out)}


def _read_parquets(folder: Path) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted(folder.rglob("*.parquet"))
    if not files:
        raise LeRobotError(f"{folder}: no parquet files")
    return pa.concat_tables([pq.read_table(f) for f in files], promote_options="default").to_pydict()


def _read_tasks(path: Path) -> dict[int, str]:
    import pandas as pd

    if not path.is_file():
        return {}
    df = pd.read_parquet(path)
    if "task_index" not in df.columns:
        raise LeRobotError(f"{path}: no task_index column")
    text = df["task"] if "task" in df.columns else pd.Series(df.index, index=df.index)
    return {int(i): str(s) for i, s in zip(df["task_index"], text)}
