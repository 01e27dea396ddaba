"""The paper's robot setting end to end at toy size: simulated four-camera, 50-step episodes recorded as ROS 2
bags -> `lorel ingest --format ros2` -> two annotators an episode -> "did nothing" / "can't tell" filtered ->
export -> reward with grouped convolutions and alpha 0.25 -> dynamics -> POST /api/plan (robot preset) with
four camera images."""

from __future__ import annotations

import base64
import io
import json
import subprocess
import sys

import numpy as np
import torch
from PIL import Image

from lorel.data.robotsim import ACTION_TOPIC, ROBOT_CAMERAS, STATE_TOPIC, RobotSimConfig, camera_topic, \
    simulate_robot_bags

EPISODES = 6


def _png(img: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def test_robot_chain(tmp_path, sqlite_template):
    import shutil

    from fastapi.testclient import TestClient
    from sqlalchemy import select

    from app.db import Store
    from app.export import ExportFilters, export_dataset
    from app.main import create_app
    from app.models import Episode
    from app.settings import Settings
    from app.users import add_user
    from lorel.data.episode import read_episode
    from lorel.data.labels import procedural_label
    from lorel.data.snapshot import Snapshot

    torch.set_num_threads(1)
    cfg = RobotSimConfig(out=str(tmp_path / "bags"), episodes=EPISODES, seed=100)
    bags = simulate_robot_bags(cfg, progress=False)
    assert len(bags) == EPISODES and all((b / "metadata.yaml").is_file() for b in bags)

    # --- ingest the bags the way a lab would, from the command line -----------------------------------------
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(sqlite_template, data / "lorel.db")
    cams = [a for c in ROBOT_CAMERAS for a in ("--camera", f"{c.removeprefix('lorel_')}={camera_topic(c)}")]
    r = subprocess.run([sys.executable, "-m", "lorel", "ingest", str(tmp_path / "bags"), "--format", "ros2",
                        "--dataset", "franka-sim", "--data-dir", str(data), "--rate", "10", "--steps", "50",
                        "--action-topic", ACTION_TOPIC, "--state-topic", STATE_TOPIC, *cams],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["added"] == EPISODES

    settings = Settings(data_dir=data)
    store = Store(settings)
    try:
        with store.reading() as s:
            eps = {e.key: (e.path, e.cameras, e.num_steps, e.meta["source_resolution"]) for e in s.scalars(select(Episode))}
        assert all(c == ["front", "right", "top", "side"] and n == 50 and res["front"] == [96, 96]
                   for _, c, n, res in eps.values())
        with store.writing() as s:
            admin, admin_token = add_user(s, "lab-admin", "admin")
            tokens = [add_user(s, f"crowd{i}")[1] for i in range(2)]

        # --- two annotators an episode: one writes what changed, the other agrees, except for two episodes --
        truth = {}
        for key, (path, *_rest) in eps.items():
            ep = read_episode(path)
            truth[key] = procedural_label(ep.states[0], ep.states[-1], 0)
        keys = sorted(eps)
        odd = {keys[0]: "did_nothing", keys[1]: "cant_tell"}
        with TestClient(create_app(settings, store)) as c:
            for i, tok in enumerate(tokens):
                h = {"Authorization": f"Bearer {tok}"}
                for _ in range(EPISODES):
                    t = c.post("/api/tasks/next", headers=h, json={}).json()["task"]
                    key = t["episode"]["key"]
                    assert t["episode"]["source_resolution"]["side"] == [96, 96]
                    body = {"instruction": truth[key]}
                    if i == 1 and key in odd:
                        body = {"instruction": "", odd[key]: True}
                    assert c.post(f"/api/assignments/{t['assignment_id']}/submit", headers=h,
                                  json=body).status_code == 201

            # --- filter and export ---------------------------------------------------------------------------
            rec = export_dataset(store, "franka-sim", tmp_path / "snap",
                                 ExportFilters(sources=["human"], drop_did_nothing=True, drop_cant_tell=True),
                                 created_by="test")
            snap = Snapshot(rec.path)
            assert snap.frames.shape == (EPISODES, 4, 51, 64, 64, 3) and snap.actions.shape == (EPISODES, 50, 5)
            assert len(snap.labels) == 2 * EPISODES - 2  # the two flagged labels are gone
            assert not any(r["did_nothing"] or r["cant_tell"] for r in snap.labels)

            # --- reward: four views through grouped convolutions, noisy positives alpha = 0.25 ---------------
            from lorel.reward import load_reward
            from lorel.reward.train import TrainConfig as RewardConfig
            from lorel.reward.train import train as train_reward

            rw = tmp_path / "reward"
            train_reward(RewardConfig(snapshot=rec.path, out=str(rw), alpha=0.25, steps=3, n_pos=4, eval_every=3,
                                      eval_rows=8, threads=1, device="cpu", test_fraction=0.25, progress=False,
                                      cache_dir=str(tmp_path / "text-cache")))
            scorer = load_reward(rw, cache_dir=tmp_path / "text-cache")
            assert scorer.views == 4 and scorer.config["train"]["alpha"] == 0.25
            convs = [m for m in scorer.model.modules() if isinstance(m, torch.nn.Conv2d)]
            assert convs and all(m.groups == 4 for m in convs)  # one group per camera, as the paper's robot model

            # --- dynamics on the same snapshot --------------------------------------------------------------
            from lorel.dynamics.train import TrainConfig as DynConfig
            from lorel.dynamics.train import train as train_dynamics

            dyn = tmp_path / "dynamics"
            train_dynamics(DynConfig(snapshot=rec.path, out=str(dyn), preset="tiny", steps=4, batch_size=2,
                                     decode_steps=2, val_fraction=0.2, val_episodes=2, eval_every=4, log_every=2,
                                     ckpt_every=4, warmup=1, device="cpu", threads=1, progress=False))

        # --- POST /api/plan, robot preset, four camera images (the plan endpoint needs a planner/admin) ------
        settings = Settings(data_dir=data, reward_checkpoint=rw, dynamics_checkpoint=dyn)
        with TestClient(create_app(settings, store)) as c:
            first = read_episode(eps[keys[2]][0])
            body = {"instruction": truth[keys[2]],
                    "images": [_png(first.frames[cam][10]) for cam in first.cameras],
                    "initial_images": [_png(first.frames[cam][0]) for cam in first.cameras],
                    "options": {"preset": "robot", "samples": 8, "iterations": 2, "seed": 1}}
            r = c.post("/api/plan", json=body, headers={"Authorization": f"Bearer {admin_token}"})
            assert r.status_code == 200, r.text
            out = r.json()
            assert np.asarray(out["actions"]).shape == (5, 5)  # the robot preset: 5-action plans
            assert len(out["predicted_final_images"]) == 4 and 0 <= out["predicted_reward"] <= 1
            assert out["options"]["samples"] == 8 and out["options"]["preset"] == "robot"
            # Three images for a four-camera model: a clear 422.
            r = c.post("/api/plan", json={**body, "images": body["images"][:3]},
                       headers={"Authorization": f"Bearer {admin_token}"})
            assert r.status_code == 422 and "4 camera" in r.json()["detail"]
    finally:
        store.dispose()
