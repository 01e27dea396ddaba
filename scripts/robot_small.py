"""A small run of the paper's robot setting on simulated data (see lorel/data/robotsim.py), with figures.

bags (4 cameras, 50 steps, delta end-effector actions) -> ingest (ROS 2) -> two simulated crowd annotators an
episode through the API -> "did nothing" / "can't tell" filtered -> export -> reward (grouped convolutions,
alpha 0.25) -> dynamics -> POST /api/plan with the robot preset. Writes OUT/summary.json and the reward's
learning_curve.png; every stage is resumable (rerun with the same --out).

The first crowd annotator writes what changed (the procedural description); the second agrees, except that it
says "did nothing" for episodes where nothing moved and "can't tell" on a tenth of the others, so the filter
has something to remove, as on the paper's robot data.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np


def _png(img) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/robot")
    ap.add_argument("--work", default="data/robot-small", help="bags, episodes, store and checkpoints")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--reward-steps", type=int, default=300)
    ap.add_argument("--dynamics-steps", type=int, default=150)
    ap.add_argument("--plans", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch
    from fastapi.testclient import TestClient
    from sqlalchemy import select

    from app.db import Store, upgrade
    from app.export import ExportFilters, export_dataset
    from app.ingest import ingest_folder
    from app.main import create_app
    from app.models import Episode
    from app.settings import Settings
    from app.users import add_user
    from lorel.data.episode import read_episode
    from lorel.data.labels import DO_NOTHING, procedural_label
    from lorel.data.robotsim import RobotSimConfig, ingest_options, simulate_robot_bags
    from lorel.data.ros2 import convert_bags
    from lorel.data.snapshot import Snapshot

    torch.set_num_threads(args.threads)
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict = {"episodes": args.episodes}
    clock = time.perf_counter

    t = clock()
    cfg = RobotSimConfig(out=str(work / "bags"), episodes=args.episodes, seed=5000)
    simulate_robot_bags(cfg)
    figures["simulate_s"] = round(clock() - t, 1)
    t = clock()
    convert_bags(cfg.out, work / "episodes", ingest_options(cfg))
    figures["convert_s"] = round(clock() - t, 1)

    settings = Settings(data_dir=work / "store")
    upgrade(settings.database_url)
    store = Store(settings)
    rep = ingest_folder(store, work / "episodes", dataset="franka-sim")
    with store.reading() as s:
        eps = {e.key: e.path for e in s.scalars(select(Episode))}
    with store.writing() as s:
        names = [f"crowd{i}" for i in range(2)]
        tokens = []
        for n in names:
            try:
                tokens.append(add_user(s, n)[1])
            except ValueError:  # a rerun: the annotators exist and have labelled already
                tokens = []
                break
    truth = {k: procedural_label(read_episode(p).states[0], read_episode(p).states[-1], 0) for k, p in eps.items()}
    rng = np.random.default_rng(0)
    with TestClient(create_app(settings, store)) as c:
        for i, tok in enumerate(tokens):
            h = {"Authorization": f"Bearer {tok}"}
            while True:
                r = c.post("/api/tasks/next", headers=h, json={}).json()
                if not r["task"]:
                    break
                key = r["task"]["episode"]["key"]
                body = {"instruction": truth[key]}
                if i == 1 and truth[key] == DO_NOTHING:
                    body = {"instruction": "", "did_nothing": True}
                elif i == 1 and rng.random() < 0.1:
                    body = {"instruction": "", "cant_tell": True}
                c.post(f"/api/assignments/{r['task']['assignment_id']}/submit", headers=h, json=body)
    snap_dir = work / "snapshot"
    if not (snap_dir / "manifest.json").exists():
        export_dataset(store, "franka-sim", snap_dir, ExportFilters(sources=["human"], drop_did_nothing=True,
                                                                     drop_cant_tell=True), created_by="robot_small")
    snap = Snapshot(snap_dir)
    figures.update(ingested=rep.added + rep.already_present, label_rows_kept=len(snap.labels),
                   label_rows_written=2 * len(eps), unique_instructions=len({r["instruction"] for r in snap.labels}),
                   snapshot_frames=list(snap.frames.shape))

    from lorel.dynamics.train import TrainConfig as DynConfig
    from lorel.dynamics.train import train as train_dynamics
    from lorel.reward.train import TrainConfig as RewardConfig
    from lorel.reward.train import train as train_reward

    t = clock()
    rw = work / "reward"
    rsum = train_reward(RewardConfig(snapshot=str(snap_dir), out=str(rw), alpha=0.25, steps=args.reward_steps,
                                     n_pos=16, eval_every=max(1, args.reward_steps // 6), eval_rows=64,
                                     threads=args.threads, device="cpu", test_fraction=0.2))
    figures["reward_train_s"] = round(clock() - t, 1)
    figures["reward"] = {k: v for k, v in rsum.items() if isinstance(v, (int, float, str, dict)) and k != "out"}
    shutil.copy(rw / "learning_curve.png", out / "reward_learning_curve.png")
    t = clock()
    dyn = work / "dynamics"
    dsum = train_dynamics(DynConfig(snapshot=str(snap_dir), out=str(dyn), preset="tiny", steps=args.dynamics_steps,
                                    batch_size=4, val_fraction=0.2, val_episodes=4, eval_every=50, ckpt_every=50,
                                    device="cpu", threads=args.threads), resume=(dyn / "last").exists())
    figures["dynamics_train_s"] = round(clock() - t, 1)
    figures["dynamics"] = {k: v for k, v in dsum.items() if isinstance(v, (int, float, str)) and k != "out"}

    settings = Settings(data_dir=work / "store", reward_checkpoint=rw, dynamics_checkpoint=dyn)
    with store.writing() as s:
        _, admin = add_user(s, f"admin-{int(time.time())}", "admin")
    lat, rewards = [], []
    with TestClient(create_app(settings, store)) as c:
        for k in sorted(eps)[: args.plans]:
            ep = read_episode(eps[k])
            body = {"instruction": truth[k] if truth[k] != DO_NOTHING else "open drawer",
                    "images": [_png(ep.frames[cam][0]) for cam in ep.cameras], "options": {"preset": "robot"}}
            t = clock()
            r = c.post("/api/plan", json=body, headers={"Authorization": f"Bearer {admin}"})
            lat.append(clock() - t)
            if r.status_code != 200:
                print(r.text, file=sys.stderr)
                return 1
            rewards.append(r.json()["predicted_reward"])
    figures["plan"] = {"preset": "robot (48 samples x 5 actions, 3 iterations)", "requests": len(lat),
                       "latency_s_median": round(float(np.median(lat)), 3), "predicted_reward_mean":
                       round(float(np.mean(rewards)), 3)}
    store.dispose()
    (out / "summary.json").write_text(json.dumps(figures, indent=2, default=str))
    print(json.dumps(figures, indent=2, default=str))
    return 0


if __name__ == "__main__":
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # an entry point: the library leaves the GL backend to its caller
    sys.exit(main())
