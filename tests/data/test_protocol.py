"""Data protocol: independent reset and action streams; a collection that cannot render stops at once."""

import os
import subprocess
import sys

import numpy as np
import pytest

from lorel.data.collect import (SEED_PROTOCOL, CollectConfig, CollectError, collect, episode_name, episode_streams,
                                rollout_random)
from lorel.data.episode import read_episode
from lorel.envs import LorelTabletopEnv, random_layout


def _dependence(pairs):
    """(agreement of the first x-action's sign with the hand-start branch,
    correlation of the white mug's x offset with the first y-action)."""
    branch, sign, mug_x, a_y = [], [], [], []
    for layout, a in pairs:
        branch.append(np.allclose(layout.hand, [0, 0.5, 0.07]))
        sign.append(a[0] < 0)
        mug_x.append(layout.white_mug[0])
        a_y.append(a[1])
    return np.mean(np.array(branch) == np.array(sign)), abs(np.corrcoef(mug_x, a_y)[0, 1])


def test_first_action_does_not_predict_the_reset():
    pairs = []
    for s in range(2000):
        reset_rng, action_rng = episode_streams(s)
        pairs.append((random_layout(reset_rng), action_rng.uniform(-1, 1, 5)))
    agree, corr = _dependence(pairs)
    # n = 2000: the agreement's s.d. is 0.011 and the correlation's about 0.022.
    assert 0.45 < agree < 0.55 and corr < 0.08
    # The detector does see a shared stream (the old protocol: one generator for both).
    shared = []
    for s in range(2000):
        rng = np.random.default_rng(s)
        layout = random_layout(rng)
        shared.append((layout, np.random.default_rng(s).uniform(-1, 1, 5)))
    agree_old, corr_old = _dependence(shared)
    assert agree_old > 0.95


def test_rollout_draws_reset_and_actions_from_their_own_streams():
    env = LorelTabletopEnv()
    try:
        ep = rollout_random(env, 31, 3)
        reset_rng, action_rng = episode_streams(31)
        expect = np.stack([action_rng.uniform(-1, 1, 5).astype(np.float32) for _ in range(3)])
        assert np.array_equal(ep.actions, expect)
        obs, _ = env.reset(options={"layout": random_layout(reset_rng)})
        assert np.array_equal(obs["state"], ep.states[0])
        assert ep.metadata["seed_protocol"] == SEED_PROTOCOL and ep.metadata["mug_slides"] == env.mug_slides
    finally:
        env.close()


def test_resume_refuses_episodes_of_another_scene_variant(tmp_path):
    collect(CollectConfig(out=str(tmp_path), episodes=1, seed=5, workers=1, steps=2), progress=False)
    assert read_episode(tmp_path / episode_name(5)).metadata["mug_slides"] == "limited"
    with pytest.raises(CollectError, match=episode_name(5) + ".*mug_slides"):
        collect(CollectConfig(out=str(tmp_path), episodes=2, seed=5, workers=1, steps=2, mug_slides="unlimited"),
                progress=False)
    assert not (tmp_path / episode_name(6)).exists()


