"""LeRobot v3: a folder in LeRobot's layout (written here the way LeRobot writes it: episodes concatenated in one
video per camera, pandas task table) imports, is annotated through the API, exports, and the export reads back
the way LeRobot reads it (info.json, parquet tables, frames found by timestamp in the videos)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lorel.data.episode import EpisodeReader, read_episode
from lorel.data.lerobot import LeRobotError, export_lerobot, import_lerobot

FPS, T, N_EP, W, H = 10, 12, 3, 96, 72


def _frames(e: int, cam: int) -> np.ndarray:
    """Smooth pictures (they survive lossy codecs): a bright square that moves with time, per episode/camera."""
    out = np.full((T, H, W, 3), 40 + 30 * cam, np.uint8)
    for t in range(T):
        x = 4 + 5 * t + 2 * e
        out[t, 20:50, x:x + 24] = (220, 200 - 40 * e, 60)
    return out


def write_reference_dataset(root: Path) -> dict:
    """A LeRobot v3 folder laid out as LeRobot's own writer lays it out (docs in lorel/data/lerobot.py)."""
    import av
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    tasks = ["pick up the red block", "push the block left"]
    actions = [np.random.default_rng(e).normal(size=(T, 7)).astype(np.float32) for e in range(N_EP)]
    states = [np.random.default_rng(10 + e).normal(size=(T, 8)).astype(np.float32) for e in range(N_EP)]
    cams = {"observation.images.top": "libx264", "observation.images.wrist": "libsvtav1"}
    for c, (key, codec) in enumerate(cams.items()):
        path = root / f"videos/{key}/chunk-000/file-000.mp4"
        path.parent.mkdir(parents=True)
        with av.open(str(path), "w") as out:
            s = out.add_stream(codec, rate=FPS)
            s.width, s.height, s.pix_fmt = W, H, "yuv420p"
            for e in range(N_EP):
                for f in _frames(e, c):
                    out.mux(s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
            out.mux(s.encode())
    rows = {k: [] for k in ("action", "observation.state", "timestamp", "frame_index", "episode_index", "index",
                            "task_index")}
    eps = []
    for e in range(N_EP):
        for t in range(T):
            rows["action"].append(actions[e][t].tolist())
            rows["observation.state"].append(states[e][t].tolist())
            rows["timestamp"].append(t / FPS)
            rows["frame_index"].append(t)
            rows["episode_index"].append(e)
            rows["index"].append(e * T + t)
            rows["task_index"].append(e % 2)
        ep = {"episode_index": e, "tasks": [tasks[e % 2]], "length": T, "data/chunk_index": 0, "data/file_index": 0,
              "dataset_from_index": e * T, "dataset_to_index": (e + 1) * T}
        for key in cams:
            ep.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                       f"videos/{key}/from_timestamp": e * T / FPS, f"videos/{key}/to_timestamp": (e + 1) * T / FPS})
        eps.append(ep)
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({"action": pa.array(rows["action"], pa.list_(pa.float32(), 7)),
                             "observation.state": pa.array(rows["observation.state"], pa.list_(pa.float32(), 8)),
                             "timestamp": pa.array(rows["timestamp"], pa.float32()),
                             **{k: pa.array(rows[k], pa.int64()) for k in ("frame_index", "episode_index", "index",
                                                                            "task_index")}}),
                   root / "data/chunk-000/file-000.parquet")
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(eps), root / "meta/episodes/chunk-000/file-000.parquet")
    pd.DataFrame({"task_index": [0, 1]}, index=pd.Index(tasks, name="task")).to_parquet(root / "meta/tasks.parquet")
    feats = {k: {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"]} for k in cams}
    feats["action"] = {"dtype": "float32", "shape": [7], "names": [f"a{i}" for i in range(7)]}
    feats["observation.state"] = {"dtype": "float32", "shape": [8], "names": [f"s{i}" for i in range(8)]}
    (root / "meta/info.json").write_text(json.dumps({
        "codebase_version": "v3.0", "robot_type": "so100", "total_episodes": N_EP, "total_frames": N_EP * T,
        "total_tasks": 2, "chunks_size": 1000, "fps": FPS, "splits": {"train": f"0:{N_EP}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", "features": feats}))
    return {"actions": actions, "states": states, "tasks": tasks}


def read_like_lerobot(root: Path) -> dict:
    """Read a v3 folder the way LeRobot's dataset class does: info.json and its path templates, the tasks frame
    indexed by text, the episodes table for each episode's rows and video span, frames by timestamp."""
    import av
    import pandas as pd
    import pyarrow.parquet as pq

    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    data = pq.read_table(root / info["data_path"].format(chunk_index=0, file_index=0)).to_pydict()
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    stats = json.loads((root / "meta/stats.json").read_text())
    videos = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    out = []
    for ep in eps:
        lo, hi = ep["dataset_from_index"], ep["dataset_to_index"]
        assert data["index"][lo:hi] == list(range(lo, hi))
        assert set(data["episode_index"][lo:hi]) == {ep["episode_index"]}
        task_idx = data["task_index"][lo]
        task = tasks.iloc[task_idx].name  # how LeRobot turns task_index into the text
        assert tasks.loc[task].task_index == task_idx and ep["tasks"] == [task]
        frames = {}
        for key in videos:
            path = root / info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                    file_index=ep[f"videos/{key}/file_index"])
            want = [ep[f"videos/{key}/from_timestamp"] + ts for ts in data["timestamp"][lo:hi]]
            with av.open(str(path)) as c:
                st = c.streams.video[0]
                got = {round(float(fr.pts * st.time_base), 4): fr.to_ndarray(format="rgb24") for fr in c.decode(st)}
            frames[key] = np.stack([got[round(t, 4)] for t in want])  # every timestamp has its frame
            assert frames[key].shape[1:] == tuple(info["features"][key]["shape"])
        out.append({"task": task, "action": np.asarray(data["action"][lo:hi]),
                    "state": np.asarray(data["observation.state"][lo:hi]), "frames": frames, "meta": ep})
    assert info["total_episodes"] == len(eps) and info["total_frames"] == len(data["index"])
    assert set(stats) >= {"action", "observation.state", *videos}
    return {"info": info, "episodes": out}


def test_import_reads_concatenated_videos_actions_states_and_tasks(tmp_path):
    ref = write_reference_dataset(tmp_path / "lr")
    rep = import_lerobot(tmp_path / "lr", tmp_path / "eps", progress=False)
    assert rep["episodes_written"] == N_EP and rep["cameras"] == ["top", "wrist"]
    for e in range(N_EP):
        with EpisodeReader(tmp_path / "eps" / f"episode_{e:06d}.mcap") as r:
            ep = r.read()
            assert r.fps == FPS and r.num_frames == T and r.num_steps == T - 1
            assert r.source_resolution == {"top": [W, H], "wrist": [W, H]}
            assert r.metadata["lerobot_task"] == ref["tasks"][e % 2]
            np.testing.assert_array_equal(ep.actions, ref["actions"][e][:-1])  # the last frame's action has no frame after it
            np.testing.assert_array_equal(ep.states, ref["states"][e])
            assert ep.frames["top"].shape == (T, 64, 64, 3)
            import cv2

            for c, cam in enumerate(["top", "wrist"]):
                truth = np.stack([cv2.resize(f, (64, 64), interpolation=cv2.INTER_AREA) for f in _frames(e, c)])
                # The right episode's frames in the right order (lossy codecs: a small mean error).
                assert np.abs(ep.frames[cam].astype(int) - truth).mean() < 6, (e, cam)
    again = import_lerobot(tmp_path / "lr", tmp_path / "eps", progress=False)
    assert again == {**rep, "episodes_written": 0, "episodes_kept": N_EP}


def test_import_errors_name_the_file(tmp_path):
    with pytest.raises(LeRobotError, match=r"no meta/info.json"):
        import_lerobot(tmp_path, tmp_path / "o", progress=False)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "features": {}, "fps": 10}))
    with pytest.raises(LeRobotError, match=r"info.json: codebase_version 'v2.1'"):
        import_lerobot(tmp_path, tmp_path / "o", progress=False)
    r = subprocess.run([sys.executable, "-m", "lorel", "import-lerobot", str(tmp_path / "nope"), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and "nope: no meta/info.json" in r.stderr


def test_import_annotate_export_reads_back_like_lerobot(tmp_path, sqlite_template):
    import shutil

    from fastapi.testclient import TestClient

    from app.db import Store
    from app.export import ExportFilters, export_dataset
    from app.ingest import ingest_folder
    from app.main import create_app
    from app.users import add_user
    from tests.service.conftest import make_settings

    write_reference_dataset(tmp_path / "lr")
    import_lerobot(tmp_path / "lr", tmp_path / "eps", progress=False)
    shutil.copy(sqlite_template, tmp_path / "lorel.db")
    store = Store(make_settings(f"sqlite:///{tmp_path / 'lorel.db'}", tmp_path / "data"))
    try:
        assert ingest_folder(store, tmp_path / "eps", dataset="lr", progress=False).added == N_EP
        with store.writing() as s:
            tokens = [add_user(s, f"a{i}")[1] for i in range(2)]
        said = {}
        with TestClient(create_app(store.settings, store)) as c:
            for i, tok in enumerate(tokens):
                for _ in range(N_EP):
                    task = c.post("/api/tasks/next", headers={"Authorization": f"Bearer {tok}"}, json={}).json()["task"]
                    key = task["episode"]["key"]
                    body = ({"instruction": "", "did_nothing": True} if (i, key) == (1, "episode_000002")
                            else {"instruction": f"move the square right ({key}, annotator {i})"})
                    r = c.post(f"/api/assignments/{task['assignment_id']}/submit",
                               headers={"Authorization": f"Bearer {tok}"}, json=body)
                    assert r.status_code == 201, r.text
                    said[(i, key)] = body["instruction"]
        export_dataset(store, "lr", tmp_path / "snap", ExportFilters(sources=["human"], drop_did_nothing=True),
                       created_by="test")
    finally:
        store.dispose()
    rep = export_lerobot(tmp_path / "snap", tmp_path / "out", progress=False)
    assert rep["episodes"] == 2 * N_EP - 1 and rep["fps"] == FPS  # one 'did nothing' label filtered out
    back = read_like_lerobot(tmp_path / "out")
    assert sorted(e["task"] for e in back["episodes"]) == sorted(v for v in said.values() if v)
    for e in back["episodes"]:
        src = read_episode(tmp_path / "eps" / f"{e['meta']['lorel/episode_id']}.mcap")
        # exports name annotators by pseudonym only; each instruction text names its writer and episode
        assert e["meta"]["lorel/annotator"].startswith("a-")
        assert e["task"] in {said.get((i, e["meta"]["lorel/episode_id"])) for i in range(2)}
        np.testing.assert_array_equal(e["action"][:-1], src.actions)
        assert not e["action"][-1].any()  # the last frame's action is zeros
        np.testing.assert_array_equal(e["state"], src.states)
        for cam in ("top", "wrist"):
            got = e["frames"][f"observation.images.{cam}"]
            assert got.shape == (T, 64, 64, 3)
            assert np.abs(got.astype(int) - src.frames[cam]).mean() < 5
    # The export, imported again, gives the same episodes back (the round trip LeRobot users make).
    import_lerobot(tmp_path / "out", tmp_path / "again", progress=False)
    first = read_episode(tmp_path / "again" / "episode_000000.mcap")
    assert first.metadata["lerobot_task"] == back["episodes"][0]["task"] and first.actions.shape == (T - 1, 7)


def test_cli_export_format_lerobot(tmp_path):
    write_reference_dataset(tmp_path / "lr")
    env_args = ["--data-dir", str(tmp_path / "data")]
    run = lambda *a: subprocess.run([sys.executable, "-m", "lorel", *a], capture_output=True, text=True)  # noqa: E731
    assert run("import-lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "eps")).returncode == 0
    assert run("db", "upgrade", *env_args).returncode == 0
    r = run("ingest", str(tmp_path / "eps"), "--dataset", "lr", *env_args)
    assert r.returncode == 0, r.stderr
    # No labels yet: the LeRobot export says so and names the snapshot.
    r = run("export", "--dataset", "lr", "--out", str(tmp_path / "s1"), "--format", "lerobot", *env_args)
    assert r.returncode == 2 and "no labelled episodes" in r.stderr and "s1" in r.stderr
    from app.db import Store
    from app.models import Annotation, Episode
    from app.settings import Settings
    from app.users import add_user
    from sqlalchemy import select

    store = Store(Settings(data_dir=tmp_path / "data"))
    with store.writing() as s:
        a, _ = add_user(s, "ann")
        for eid in s.scalars(select(Episode.id)):
            s.add(Annotation(episode_id=eid, annotator_id=a.id, text=f"task {eid}", did_nothing=False,
                             cant_tell=False, source="human"))
    store.dispose()
    r = run("export", "--dataset", "lr", "--out", str(tmp_path / "s2"), "--format", "lerobot", "--lerobot-out",
            str(tmp_path / "lerobot"), *env_args)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["lerobot"]["episodes"] == N_EP
    assert sorted(e["task"] for e in read_like_lerobot(tmp_path / "lerobot")["episodes"]) == \
        [f"task {i}" for i in range(1, N_EP + 1)]
