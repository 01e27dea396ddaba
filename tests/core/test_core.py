"""The shared core: checkpoint format and its older layouts, atomic writes, split, label filter, generated CLIs."""

from __future__ import annotations

import argparse
import copy
import json
import os
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from lorel.core.atomic import atomic_dir, atomic_path, atomic_write_text, recover_dir
from lorel.core.checkpoint import (CheckpointError, load_model, load_train_state, model_version, read_config,
                                   save_checkpoint)
from lorel.core.cli import add_config_args, config_from_args, field_comments
from lorel.core.images import to_float_images
from lorel.core.labels import keep_row, usable_rows
from lorel.core.loop import prefetch_pays, set_fused_adam, usable_cpus
from lorel.core.nets import (GEMM_MAX_POSITIONS, Conv2d, ConvEncoder, ConvTranspose2d, TinyConvFunction,
                             _BiasApartTransposedConv, fused_conv_relu_available, set_fast_conv_backward)
from lorel.core.split import SplitError, recorded_split, split_episodes
from lorel.reward.model import RewardClassifier


def _reward_model(seed=0):
    torch.manual_seed(seed)
    return RewardClassifier(text_dim=8, latent=16, fc_width=32, fc_layers=1)


def _build(cfg):
    return RewardClassifier(**cfg["model"])


# ---- checkpoints ---------------------------------------------------------------------------------------------

def test_save_and_load_round_trip(tmp_path):
    m = _reward_model()
    save_checkpoint(tmp_path / "best", m, {"family": "reward", "step": 7, "snapshot": {"content_hash": "ab" * 32}})
    model, cfg, folder = load_model(tmp_path, _build, family="reward")
    assert folder == tmp_path / "best" and cfg["format"] == "lorel-checkpoint/2" and cfg["step"] == 7
    assert all(torch.equal(model.state_dict()[k], v) for k, v in m.state_dict().items())
    assert not model.training
    assert model_version(cfg) == "RewardClassifier@step7/snapshot:" + "ab" * 6
    with pytest.raises(CheckpointError, match="a 'reward' checkpoint, not dynamics"):
        load_model(tmp_path, _build, family="dynamics")
    with pytest.raises(CheckpointError, match="no train_state.pt"):
        load_train_state(tmp_path / "best")
    with pytest.raises(CheckpointError, match="unknown family"):
        save_checkpoint(tmp_path / "x", m, {"family": "gail", "step": 1})


def test_swap_replaces_a_folder_whole_and_a_failed_write_leaves_the_old_one(tmp_path):
    m = _reward_model()
    save_checkpoint(tmp_path / "last", m, {"family": "reward", "step": 1}, train_state={"optimizer": {}})
    save_checkpoint(tmp_path / "last", m, {"family": "reward", "step": 2})  # no train state this time
    assert read_config(tmp_path / "last")["step"] == 2 and not (tmp_path / "last" / "train_state.pt").exists()

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        with atomic_dir(tmp_path / "last") as tmp:
            (tmp / "config.json").write_text("{}")
            raise Boom
    assert read_config(tmp_path / "last")["step"] == 2  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last"]  # no temporary left behind
    # a crash between the two renames leaves only .last.old-PID: found by recover_dir
    os.replace(tmp_path / "last", tmp_path / ".last.old-99")
    assert recover_dir(tmp_path / "last") == tmp_path / ".last.old-99"
    assert load_model(tmp_path, _build, which="last")[1]["step"] == 2