def test_eval_starts_begin_a_share_of_episodes_at_a_tasks_start(tmp_path):
    """--eval-starts: an episode drawn for it starts from its task's evaluation chain (the hand at the task's
    start), one drawn against it is the protocol's episode of that seed, and the share is recorded and kept."""
    from lorel.data.collect import episode_start
    from lorel.data.snapshot import Snapshot, snapshot_from_folder
    from lorel.envs import TASKS

    picks = [episode_start(s, 0.5) for s in range(400)]
    assert episode_start(3, 0.0) is None and 0.4 < picks.count("collection") / 400 < 0.6
    assert set(picks) == {"collection", *TASKS}
    seed_eval = next(s for s, p in enumerate(picks) if p != "collection")
    seed_coll = picks.index("collection")
    cfg = CollectConfig(out=str(tmp_path / "eps"), episodes=0, seed=0, workers=1, steps=2, eval_starts=0.5)
    env = LorelTabletopEnv()
    try:
        plain = rollout_random(env, seed_coll, 2)
        kept = rollout_random(env, seed_coll, 2, 0.5)
        moved = rollout_random(env, seed_eval, 2, 0.5)
        task = TASKS[picks[seed_eval]]
        env.reset(options={"layout": task.start(episode_streams(seed_eval)[0])})
        start_hand = env.hand
    finally:
        env.close()
    assert np.array_equal(kept.states, plain.states) and np.array_equal(kept.actions, plain.actions)
    assert "start" not in plain.metadata and kept.metadata["start"] == "collection"
    assert moved.metadata["start"] == task.name and moved.metadata["eval_starts"] == 0.5
    assert np.linalg.norm(start_hand - np.asarray(task.hand)) < 0.01
    out = tmp_path / "eps"
    collect(CollectConfig(**{**cfg.__dict__, "episodes": 2, "seed": min(seed_eval, seed_coll)}), progress=False)
    with pytest.raises(CollectError, match="eval_starts"):  # another share does not resume into the folder
        collect(CollectConfig(**{**cfg.__dict__, "episodes": 2, "seed": min(seed_eval, seed_coll),
                                 "eval_starts": 0.25}), progress=False)
    with pytest.raises(CollectError, match="eval_starts=0, this collection uses 0.5"):  # nor a protocol folder
        collect(CollectConfig(out=str(tmp_path / "protocol"), episodes=1, seed=seed_coll, workers=1, steps=2),
                progress=False)
        collect(CollectConfig(**{**cfg.__dict__, "out": str(tmp_path / "protocol"), "episodes": 1,
                                 "seed": seed_coll}), progress=False)
    for bad in (1.5, float("nan")):
        with pytest.raises(CollectError, match="between 0 and 1"):
            CollectConfig(out=str(out), eval_starts=bad)
    snap, _ = snapshot_from_folder(out, tmp_path / "snap")
    manifest = Snapshot(snap).manifest
    assert manifest["starts"] == {"collection": 1, task.name: 1} and manifest["eval_starts"] == [0.5]


@pytest.mark.parametrize("workers", [1, 2])
def test_collect_without_a_renderer_stops_with_one_clear_error(tmp_path, workers):
    env = {**os.environ, "MUJOCO_GL": ""}
    # The timeout is the hang guard: the old pool respawned failing workers forever.
    p = subprocess.run([sys.executable, "-m", "lorel", "collect", "--episodes", "12", "--workers", str(workers),
                        "--out", str(tmp_path / "eps")], env=env, capture_output=True, text=True, timeout=180)
    assert p.returncode == 2, p.stderr[-2000:]
    errors = [line for line in p.stderr.splitlines() if line.startswith("lorel: error:")]
    assert len(errors) == 1 and "MUJOCO_GL=egl" in errors[0] and "could not start" in errors[0]
    assert "MUJOCO_GL=''" in errors[0]  # names the cause
    assert "Traceback" not in p.stderr and "Exception ignored" not in p.stderr
    assert not list((tmp_path / "eps").glob("*.mcap"))


def test_serve_demo_without_a_renderer_stops_with_the_same_error(tmp_path):
    # `lorel serve --demo` collects through the same code before it serves.
    env = {**os.environ, "MUJOCO_GL": "", "LOREL_DATA_DIR": str(tmp_path / "data")}
    p = subprocess.run([sys.executable, "-m", "lorel", "serve", "--demo", "--demo-episodes", "4", "--port", "18937"],
                       env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 2, (p.stdout[-1000:], p.stderr[-2000:])
    errors = [line for line in p.stderr.splitlines() if line.startswith("lorel: error:")]
    assert len(errors) == 1 and "MUJOCO_GL=egl" in errors[0] and "Traceback" not in p.stderr
