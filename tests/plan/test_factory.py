"""The planning factory: versions carry a content hash; a cost leaves shared models as they are."""

from __future__ import annotations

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
    weights = next((run / "best").glob("*.safetensors"))
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1  # one bit of one weight
    weights.write_bytes(bytes(data))
    assert checkpoint_hash(run) != h
    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    assert dyn.version.endswith(f"/sha:{checkpoint_hash(plan_dynamics_ckpt)[:12]}")