def test_immutable_folders_secret_files_and_per_thread_temporaries(tmp_path):
    """The options the service and exports use: replace=False keeps a folder that has content (snapshots and
    LeRobot exports are immutable), mode= makes a secret file private from its first byte, unique= gives two
    threads writing one name two temporaries."""
    import threading

    from lorel.core.atomic import temp_sibling

    (tmp_path / "snap").mkdir()
    with atomic_dir(tmp_path / "snap", replace=False, durable=True) as tmp:  # an empty folder may be replaced
        (tmp / "a" / "b").mkdir(parents=True)
        (tmp / "a" / "b" / "x.npy").write_bytes(b"1")
    assert (tmp_path / "snap" / "a" / "b" / "x.npy").read_bytes() == b"1"
    with pytest.raises(OSError):
        with atomic_dir(tmp_path / "snap", replace=False) as tmp:
            (tmp / "y").write_text("2")
    assert sorted(p.name for p in (tmp_path / "snap").iterdir()) == ["a"]  # the first snapshot untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["snap"]  # and no temporary left behind

    atomic_write_text(tmp_path / "tokens.json", "{}", durable=True, mode=0o600)
    assert (tmp_path / "tokens.json").stat().st_mode & 0o777 == 0o600

    names = []
    th = threading.Thread(target=lambda: names.append(temp_sibling(tmp_path / "v.webm", unique=True)))
    th.start()
    th.join()
    names.append(temp_sibling(tmp_path / "v.webm", unique=True))
    assert names[0] != names[1] and all(n.suffix == ".webm" for n in names)


def _legacy_reward(folder, model, step=5):
    """A checkpoint as lorel-reward/1 wrote it: conv.* and image_fc.* keys, no step in the weights."""
    folder.mkdir(parents=True)
    renames = (("encoder.conv.", "conv."), ("encoder.fc.", "image_fc."))
    state = {}
    for k, v in model.state_dict().items():
        for new, old in renames:
            if k.startswith(new):
                k = old + k[len(new):]
        state[k] = v.contiguous()
    save_file(state, folder / "model.safetensors", metadata={"format": "lorel-reward/1"})
    (folder / "config.json").write_text(json.dumps({
        "format": "lorel-reward/1", "model_class": "RewardClassifier", "model": model.hparams, "step": step,
        "text_encoder": {"kind": "pretrained", "name": "x", "dim": 8},
        "snapshot": {"path": "/s", "content_hash": "cd" * 32}, "hyperparameters": {"lr": 1e-3, "split_seed": 0},
        "split": {"seed": 0, "test_episodes": [3, 1]}}))
    torch.save({"optimizer": {}, "step": step}, folder / "train_state.pt")


