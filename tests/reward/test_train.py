"""Training: run folder contents, checkpoint round trip, exact resume, ablations, -PM, multi-camera."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lorel.data.episode import Episode, read_episode, write_episode
from lorel.data.snapshot import EpisodeRef, LabelRow, write_snapshot
from lorel.reward import load_checkpoint, load_reward, save_checkpoint
from lorel.reward.checkpoint import CheckpointError, find_checkpoint, load_train_state
from lorel.core.split import recorded_split
from lorel.reward.sampler import RewardData, eval_pairs, gather_frames
from lorel.reward.train import RewardFamily, binary_metrics, train
from lorel.text import ScratchTextEncoder


def _rows(run):
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_run_folder(tiny_run, sim_snapshot_path):
    for name in ("best/model.safetensors", "best/config.json", "last/model.safetensors", "last/config.json",
                 "last/train_state.pt", "metrics.csv", "learning_curve.png", "summary.json"):
        assert (tiny_run / name).is_file(), name
    assert not (tiny_run / "best" / "train_state.pt").exists()
    rows = _rows(tiny_run)
    assert [int(r["step"]) for r in rows] == [2, 4]
    assert list(rows[0].keys()) == ["step", "examples", "elapsed_s", *RewardFamily.train_fields,
                                    *(f"val_{k}" for k in RewardFamily.val_fields)]
    assert int(rows[-1]["examples"]) == 4 * 12
    cfg = json.loads((tiny_run / "last" / "config.json").read_text())
    assert cfg["model_class"] == "RewardClassifier" and cfg["format"] == "lorel-checkpoint/2"
    assert cfg["family"] == "reward"
    assert cfg["text_encoder"]["name"] == "sentence-transformers/all-MiniLM-L6-v2"
    assert cfg["text_encoder"]["dim"] == 384
    snap = json.loads((sim_snapshot_path / "manifest.json").read_text())
    assert cfg["snapshot"]["content_hash"] == snap["content_hash"]
    assert cfg["snapshot"]["mug_slides"] == snap["mug_slides"] == "limited"  # the scene the data came from
    assert cfg["train"]["lr"] == 1e-3 and cfg["step"] == 4
    assert set(cfg["val"]) >= {"acc", "bal_acc", "precision", "recall", "left_prior"}
    # best/ is chosen on validation balanced accuracy (the first step that reached the maximum)
    best = json.loads((tiny_run / "best" / "config.json").read_text())
    best_bal = max(float(r["val_bal_acc"]) for r in rows)
    assert best["best"]["metric"] == "val_bal_acc" and best["val"]["bal_acc"] == pytest.approx(best_bal)
    first_best = next(int(r["step"]) for r in rows if float(r["val_bal_acc"]) == best_bal)
    assert best["step"] == first_best
    # validation and test episodes are disjoint; the summary reports best/ on the test split
    sp = cfg["split"]
    assert len(sp["test_episodes"]) == 12 and len(sp["val_episodes"]) == 5
    assert not set(sp["test_episodes"]) & set(sp["val_episodes"])
    summary = json.loads((tiny_run / "summary.json").read_text())
    assert summary["test_step"] == best["step"] and set(summary["test"]) >= {"acc", "bal_acc"}
    assert isinstance(summary["left_prior"], bool)


def test_checkpoint_round_trip(tiny_run, tmp_path, text_cache_dir):
    model, cfg, folder = load_checkpoint(tiny_run, "last")
    assert folder == tiny_run / "last"
    saved = load_file(tiny_run / "last" / "model.safetensors")
    assert all(torch.equal(saved[k], v) for k, v in model.state_dict().items())
    cfg = {k: v for k, v in cfg.items() if k not in ("format", "model_class")}
    save_checkpoint(tmp_path / "copy", model, cfg)
    again, cfg2, _ = load_checkpoint(tmp_path / "copy")
    assert all(torch.equal(again.state_dict()[k], v) for k, v in model.state_dict().items())
    assert cfg2["train"] == cfg["train"]
    # The scorer built from the checkpoint agrees with the model on snapshot pairs.
    scorer = load_reward(tmp_path / "copy", cache_dir=text_cache_dir)
    data = RewardData(cfg["snapshot"]["path"], split=recorded_split(cfg["split"], 48))
    ev = eval_pairs(data, "test")
    s0, s = gather_frames(data.frames, ev)
    emb = scorer.encode([data.instructions[i] for i in ev.instruction])
    r = scorer.score(s0, s, emb)
    model.eval()
    with torch.no_grad():
        ref = torch.sigmoid(model(torch.from_numpy(s0).permute(0, 1, 4, 2, 3).float() / 255,
                                  torch.from_numpy(s).permute(0, 1, 4, 2, 3).float() / 255, emb))
    assert torch.allclose(r, ref, atol=1e-6)
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_reward(tmp_path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_reward(tmp_path / "nothing")


def test_resume_is_exact(sim_snapshot_path, text_cache_dir, tmp_path, tiny_config):
    straight = tmp_path / "straight"
    train(tiny_config(sim_snapshot_path, straight, text_cache_dir, steps=6, eval_every=3))
    split = tmp_path / "split"
    train(tiny_config(sim_snapshot_path, split, text_cache_dir, steps=3, eval_every=3))
    assert load_train_state(split / "last")["step"] == 3
    with pytest.raises(CheckpointError, match="--resume"):
        train(tiny_config(sim_snapshot_path, split, text_cache_dir, steps=6, eval_every=3))
    train(tiny_config(sim_snapshot_path, split, text_cache_dir, steps=6, eval_every=3, resume=True))
    a = load_file(straight / "last" / "model.safetensors")
    b = load_file(split / "last" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    sa, sb = load_train_state(straight / "last"), load_train_state(split / "last")
    assert sa["step"] == sb["step"] == 6
    assert sa["optimizer"]["state"][0]["exp_avg"].equal(sb["optimizer"]["state"][0]["exp_avg"])
    ra, rb = _rows(straight), _rows(split)
    assert len(ra) == len(rb) == 2
    for x, y in zip(ra, rb):
        assert {k: v for k, v in x.items() if k != "elapsed_s"} == {k: v for k, v in y.items() if k != "elapsed_s"}


def test_ablations_and_scratch_text_encoder(sim_snapshot_path, text_cache_dir, tmp_path, tiny_config):
    run = tmp_path / "pm"
    train(tiny_config(sim_snapshot_path, run, text_cache_dir, steps=2, eval_every=2, pretrained_lm=False,
                      flipped_negatives=False, filter_do_nothing="off", alpha=0.2, augment=False,
                      hard_negatives=0.5))
    cfg = json.loads((run / "best" / "config.json").read_text())
    assert cfg["text_encoder"]["kind"] == "scratch" and "do" in cfg["text_encoder"]["vocab"]
    hp = cfg["train"]
    assert (hp["pretrained_lm"], hp["flipped_negatives"], hp["filter_do_nothing"]) == (False, False, "off")
    assert hp["hard_negatives"] == 0.5
    scorer = load_reward(run)
    assert scorer.text_encoder is None  # no pretrained model involved
    emb = scorer.encode(["open drawer", "do nothing", "spin the nozzle"])
    assert emb.shape == (3, 128)
    s = np.zeros((3, 64, 64, 3), np.uint8)
    r = scorer.score(s, s, emb)
    assert r.shape == (3,) and ((r >= 0) & (r <= 1)).all()
    # The scratch encoder was trained with the classifier: its weights moved away from their seeded init.
    model, _, _ = load_checkpoint(run)
    torch.manual_seed(0)
    init = ScratchTextEncoder(cfg["text_encoder"]["vocab"], dim=128)
    assert not torch.equal(model.text.gru.weight_hh_l0, init.gru.weight_hh_l0)
    assert torch.allclose(model.text.gru.weight_hh_l0, init.gru.weight_hh_l0, atol=0.01)


def test_multi_camera_training(sim_episode_dir, text_cache_dir, tmp_path, tiny_config):
    """Two views per frame (the second a mirrored copy): grouped conv end to end."""
    refs, rows = [], []
    for p in sorted(sim_episode_dir.glob("*.mcap"))[:16]:
        ep = read_episode(p)
        (cam, fr), = ep.frames.items()
        two = Episode(frames={cam: fr, "mirror": np.ascontiguousarray(fr[:, :, ::-1])}, actions=ep.actions,
                      states=ep.states, metadata=ep.metadata)
        out = tmp_path / "eps" / p.name
        out.parent.mkdir(exist_ok=True)
        write_episode(out, two)
        refs.append(EpisodeRef(p.stem, str(out)))
        rows.append(LabelRow(p.stem, ep.metadata["procedural_label"],
                             did_nothing=ep.metadata["procedural_label"] == "do nothing"))
    snap = write_snapshot(tmp_path / "snap", refs, rows, progress=False)
    run = tmp_path / "run"
    train(tiny_config(snap, run, text_cache_dir, steps=2, eval_every=2, test_fraction=0.3))
    scorer = load_reward(run, cache_dir=text_cache_dir)
    assert scorer.views == 2 and scorer.model.encoder.conv[0].groups == 2
    x = np.zeros((4, 2, 64, 64, 3), np.uint8)
    assert scorer.score(x, x, scorer.encode(["open drawer"])[0]).shape == (4,)
    assert json.loads((run / "best" / "config.json").read_text())["cameras"] == [cam, "mirror"]


def test_find_checkpoint_survives_an_interrupted_swap(tiny_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    run.mkdir()
    shutil.copytree(tiny_run / "last", run / ".last.old-123")  # the crash left only the previous copy
    assert find_checkpoint(run, "last") == run / ".last.old-123"


def test_left_prior_says_whether_a_classifier_separates_the_classes():
    y = torch.tensor([1.0] * 40 + [0.0] * 80)
    stuck = binary_metrics(torch.full((120,), -0.69), y)  # the class prior, whatever the input
    assert stuck["left_prior"] == 0.0 and stuck["bal_acc"] == 0.5 and stuck["acc"] == pytest.approx(2 / 3)
    g = torch.Generator().manual_seed(0)
    noise = binary_metrics(torch.randn(120, generator=g) * 0.1 - 0.7, y)  # varies, but not with the label
    assert noise["left_prior"] == 0.0
    # ranks every positive above every negative but has not crossed 0.5 yet: left the prior, bal_acc still 0.5
    ranked = binary_metrics(torch.cat([torch.full((40,), -0.3), torch.full((80,), -1.0)]), y)
    assert ranked["auc"] == 1.0 and ranked["bal_acc"] == 0.5 and ranked["left_prior"] == 1.0
    weak = binary_metrics(torch.cat([torch.randn(40, generator=g) + 0.8, torch.randn(80, generator=g)]), y)
    assert weak["left_prior"] == 1.0 and 0.6 < weak["auc"] < 0.9


def _weights(run):
    return load_file(run / "last" / "model.safetensors")


def test_prefetching_the_next_batch_changes_nothing(sim_snapshot_path, text_cache_dir, tmp_path, tiny_config):
    """The background thread prepares step k+1 from step k+1's own streams: the same run, bit for bit."""
    runs = {}
    for prefetch in (True, False):
        runs[prefetch] = tmp_path / f"prefetch-{prefetch}"
        train(tiny_config(sim_snapshot_path, runs[prefetch], text_cache_dir, steps=5, eval_every=5,
                          prefetch=prefetch, precision="fp32"))
    arithmetic = {p: json.loads((runs[p] / "summary.json").read_text())["arithmetic"] for p in runs}
    from lorel.core.loop import usable_cpus

    # threads=1: the thread runs wherever a second core is left for it
    assert arithmetic[True]["prefetch"] is (usable_cpus() > 1) and arithmetic[False]["prefetch"] is False
    a, b = _weights(runs[True]), _weights(runs[False])
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _rows(runs[True])[-1]["batch_loss"] == _rows(runs[False])[-1]["batch_loss"]


