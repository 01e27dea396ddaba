"""The source-image and video routes through the real app: what they serve, and clear 4xx for bad requests."""

from __future__ import annotations

import shutil

import pytest

from lorel.data.episode import EpisodeReader
from lorel.data.ros2 import convert_bags

from .bags import options, write_bag


@pytest.fixture
def app_client(tmp_path, sqlite_template, sim_episode_dir):
    from fastapi.testclient import TestClient

    from app.db import Store
    from app.ingest import ingest_folder
    from app.main import create_app
    from app.users import add_user
    from tests.service.conftest import make_settings

    write_bag(tmp_path / "bags" / "run1")
    convert_bags(tmp_path / "bags", tmp_path / "eps", options(), progress=False)
    sim = tmp_path / "sim"
    sim.mkdir()
    shutil.copy(sorted(sim_episode_dir.glob("*.mcap"))[0], sim)
    shutil.copy(sqlite_template, tmp_path / "lorel.db")
    store = Store(make_settings(f"sqlite:///{tmp_path / 'lorel.db'}", tmp_path / "data"))
    robot = ingest_folder(store, tmp_path / "eps", dataset="robot", progress=False).dataset_id
    ingest_folder(store, sim, dataset="sim", progress=False)
    with store.writing() as s:
        _, admin = add_user(s, "boss", "admin")
        _, ann = add_user(s, "ann")
    with TestClient(create_app(store.settings, store)) as c:
        yield c, {"Authorization": f"Bearer {admin}"}, {"Authorization": f"Bearer {ann}"}, robot, \
            tmp_path / "eps" / "run1.mcap"
    store.dispose()


def _ids(c, h):
    from app.models import Episode
    from sqlalchemy import select

    store = c.app.state.store
    with store.reading() as s:
        return {e.key: e.id for e in s.scalars(select(Episode))}


def test_source_frames_and_their_errors(app_client):
    c, admin, ann, _, mcap = app_client
    ids = _ids(c, admin)
    rid, sid = ids["run1"], next(v for k, v in ids.items() if k != "run1")
    ep = c.get(f"/api/episodes/{rid}", headers=admin).json()
    assert ep["source_resolution"] == {"front": [640, 480], "wrist": [320, 240]}
    assert ep["source_url"] == f"/api/episodes/{rid}/source/{{camera}}/{{frame}}"
    r = c.get(f"/api/episodes/{rid}/source/front/4", headers=admin)
    with EpisodeReader(mcap) as rd:
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert r.content == rd.source_frame("front", 4)[1]
    again = c.get(f"/api/episodes/{rid}/source/front/4", headers={**admin, "If-None-Match": r.headers["etag"]})
    assert again.status_code == 304
    assert c.get(f"/api/episodes/{rid}/source/back/4", headers=admin).status_code == 404
    r = c.get(f"/api/episodes/{rid}/source/front/{ep['num_frames']}", headers=admin)
    assert r.status_code == 404 and "frames 0.." in r.json()["detail"]
    # A simulated episode has no source images: the field is empty and the route says so.
    sim = c.get(f"/api/episodes/{sid}", headers=admin).json()
    assert sim["source_resolution"] is None and sim["source_url"] is None
    assert c.get(f"/api/episodes/{sid}/source/lorel_front/0", headers=admin).status_code == 404
    # Annotators only see what they were given; without a token, 401.
    assert c.get(f"/api/episodes/{rid}/source/front/0", headers=ann).status_code == 404
    assert c.get(f"/api/episodes/{rid}/source/front/0").status_code == 401


def test_video_route(app_client):
    c, admin, _, _, _ = app_client
    ids = _ids(c, admin)
    rid, sid = ids["run1"], next(v for k, v in ids.items() if k != "run1")
    r = c.get(f"/api/episodes/{rid}/video", headers=admin)
    assert r.status_code == 200 and r.headers["content-type"] == "video/webm" and r.content[:4] == b"\x1a\x45\xdf\xa3"
    assert c.get(f"/api/episodes/{sid}/video", headers=admin).status_code == 200  # model resolution only
    assert c.get(f"/api/episodes/{rid}/video?camera=nope", headers=admin).status_code == 422
    assert c.get(f"/api/episodes/{rid}/video?fps=0", headers=admin).status_code == 422
    assert c.get(f"/api/episodes/{rid}/video?resolution=4k", headers=admin).status_code == 422


def test_video_frames_are_the_episode_cameras_tiled(tmp_path, app_client):
    import cv2
    import numpy as np

    c, admin, _, _, mcap = app_client
    rid = _ids(c, admin)["run1"]
    (tmp_path / "v.webm").write_bytes(c.get(f"/api/episodes/{rid}/video", headers=admin).content)
    cap = cv2.VideoCapture(str(tmp_path / "v.webm"))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    with EpisodeReader(mcap) as r:
        assert len(frames) == r.num_frames and frames[0].shape == (480, 1280, 3)
        for k in (0, r.num_frames - 1):
            front = cv2.cvtColor(cv2.imdecode(np.frombuffer(r.source_frame("front", k)[1], np.uint8),
                                              cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            wrist = cv2.imdecode(np.frombuffer(r.source_frame("wrist", k)[1], np.uint8), cv2.IMREAD_COLOR)
            # Left tile: the front camera; right tile: the wrist camera scaled up to 640x480 (uniform grey).
            assert np.abs(frames[k][:, :640].astype(int) - front).mean() < 6
            assert abs(frames[k][:, 640:].astype(int).mean() - wrist.mean()) < 4