def test_an_older_reward_checkpoint_is_migrated_by_its_key_map(tmp_path):
    m = _reward_model(seed=3)
    _legacy_reward(tmp_path / "run" / "best", m)
    model, cfg, _ = load_model(tmp_path / "run", _build, family="reward")
    assert cfg["migrated_from"] == "lorel-reward/1" and cfg["family"] == "reward" and cfg["train"]["lr"] == 1e-3
    # v1's single held-out set chose its checkpoints: it is the validation split now, and there is no test split
    sp = recorded_split(cfg["split"], 10)
    assert sp.val.tolist() == [1, 3] and sp.test.tolist() == [] and len(sp.train) == 8
    assert all(torch.equal(model.state_dict()[k], v) for k, v in m.state_dict().items())
    x = torch.rand(2, 1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(model(x, x, torch.ones(2, 8)), m.eval()(x, x, torch.ones(2, 8)))
    with pytest.raises(CheckpointError, match=r"train_state.pt: written by lorel-reward/1.*start a new run"):
        load_train_state(tmp_path / "run" / "best")


def test_older_flat_dynamics_and_baseline_folders_load(tmp_path):
    from lorel.baselines import load_policy
    from lorel.baselines.nets import BCNet
    from lorel.dynamics import DynamicsConfig, LatentRecurrentPredictor, load_dynamics

    torch.manual_seed(0)
    dyn = LatentRecurrentPredictor(DynamicsConfig(enc_channels=[8, 16, 16, 32], dec_channels=[32, 16, 8, 8],
                                                  hidden=64, action_embed=16))
    d = tmp_path / "dyn"
    d.mkdir()
    save_file({k: v.contiguous() for k, v in dyn.state_dict().items()}, d / "model.safetensors",
              metadata={"format": "lorel-dynamics/1", "step": "40"})
    (d / "config.json").write_text(json.dumps({"format": "lorel-dynamics/1", "model_class": "LatentRecurrentPredictor",
                                               "model": dyn.cfg.to_dict(), "step": 40, "snapshot": "/s",
                                               "snapshot_hash": "ef" * 32,
                                               "split": {"val_fraction": 0.25, "split_seed": 0}}))
    loaded = load_dynamics(d)
    assert loaded.version == "LatentRecurrentPredictor@step40/snapshot:" + "ef" * 6
    assert loaded.config["snapshot"] == {"path": "/s", "content_hash": "ef" * 32}
    # the older split kept only seed and fraction: redone, it is the same validation set the old code drew
    assert recorded_split(loaded.config["split"], 48).val.tolist() == split_episodes(48, 0.25, 0.0, 0).val.tolist()

    bc = BCNet(text_dim=8, conv_width=0.25)
    b = tmp_path / "lcbc"
    b.mkdir()
    save_file({k: v.contiguous() for k, v in bc.state_dict().items()}, b / "model.safetensors",
              metadata={"format": "lorel-baseline/1", "step": "3"})
    (b / "config.json").write_text(json.dumps({"format": "lorel-baseline/1", "model_class": "BCNet",
                                               "model": bc.hparams, "step": 3, "method": "lcbc",
                                               "snapshot_hash": "01" * 32, "text_encoder": {}}))
    pol = load_policy(b)
    assert pol.version == "lcbc@step3/snapshot:" + "01" * 6
    assert all(torch.equal(pol.model.state_dict()[k], v) for k, v in bc.state_dict().items())


def test_unknown_or_broken_checkpoints_are_refused_naming_the_file(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "config.json").write_text(json.dumps({"format": "lorel-reward/0", "step": 1}))
    with pytest.raises(CheckpointError, match=r"a/config.json: unknown checkpoint format 'lorel-reward/0'"):
        read_config(tmp_path / "a")
    (tmp_path / "a" / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"a/config.json: unreadable"):
        read_config(tmp_path / "a")
    m = _reward_model()
    save_checkpoint(tmp_path / "b", m, {"family": "reward", "step": 1})
    (tmp_path / "b" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match=r"b/model.safetensors: unreadable weights"):
        load_model(tmp_path / "b", _build)
    save_checkpoint(tmp_path / "c", m, {"family": "reward", "step": 1})
    cfg = json.loads((tmp_path / "c" / "config.json").read_text())
    cfg["model"]["latent"] = 32
    (tmp_path / "c" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="weights do not fit the model"):
        load_model(tmp_path / "c", _build)


# ---- atomic files, images, split, labels -------------------------------------------------------------------

def test_atomic_path_keeps_the_old_file_on_error(tmp_path):
    f = tmp_path / "x.json"
    atomic_write_text(f, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(f) as tmp:
            assert tmp.suffix == ".json" and tmp.parent == tmp_path
            tmp.write_text("half")
            raise RuntimeError
    assert f.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["x.json"]


def test_image_conversion():
    x = np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3)
    t = to_float_images(x)
    assert t.shape == (2, 3, 4, 4) and t.dtype == torch.float32
    assert torch.allclose(t[1, 2, 3, 0], torch.tensor(x[1, 3, 0, 2] / 255.0, dtype=torch.float32))
    assert torch.equal(to_float_images(torch.from_numpy(x)), t)


def test_split_is_a_pure_function_of_its_arguments():
    a = split_episodes(100, 0.1, 0.2, seed=4)
    assert len(a.val) == 10 and len(a.test) == 20 and len(a.train) == 70
    assert sorted(np.concatenate([a.train, a.val, a.test]).tolist()) == list(range(100))
    b = split_episodes(100, 0.1, 0.2, seed=4)
    assert np.array_equal(a.test, b.test) and np.array_equal(a.val, b.val)
    # the validation set does not depend on the test fraction (the same first places of one permutation)
    assert np.array_equal(split_episodes(100, 0.1, 0.0, seed=4).val, a.val)
    assert not np.array_equal(split_episodes(100, 0.1, 0.2, seed=5).val, a.val)
    assert len(split_episodes(3, 0.01, 0.01).val) == 1  # a fraction > 0 holds out at least one
    with pytest.raises(SplitError, match="leave none for training"):
        split_episodes(2, 0.5, 0.5)
    with pytest.raises(SplitError, match="val_fraction"):
        split_episodes(10, 1.0, 0.0)


def test_do_nothing_rule():
    sim = {"instruction": "do nothing", "did_nothing": True, "cant_tell": False, "source": "procedural"}
    crowd = {**sim, "source": "human"}
    unsure = {"instruction": "open drawer", "did_nothing": False, "cant_tell": True, "source": "human"}
    plain = {"instruction": "open drawer", "did_nothing": False, "cant_tell": False, "source": "human"}
    empty = {**plain, "instruction": "  "}
    rows = [sim, crowd, unsure, plain, empty]
    assert usable_rows(rows, "auto") == [sim, plain]
    assert usable_rows(rows, "on") == [plain]
    assert usable_rows(rows, "off") == [sim, crowd, unsure, plain]
    with pytest.raises(ValueError, match="auto, on, off"):
        keep_row(sim, "yes")


def test_conv_encoder_widths_and_views():
    enc = ConvEncoder(views=2, image_size=64, latent=16, fc_width=32, fc_layers=2, conv_width=0.5)
    assert enc.conv[0].groups == 2 and enc.conv[0].out_channels == 2 * 16
    x = torch.rand(3, 2, 3, 64, 64)
    assert enc(x, x).shape == (3, 16)
    with pytest.raises(ValueError, match="too small"):
        ConvEncoder(image_size=8)


def _plain_conv_stack(enc, s0, s):
    b, v, _, h, w = s.shape
    return enc.fc(enc.conv(torch.cat([s0.expand_as(s), s], dim=2).reshape(b, v * 6, h, w) - 0.5))


@pytest.mark.skipif(not fused_conv_relu_available(), reason="this torch has no oneDNN fused convolution")
@pytest.mark.parametrize("views", [1, 2])
@pytest.mark.parametrize("channels_last", [False, True])
def test_the_encoders_inference_path_equals_the_plain_stack(views, channels_last, monkeypatch):
    """Without gradients on the CPU the encoder writes its input once and fuses each ReLU into its convolution
    (the planner's and the scorer's path): the same outputs as the plain modules, in fp32 and under bf16
    autocast, with a batch-1 s0 broadcast over the candidates as the planner passes it."""
    torch.manual_seed(0)
    enc = ConvEncoder(views=views, image_size=64, latent=16, fc_width=32, fc_layers=2, conv_width=0.5).eval()
    if channels_last:
        enc.to(memory_format=torch.channels_last)
    s0, s = torch.rand(1, views, 3, 64, 64), torch.rand(5, views, 3, 64, 64)
    fused, calls = Conv2d.relu_inference, []
    monkeypatch.setattr(Conv2d, "relu_inference", lambda self, x: calls.append(x.dtype) or fused(self, x))
    with torch.no_grad():
        torch.testing.assert_close(enc(s0.expand_as(s), s), _plain_conv_stack(enc, s0, s), rtol=1e-5, atol=1e-6)
    assert calls == [torch.float32] * 8  # every conv of the stack, fused
    enc.fused_inference = False  # the switch: the plain modules
    with torch.no_grad():
        torch.testing.assert_close(enc(s0.expand_as(s), s), _plain_conv_stack(enc, s0, s), rtol=0, atol=0)
    assert len(calls) == 8
    del enc.fused_inference
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        fast, plain = enc(s0, s).float(), _plain_conv_stack(enc, s0, s).float()
    torch.testing.assert_close(fast, plain, rtol=2e-2, atol=2e-2)
    assert (fast - plain).abs().max() < 0.05 * plain.abs().max()
    # fused in bf16 only where oneDNN's bf16 kernels run on this CPU (elsewhere the plain modules, no error)
    assert calls[8:] == ([torch.bfloat16] * 8 if fused_conv_relu_available(torch.bfloat16) else [])
    # gradients enabled: the plain path, and the gradients reach the first convolution
    enc(s0.expand_as(s), s).sum().backward()
    assert enc.conv[0].weight.grad is not None and enc.conv[0].weight.grad.abs().sum() > 0
    before = len(calls)
    monkeypatch.setattr(torch.backends.mkldnn, "enabled", False)  # oneDNN switched off: not called
    with torch.no_grad():
        enc(s0.expand_as(s), s)
    assert len(calls) == before


@pytest.mark.skipif(not fused_conv_relu_available(), reason="this torch has no oneDNN fused convolution")
def test_the_inference_path_follows_an_optimiser_step():
    """After a training step the inference path computes with the new weights (the fused Adam's step, which does
    not bump the weights' version counter, included)."""
    torch.manual_seed(1)
    enc = ConvEncoder(latent=8, fc_width=16, fc_layers=1, conv_width=0.25)
    s0, s = torch.rand(1, 1, 3, 64, 64), torch.rand(4, 1, 3, 64, 64)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        before = enc(s0, s).float()
    opt = torch.optim.Adam(enc.parameters(), lr=0.05, fused=True)
    _plain_conv_stack(enc, s0, s).pow(2).sum().backward()
    opt.step()
    with torch.no_grad():  # first called under inference mode, now under no_grad
        torch.testing.assert_close(enc(s0.expand_as(s), s), _plain_conv_stack(enc, s0, s), rtol=1e-5, atol=1e-6)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        after, plain = enc(s0, s).float(), _plain_conv_stack(enc, s0, s).float()
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, plain, rtol=2e-2, atol=2e-2)