def test_precision_switch(sim_snapshot_path, text_cache_dir, tmp_path, tiny_config):
    from lorel.core.loop import TrainingError
    from lorel.core.precision import cpu_bf16_flags, resolve_precision

    assert resolve_precision("auto", "cpu") == ("bf16" if cpu_bf16_flags() else "fp32")
    out = {}
    for p in ("bf16", "fp32"):
        out[p] = tmp_path / p
        summary = train(tiny_config(sim_snapshot_path, out[p], text_cache_dir, steps=3, eval_every=3, precision=p))
        assert summary["arithmetic"]["precision"] == p
        assert json.loads((out[p] / "summary.json").read_text())["arithmetic"]["precision"] == p
    a, b = _weights(out["bf16"]), _weights(out["fp32"])
    # fp32 master weights either way (the checkpoint format does not change), but the arithmetic differs
    assert all(a[k].dtype == torch.float32 for k in a)
    assert any(not torch.equal(a[k], b[k]) for k in a)
    close = [torch.allclose(a[k], b[k], rtol=0.05, atol=0.05) for k in a]
    assert all(close)
    with pytest.raises(TrainingError, match="precision must be one of"):
        train(tiny_config(sim_snapshot_path, tmp_path / "bad", text_cache_dir, precision="fp8"))


