"""The planning factory: versions carry a content hash; a cost leaves shared models as they are."""

from __future__ import annotations

import json
import shutil

import torch

from lorel.plan import LearnedDynamics, LorelRewardCost
from lorel.plan.factory import build_cost, checkpoint_folder, checkpoint_hash, load_reward_for_planning


def _conv_weights(model):
    return [m.weight for m in model.modules() if isinstance(m, torch.nn.Conv2d)]


def test_a_cost_does_not_change_the_layout_of_a_shared_model(plan_reward_run, plan_text_cache):
    from lorel.reward import load_reward

    scorer = load_reward(plan_reward_run, cache_dir=plan_text_cache)
    before = [w.is_contiguous() for w in _conv_weights(scorer.model)]
    LorelRewardCost(scorer, "open drawer")
    assert [w.is_contiguous() for w in _conv_weights(scorer.model)] == before
    # the factory, which owns the models it loads, sets the fast layout once
    loaded = load_reward_for_planning(plan_reward_run, cache_dir=plan_text_cache)
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in _conv_weights(loaded.scorer.model))
    cost = build_cost("lorel", instruction="open drawer", reward=loaded)
    assert cost.version == loaded.version and "/sha:" in loaded.version


def test_versions_tell_retrained_models_apart(plan_reward_run, plan_dynamics_ckpt, tmp_path):
    run = tmp_path / "reward"
    shutil.copytree(plan_reward_run, run)
    assert checkpoint_folder(run) == run / "best"
    h = checkpoint_hash(run)
    assert h == checkpoint_hash(plan_reward_run)  # same files, same hash, wherever they are
    (run / "best" / "train_state.pt").write_bytes(b"optimiser moments")  # not model content
    assert checkpoint_hash(run) == h
    # the run record in config.json is not model content either: a training repeated exactly, from another
    # folder, at another speed, or resumed, writes the same weights and must keep its trials (issue 11)
    cfg_path = run / "best" / "config.json"
    original = cfg_path.read_text()
    cfg = json.loads(original)
    assert "elapsed_s" in cfg and isinstance(cfg.get("train"), dict)
    cfg["elapsed_s"] = cfg["elapsed_s"] + 1234.5
    cfg["device"], cfg["world_size"] = "cuda", 1
    cfg["train"].update(out="/elsewhere/reward_s0", threads=7, resume=True, max_minutes=5.0)
    if isinstance(cfg.get("snapshot"), dict):
        cfg["snapshot"]["path"] = "/moved/snapshot"
    cfg_path.write_text(json.dumps(cfg, indent=4))
    assert checkpoint_hash(run) == h
    # what the model is stays in: its settings, the data it saw, how it was trained
    for key, value in (("model", {**cfg["model"], "_changed": 1}), ("step", cfg["step"] + 1)):
        cfg_path.write_text(json.dumps({**cfg, key: value}))
        assert checkpoint_hash(run) != h, key
    cfg_path.write_text(json.dumps({**cfg, "train": {**cfg["train"], "lr": 0.5}}))
    assert checkpoint_hash(run) != h
    if isinstance(cfg.get("snapshot"), dict):
        cfg_path.write_text(json.dumps({**cfg, "snapshot": {**cfg["snapshot"], "content_hash": "0" * 64}}))
        assert checkpoint_hash(run) != h
    cfg_path.write_text(original)
    assert checkpoint_hash(run) == h
    weights = next((run / "best").glob("*.safetensors"))
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1  # one bit of one weight
    weights.write_bytes(bytes(data))
    assert checkpoint_hash(run) != h
    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    assert dyn.version.endswith(f"/sha:{checkpoint_hash(plan_dynamics_ckpt)[:12]}")