@pytest.mark.parametrize("groups", [1, 2])
@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("cin,cout,side,stride,pad",
                         [(8, 6, 5, 1, 0), (4, 8, 4, 2, 1), (3, 5, 3, 1, 1), (2, 3, 6, 2, 0),  # 2 x 2 outputs
                          (4, 6, 7, 1, 0), (3, 4, 8, 2, 1)])  # 4 x 4: oneDNN's input gradient
def test_the_matmul_backward_of_a_tiny_conv_equals_the_convolution(groups, channels_last, cin, cout, side, stride, pad):
    torch.manual_seed(0)
    x = torch.randn(3, cin * groups, side, side)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    w = torch.randn(cout * groups, cin, 4, 4, requires_grad=True)
    b = torch.randn(cout * groups, requires_grad=True)
    ref = torch.nn.functional.conv2d(x, w, b, stride, pad, groups=groups)
    g = torch.randn_like(ref)
    want = torch.autograd.grad(ref, (x, w, b), g)
    got_y = TinyConvFunction.apply(x, w, b, (stride, stride), (pad, pad), groups)
    got = torch.autograd.grad(got_y, (x, w, b), g)
    torch.testing.assert_close(got_y, ref)
    for a, e in zip(got, want):
        assert a.shape == e.shape and a.dtype == e.dtype
        torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-5)


