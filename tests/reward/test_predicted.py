"""Training toward predicted frames: the dynamics model's last frames, their cache, and where they replace real ones."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from lorel.core.loop import TrainingError
from lorel.data.snapshot import Snapshot
from lorel.dynamics import load_dynamics
from lorel.reward.predicted import CACHE, CACHE_META, PredictedFramesError, predicted_finals
from lorel.reward.sampler import DIFFERENT, FLIPPED, POSITIVE, gather_frames
from lorel.reward.train import PRED_FIELDS, Trainer, train


@pytest.fixture(scope="module")
def dynamics_run(sim_snapshot_path, tmp_path_factory):
    """A real dynamics model of the tiny preset, trained a few steps (its predictions differ from real frames)."""
    from lorel.dynamics.train import TrainConfig, train as train_dynamics

    out = tmp_path_factory.mktemp("pred-dyn") / "tiny"
    train_dynamics(TrainConfig(snapshot=str(sim_snapshot_path), out=str(out), preset="tiny", steps=6, batch_size=4,
                               decode_steps=2, val_fraction=0.1, val_episodes=4, eval_every=6, log_every=3,
                               ckpt_every=6, warmup=2, device="cpu", threads=1, progress=False))
    return out


def test_predicted_last_frames_are_the_models_rollout_and_are_cached(sim_snapshot_path, dynamics_run, tmp_path):
    snap = Snapshot(sim_snapshot_path)
    frames, digest = predicted_finals(snap, dynamics_run, tmp_path)
    n, v, t, h, w = snap.frames.shape[:5]
    assert frames.shape == (n, v, h, w, 3) and frames.dtype == np.uint8 and len(digest) == 64
    # the same frames as the model's full forward pass, last step, from each episode's first frame and actions
    model = load_dynamics(dynamics_run).model
    rows = np.array([0, 7, n - 1])
    first = torch.from_numpy(np.asarray(snap.frames[rows, :, 0])).movedim(-1, -3).float() / 255
    with torch.no_grad():
        ref = model(first, torch.from_numpy(np.array(snap.actions[rows], np.float32)))[:, -1]
    ref = ref.clamp(0, 1).mul(255).movedim(-3, -1).numpy()
    assert np.abs(frames[rows].astype(np.float32) - ref).max() <= 0.5 + 1e-3
    assert not np.array_equal(frames, np.asarray(snap.frames[:, :, -1]))  # a prediction, not the real frame
    meta = json.loads((tmp_path / CACHE_META).read_text())
    assert meta["snapshot"] == snap.content_hash and meta["dynamics"] == digest
    # a second call reads the cache; a cache made for another model is recomputed
    stamp = (tmp_path / CACHE).stat().st_mtime_ns
    again, _ = predicted_finals(snap, dynamics_run, tmp_path)
    assert (tmp_path / CACHE).stat().st_mtime_ns == stamp and np.array_equal(again, frames)
    (tmp_path / CACHE_META).write_text(json.dumps({**meta, "dynamics": "0" * 64}))
    np.save(tmp_path / CACHE, np.zeros_like(frames))
    fresh, _ = predicted_finals(snap, dynamics_run, tmp_path)
    assert np.array_equal(fresh, frames) and json.loads((tmp_path / CACHE_META).read_text()) == meta


def test_bad_dynamics_checkpoints_are_named(sim_snapshot_path, tiny_run, tmp_path):
    snap = Snapshot(sim_snapshot_path)
    with pytest.raises(PredictedFramesError, match="nothing"):
        predicted_finals(snap, tmp_path / "nothing", tmp_path)
    with pytest.raises(PredictedFramesError, match="dynamics"):
        predicted_finals(snap, tiny_run, tmp_path)  # a reward checkpoint
    assert not (tmp_path / CACHE).exists() and not (tmp_path / CACHE_META).exists()


def test_predicted_frames_replace_the_last_frame_wherever_it_sits(sim_snapshot_path, dynamics_run, text_cache_dir,
                                                                  tmp_path, tiny_config):
    cfg = tiny_config(sim_snapshot_path, tmp_path / "run", text_cache_dir, n_pos=16, predicted_frames=str(dynamics_run),
                      predicted_share=0.5)
    fam = Trainer(cfg).family
    last = fam.data.num_frames - 1
    batch = fam.sampler.sample(np.random.default_rng(3))
    real0, real = gather_frames(fam.data.frames, batch)
    pred = fam.predicted[batch.episode]
    s0, s = (x.numpy() for x in fam.frames_to_device(batch, "all"))
    flipped = batch.kind == FLIPPED
    assert set(batch.kind) == {POSITIVE, DIFFERENT, FLIPPED} and (batch.t_second[~flipped] == last).all()
    assert np.array_equal(s[~flipped], pred[~flipped]) and np.array_equal(s0[~flipped], real0[~flipped])
    assert np.array_equal(s0[flipped], pred[flipped]) and np.array_equal(s[flipped], real[flipped])
    # a share of them in training, drawn per pair and alike for every kind
    s0, s = (x.numpy() for x in fam.frames_to_device(batch, "share", np.random.default_rng(0)))
    took = np.where(flipped, (s0 == pred).reshape(len(s0), -1).all(1), (s == pred).reshape(len(s), -1).all(1))
    expect = np.random.default_rng(0).random(len(batch)) < 0.5
    assert np.array_equal(took, expect) and 0 < took.sum() < len(took)
    s0, s = (x.numpy() for x in fam.frames_to_device(batch))
    assert np.array_equal(s0, real0) and np.array_equal(s, real)


def test_training_toward_predicted_frames_logs_and_selects_on_them(sim_snapshot_path, dynamics_run, text_cache_dir,
                                                                   tmp_path, tiny_config):
    out = tmp_path / "run"
    summary = train(tiny_config(sim_snapshot_path, out, text_cache_dir, predicted_frames=str(dynamics_run),
                                select="pred_bal_acc"))
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert all(f"val_pred_{k}" in rows[0] for k in PRED_FIELDS)
    assert all(rows[i]["val_pred_bal_acc"] not in ("", None) for i in range(len(rows)))
    best = json.loads((out / "best" / "config.json").read_text())
    top = max(float(r["val_pred_bal_acc"]) for r in rows)
    assert best["best"]["metric"] == "val_pred_bal_acc" and best["step"] == next(
        int(r["step"]) for r in rows if float(r["val_pred_bal_acc"]) == top)
    meta = json.loads((out / CACHE_META).read_text())
    assert best["data"]["predicted_frames"] == {"dynamics_hash": meta["dynamics"], "share": 0.5}
    assert set(summary["test"]) >= {"bal_acc", "pred_bal_acc", "pred_auc"}
    # the real-frame and predicted-frame figures are two measurements, not one copied
    assert any(r["val_pred_loss"] != r["val_loss"] for r in rows)


def test_predicted_frame_settings_are_checked(sim_snapshot_path, dynamics_run, text_cache_dir, tmp_path, tiny_config):
    with pytest.raises(TrainingError, match="needs --predicted-frames"):
        train(tiny_config(sim_snapshot_path, tmp_path / "a", text_cache_dir, select="pred_auc"))
    with pytest.raises(TrainingError, match="predicted_share"):
        train(tiny_config(sim_snapshot_path, tmp_path / "b", text_cache_dir, predicted_frames=str(dynamics_run),
                          predicted_share=0.0))
    with pytest.raises(TrainingError, match="missing"):
        train(tiny_config(sim_snapshot_path, tmp_path / "c", text_cache_dir,
                          predicted_frames=str(tmp_path / "missing")))


def test_report_scores_held_out_pairs_on_predicted_frames(sim_snapshot_path, tiny_run, dynamics_run, tmp_path,
                                                          text_cache_dir, monkeypatch, capsys):
    from lorel.cli import main
    from lorel.core.split import recorded_split
    from lorel.envs import TASKS
    from lorel.reward import load_reward
    from lorel.reward.report import reward_report
    from lorel.reward.sampler import RewardData, eval_pairs

    monkeypatch.setenv("LOREL_CACHE_DIR", str(text_cache_dir))
    rep = reward_report(tiny_run, tmp_path / "rep", fresh_episodes=0, top=3, progress=False,
                        predicted_frames=dynamics_run)
    pf = rep["predicted_frames"]
    assert pf["held_out"]["pairs"] == rep["held_out"]["pairs"] and set(pf["rankings"]) == {
        t.instruction for t in TASKS.values()}
    # the positives' accuracy, recomputed here from the scorer on the predicted last frames
    scorer = load_reward(tiny_run, cache_dir=text_cache_dir)
    cfg = json.loads((tiny_run / "best" / "config.json").read_text())
    data = RewardData(sim_snapshot_path, split=recorded_split(cfg["split"], 48))
    ev = eval_pairs(data, "test", seed=cfg["train"]["split_seed"] + 3)
    pos = ev.subset(ev.kind == POSITIVE)
    s0, _ = gather_frames(data.frames, pos)
    pred, _ = predicted_finals(Snapshot(sim_snapshot_path), dynamics_run, tmp_path / "rep")
    r = scorer.score(s0, np.asarray(pred[pos.episode]), scorer.encode([data.instructions[i] for i in pos.instruction]))
    assert pf["held_out"]["acc_positive"] == pytest.approx(float((r > 0.5).float().mean()), abs=1e-4)
    assert main(["reward", "report", "--checkpoint", str(tiny_run), "--out", str(tmp_path / "o"), "--fresh-episodes",
                 "0", "--predicted-frames", str(tmp_path / "no-model")]) == 2
    assert "no-model" in capsys.readouterr().err
