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


def _rewrite_header(path, edit):
    """Rewrite a safetensors file's JSON header through ``edit`` (tensor data untouched), padded as the format
    asks (the header's length a multiple of 8)."""
    from lorel.core.checkpoint import read_safetensors_header

    with open(path, "rb") as f:
        header, data = edit(read_safetensors_header(f)), f.read()
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(len(text).to_bytes(8, "little") + text + data)


def test_the_hash_ignores_the_order_of_a_safetensors_header(plan_reward_run, tmp_path):
    """The safetensors writer orders the metadata map differently from one save to the next; one model saved
    twice must keep one hash, while a changed metadata value or tensor entry must not."""
    run = tmp_path / "reward"
    shutil.copytree(plan_reward_run, run)
    weights = next((run / "best").glob("*.safetensors"))
    h = checkpoint_hash(run)

    def reverse(header):
        out = {k: header[k] for k in reversed(list(header))}
        out["__metadata__"] = {k: v for k, v in reversed(list(header["__metadata__"].items()))}
        return out

    before = weights.read_bytes()
    _rewrite_header(weights, reverse)
    assert weights.read_bytes() != before and checkpoint_hash(run) == h
    _rewrite_header(weights, lambda hd: {**hd, "__metadata__": {**hd["__metadata__"], "step": "999"}})
    assert checkpoint_hash(run) != h
    weights.write_bytes(before)
    name = next(k for k in json.loads(before[8:8 + int.from_bytes(before[:8], "little")]) if k != "__metadata__")

    def rename(header):
        return {("renamed" if k == name else k): v for k, v in header.items()}

    _rewrite_header(weights, rename)
    assert checkpoint_hash(run) != h


def test_a_training_repeated_exactly_is_the_same_model(sim_snapshot_path, plan_text_cache, plan_reward_run,
                                                          tmp_path):
    """Retrained from the same seed into another folder, the reward's tensors are the same to the bit; its
    content hash (and so every evaluated trial's identity) must be too, and another seed's must not be; the weight
    files are byte-for-byte equal (lorel.core.checkpoint.save_safetensors)."""
    from safetensors.torch import load_file

    from lorel.reward.train import TrainConfig, train

    def run(name, seed):
        out = tmp_path / name
        train(TrainConfig(snapshot=str(sim_snapshot_path), out=str(out), steps=4, n_pos=4, eval_every=2,
                          eval_rows=16, threads=1, device="cpu", cache_dir=str(plan_text_cache), progress=False,
                          test_fraction=0.25, seed=seed))
        return out

    again, other = run("again", 0), run("other_seed", 1)
    cfg = json.loads((plan_reward_run / "best" / "config.json").read_text())
    cfg_again = json.loads((again / "best" / "config.json").read_text())
    assert cfg["train"]["out"] != cfg_again["train"]["out"]
    mine, theirs = (load_file(str(r / "best" / "model.safetensors")) for r in (again, plan_reward_run))
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)
    assert (again / "best" / "model.safetensors").read_bytes() == (plan_reward_run / "best" /
                                                                    "model.safetensors").read_bytes()
    assert checkpoint_hash(again) == checkpoint_hash(plan_reward_run)
    assert checkpoint_hash(other) != checkpoint_hash(plan_reward_run)


def test_a_model_saved_twice_is_one_file(tmp_path):
    """save_safetensors sorts the header that safetensors' writer orders at random, so the bytes repeat; any
    safetensors reader loads the file, with its tensors and metadata."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    from lorel.core.checkpoint import save_safetensors

    g = torch.Generator().manual_seed(0)
    tensors = {"b.weight": torch.randn(5, 3, generator=g), "a.bias": torch.randn(7, generator=g),
               "steps": torch.arange(4), "half": torch.randn(3, generator=g).to(torch.bfloat16)}
    meta = {"format": "lorel-checkpoint/2", "family": "reward", "step": "12", "zeta": "last"}
    files = [save_safetensors(tensors, tmp_path / f"m{i}.safetensors", dict(reversed(list(meta.items())) if i % 2
                                                                              else meta.items())) for i in range(6)]
    raw = files[0].read_bytes()
    assert all(f.read_bytes() == raw for f in files[1:])
    n = int.from_bytes(raw[:8], "little")
    assert n % 8 == 0 and list(json.loads(raw[8:8 + n])) == sorted(json.loads(raw[8:8 + n]))
    back = load_file(str(files[0]))
    assert back.keys() == tensors.keys() and all(torch.equal(back[k], tensors[k]) for k in tensors)
    with safe_open(str(files[0]), "pt") as f:
        assert f.metadata() == meta