def test_tiny_conv_under_bf16_autocast_gives_fp32_gradients_close_to_the_fp32_ones():
    torch.manual_seed(1)
    x = torch.randn(16, 32, 5, 5, requires_grad=True)
    w = torch.randn(24, 32, 4, 4, requires_grad=True)
    b = torch.randn(24, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = TinyConvFunction.apply(x, w, b, (1, 1), (0, 0), 1)
    assert y.dtype == torch.bfloat16
    grads = torch.autograd.grad(y.float().sum(), (x, w, b))
    ref = torch.autograd.grad(torch.nn.functional.conv2d(x, w, b).sum(), (x, w, b))
    for a, e in zip(grads, ref):
        assert a.dtype == torch.float32
        assert ((a - e).norm() / e.norm()).item() < 2e-2  # bf16 operands, fp32 accumulation


def test_conv2d_takes_the_matmul_path_only_for_tiny_outputs_in_training(monkeypatch):
    calls = []
    real = TinyConvFunction.apply
    monkeypatch.setattr(TinyConvFunction, "apply", lambda *a: calls.append(a[0].shape) or real(*a))
    conv = Conv2d(8, 8, 4, 1, 0)
    conv(torch.randn(2, 8, 5, 5))  # 2 x 2 output: matmul backward
    assert len(calls) == 1 and GEMM_MAX_POSITIONS == 16
    conv(torch.randn(2, 8, 9, 9))  # 6 x 6: the convolution
    with torch.no_grad():
        conv(torch.randn(2, 8, 5, 5))  # no backward: the convolution
    set_fast_conv_backward(torch.nn.Sequential(conv), False)
    conv(torch.randn(2, 8, 5, 5))
    assert len(calls) == 1
    enc = ConvEncoder(image_size=64, latent=8, fc_width=16, fc_layers=1, conv_width=0.25)
    state = enc.state_dict()
    assert all(not k.startswith("conv.") or k.split(".")[-1] in ("weight", "bias") for k in state)
    assert isinstance(enc.conv[-3], Conv2d)  # the 2 x 2 layer (before its ReLU and Flatten)
    calls.clear()
    x = torch.rand(2, 1, 3, 64, 64)
    enc(x, x).sum().backward()
    assert len(calls) == 4  # the last two layers have 2 x 2 outputs, the two before them 4 x 4


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("cin,cout,side,groups", [(6, 4, 5, 1), (8, 6, 4, 2)])
def test_a_transposed_conv_with_its_bias_gradient_apart_equals_the_plain_one(channels_last, cin, cout, side, groups):
    torch.manual_seed(0)
    fast = ConvTranspose2d(cin, cout, 4, 2, 1, groups=groups)
    plain = torch.nn.ConvTranspose2d(cin, cout, 4, 2, 1, groups=groups)
    plain.load_state_dict(fast.state_dict())  # the same parameters and state dict
    x = torch.randn(3, cin, side, side)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    calls = []
    real = _BiasApartTransposedConv.apply
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_BiasApartTransposedConv, "apply", lambda *a: calls.append(1) or real(*a))
        y = fast(x)
    ref = plain(x)
    torch.testing.assert_close(y, ref)
    g = torch.randn_like(ref)
    got = torch.autograd.grad(y, (x, fast.weight, fast.bias), g)
    want = torch.autograd.grad(ref, (x, plain.weight, plain.bias), g)
    assert calls == [1]
    for a, e in zip(got, want):
        assert a.shape == e.shape and a.dtype == e.dtype
        torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-5)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        yb = fast(x)
    assert yb.dtype == torch.bfloat16
    gb = torch.autograd.grad(yb.float().sum(), fast.bias)[0]
    assert gb.dtype == torch.float32
    torch.testing.assert_close(gb, torch.autograd.grad(plain(x).sum(), plain.bias)[0], rtol=2e-2, atol=2e-2)