def test_weight_average(sim_snapshot_path, text_cache_dir, tmp_path, tiny_config):
    """--ema: the checkpoints hold the moving average of the weights, training itself is unchanged, and the
    average is the one the decay schedule defines (checked against plain runs of 0, 1 and 2 steps)."""
    from lorel.core.loop import TrainingError

    plain = {}
    for n in (0, 1, 2):
        plain[n] = tmp_path / f"plain{n}"
        train(tiny_config(sim_snapshot_path, plain[n], text_cache_dir, steps=n, eval_every=1, precision="fp32"))
    avg = tmp_path / "avg"
    summary = train(tiny_config(sim_snapshot_path, avg, text_cache_dir, steps=2, eval_every=1, precision="fp32",
                                ema=0.5))
    assert summary["ema"] == 0.5
    w = {n: _weights(plain[n]) for n in plain}
    trained = load_train_state(avg / "last")["trained_weights"]
    saved = _weights(avg)
    for k in trained:  # the optimiser's weights are those of the plain run
        assert torch.equal(trained[k], w[2][k]), k
    d1, d2 = min(0.5, 2 / 11), min(0.5, 3 / 12)
    changed = 0
    for k in saved:
        expect = torch.lerp(torch.lerp(w[0][k], w[1][k], 1 - d1), w[2][k], 1 - d2)
        assert torch.allclose(saved[k], expect, atol=1e-6, rtol=1e-5), k
        changed += not torch.equal(saved[k], w[2][k])
    assert changed > 0
    assert _rows(avg)[-1]["batch_loss"] == _rows(plain[2])[-1]["batch_loss"]

    # a resumed averaged run is the uninterrupted one
    straight, split = tmp_path / "straight", tmp_path / "split"
    train(tiny_config(sim_snapshot_path, straight, text_cache_dir, steps=4, eval_every=2, ema=0.9))
    train(tiny_config(sim_snapshot_path, split, text_cache_dir, steps=2, eval_every=2, ema=0.9))
    train(tiny_config(sim_snapshot_path, split, text_cache_dir, steps=4, eval_every=2, ema=0.9, resume=True))
    a, b = _weights(straight), _weights(split)
    assert all(torch.equal(a[k], b[k]) for k in a)
    ta, tb = (load_train_state(r / "last")["trained_weights"] for r in (straight, split))
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    # runs are resumed with the setting they were trained with
    with pytest.raises(CheckpointError, match="ema"):
        train(tiny_config(sim_snapshot_path, split, text_cache_dir, steps=6, eval_every=2, resume=True))
    with pytest.raises(CheckpointError, match="cannot resume with ema=0.9; the run used 0.0"):
        train(tiny_config(sim_snapshot_path, plain[2], text_cache_dir, steps=3, eval_every=1, precision="fp32",
                          ema=0.9, resume=True))
    cfg_file = plain[2] / "last" / "config.json"  # a run from before the setting existed
    cfg = json.loads(cfg_file.read_text())
    del cfg["train"]["ema"]
    cfg_file.write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="trained without --ema"):
        train(tiny_config(sim_snapshot_path, plain[2], text_cache_dir, steps=3, eval_every=1, precision="fp32",
                          ema=0.9, resume=True))
    with pytest.raises(TrainingError, match="ema must be in"):
        train(tiny_config(sim_snapshot_path, tmp_path / "bad", text_cache_dir, ema=1.0))