def test_the_next_batch_is_prefetched_only_where_a_core_is_left_for_it(monkeypatch):
    import lorel.core.loop as loop

    monkeypatch.setattr(loop, "usable_cpus", lambda: 4)
    cpu = torch.device("cpu")
    assert prefetch_pays(cpu, 1) and prefetch_pays(cpu, 3)
    assert not prefetch_pays(cpu, 4) and not prefetch_pays(cpu, 8)
    assert prefetch_pays(torch.device("cuda"), 64)  # a GPU computes: the CPU is free for the next batch
    monkeypatch.undo()
    assert usable_cpus() >= 1 and prefetch_pays(cpu, usable_cpus()) is False


def test_a_fused_adam_takes_the_same_steps_and_survives_a_state_round_trip():
    torch.manual_seed(0)

    def model():
        torch.manual_seed(0)
        return torch.nn.Sequential(torch.nn.Linear(6, 5), torch.nn.ReLU(), torch.nn.Linear(5, 1))

    def steps(m, opt, n, seed):
        g = torch.Generator().manual_seed(seed)
        for _ in range(n):
            x = torch.randn(8, 6, generator=g)
            opt.zero_grad()
            m(x).pow(2).mean().backward()
            opt.step()

    plain, fused = model(), model()
    o1 = torch.optim.Adam(plain.parameters(), lr=1e-2, weight_decay=1e-3)
    o2 = torch.optim.Adam(fused.parameters(), lr=1e-2, weight_decay=1e-3)
    set_fused_adam(o2, True, torch.device("cpu"))
    assert o2.param_groups[0]["fused"] is True and o1.param_groups[0]["fused"] is None
    steps(plain, o1, 5, 0)
    steps(fused, o2, 5, 0)
    for a, b in zip(plain.parameters(), fused.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # a state saved by the multi-tensor step loads into the fused one (and back), and training goes on alike
    o2.load_state_dict(copy.deepcopy(o1.state_dict()))  # a copy, as a checkpoint read from disk is
    assert o2.param_groups[0]["fused"] is None  # the saved group's choice came with it ...
    set_fused_adam(o2, True, torch.device("cpu"))  # ... so the loop sets the run's own again
    assert o2.param_groups[0]["fused"] is True
    steps(plain, o1, 3, 1)
    steps(fused, o2, 3, 1)
    for a, b in zip(plain.parameters(), fused.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    set_fused_adam(o2, False, torch.device("cpu"))
    assert o2.param_groups[0]["fused"] is None
    sgd = torch.optim.SGD(plain.parameters(), lr=0.1)
    set_fused_adam(sgd, True, torch.device("cpu"))  # not an Adam: left alone
    assert "fused" not in sgd.param_groups[0] or not sgd.param_groups[0]["fused"]


# ---- generated CLIs ---------------------------------------------------------------------------------------------

@dataclass
class _Cfg:
    snapshot: str = ""
    out: str = ""
    steps: int = 10  # how many steps
    lr: float = 1e-3
    name: str | None = None  # optional name
    flag: bool = True
    scale: tuple[float, float] = (0.9, 1.1)
    model: dict = field(default_factory=dict)  # JSON overrides
    progress: bool = True


def test_cli_is_generated_from_the_dataclass():
    p = argparse.ArgumentParser()
    add_config_args(p, _Cfg)
    args = p.parse_args(["--snapshot", "s", "--out", "o", "--steps", "3", "--no-flag", "--scale", "1", "2",
                         "--model", '{"hidden": 8}', "--quiet"])
    cfg = config_from_args(_Cfg, args)
    assert cfg == _Cfg("s", "o", 3, 1e-3, None, False, (1.0, 2.0), {"hidden": 8}, False)
    assert config_from_args(_Cfg, p.parse_args(["--snapshot", "s", "--out", "o"])) == _Cfg("s", "o")
    assert field_comments(_Cfg)["steps"] == "how many steps"
    with pytest.raises(SystemExit):
        p.parse_args(["--out", "o"])  # --snapshot is required
    with pytest.raises(SystemExit):
        p.parse_args(["--snapshot", "s", "--out", "o", "--model", "{bad"])


def test_every_training_cli_has_a_flag_per_field_with_the_dataclass_default():
    import dataclasses

    from lorel.baselines.lcbc import LCBCConfig
    from lorel.baselines.lcrl import LCRLConfig
    from lorel.cli import build_parser
    from lorel.dynamics.train import TrainConfig as DynConfig
    from lorel.reward.train import TrainConfig as RewardConfig

    parser = build_parser()
    for cmd, cls in ((["reward", "train"], RewardConfig), (["dynamics", "train"], DynConfig),
                     (["baselines", "train-lcbc"], LCBCConfig), (["baselines", "train-lcrl"], LCRLConfig)):
        args = parser.parse_args([*cmd, "--snapshot", "s", "--out", "o"])
        cfg = config_from_args(cls, args)
        default = cls(snapshot="s", out="o")
        for f in dataclasses.fields(cls):
            assert getattr(cfg, f.name) == getattr(default, f.name), (cmd, f.name)


def test_when_training_compiles():
    import torch

    from lorel.core.loop import COMPILE_MIN_STEPS, compiler_found, want_compile

    cpu = torch.device("cpu")
    assert want_compile("auto", COMPILE_MIN_STEPS, cpu, False, pays=True) == compiler_found()
    assert not want_compile("auto", COMPILE_MIN_STEPS - 1, cpu, False, pays=True)  # too short to pay back
    assert not want_compile("auto", 10 ** 6, cpu, False, pays=False)  # a family that measured no gain
    assert not want_compile("auto", 10 ** 6, cpu, True, pays=True)  # not under DDP unless asked
    assert not want_compile("off", 10 ** 6, cpu, False, pays=True)
    if compiler_found():
        assert want_compile("on", 1, cpu, False, pays=False)


def test_precision_names():
    import torch

    from lorel.core.precision import autocast, check_precision, resolve_precision

    assert resolve_precision("fp32", "cpu") == "fp32" and resolve_precision("bf16", "cpu") == "bf16"
    with pytest.raises(ValueError, match="precision must be one of"):
        check_precision("half")
    with autocast("cpu", "bf16"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
    with autocast("cpu", "fp32"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32
    with pytest.raises(ValueError, match="resolve the precision"):
        autocast("cpu", "auto")
