"""Classifier shapes, the multi-camera grouped convolution, and the scorer's input contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lorel.reward.model import RewardClassifier
from lorel.reward.scorer import RewardScorer, to_model_images


def _scorer(views=1, dim=8):
    torch.manual_seed(0)
    model = RewardClassifier(dim, views=views)
    cfg = {"text_encoder": {"kind": "pretrained", "name": "x", "dim": dim}}
    return RewardScorer(model, cfg, text_encoder=object())  # score() never touches the encoder


def test_output_shape_and_text_conditioning():
    torch.manual_seed(0)
    m = RewardClassifier(16).eval()
    s0, s = torch.rand(5, 1, 3, 64, 64), torch.rand(5, 1, 3, 64, 64)
    text = torch.randn(5, 16)
    out = m(s0, s, text)
    assert out.shape == (5,)
    assert not torch.allclose(out, m(s, s0, text))  # the order of the frames matters
    assert not torch.allclose(out, m(s0, s, torch.randn(5, 16)))  # the text matters
    with pytest.raises(ValueError):
        RewardClassifier(16, image_size=8)


def test_multi_camera_groups_keep_views_apart():
    """Grouped conv: changing view 1 leaves view 0's conv features untouched, and vice versa."""
    torch.manual_seed(0)
    m = RewardClassifier(8, views=4).eval()
    assert m.encoder.conv[0].groups == 4 and m.encoder.conv[0].in_channels == 24
    s0, s = torch.rand(2, 4, 3, 64, 64), torch.rand(2, 4, 3, 64, 64)

    def conv_feats(a, b):
        x = torch.cat([a, b], 2).reshape(2, 24, 64, 64) - 0.5
        return m.encoder.conv[:-1](x)  # before flatten: (B, 4*256, 2, 2), groups of 256 channels per view

    f = conv_feats(s0, s)
    s2 = s.clone()
    s2[:, 1] = torch.rand(2, 3, 64, 64)
    g = conv_feats(s0, s2)
    assert torch.equal(f[:, :256], g[:, :256])
    assert not torch.allclose(f[:, 256:512], g[:, 256:512])
    assert m(s0, s, torch.randn(2, 8)).shape == (2,)


def test_scorer_accepts_both_layouts_and_broadcasts():
    sc = _scorer(views=2)
    rng = np.random.default_rng(0)
    u0 = rng.integers(0, 256, (6, 2, 64, 64, 3), dtype=np.uint8)
    u1 = rng.integers(0, 256, (6, 2, 64, 64, 3), dtype=np.uint8)
    emb = torch.randn(8)
    r_uint8 = sc.score(u0, u1, emb)
    f0 = torch.from_numpy(u0).permute(0, 1, 4, 2, 3).float() / 255
    f1 = torch.from_numpy(u1).permute(0, 1, 4, 2, 3).float() / 255
    r_float = sc.score(f0, f1, emb.expand(6, 8))
    assert r_uint8.shape == (6,) and torch.allclose(r_uint8, r_float, atol=1e-6)
    assert ((r_uint8 >= 0) & (r_uint8 <= 1)).all()
    assert torch.equal(sc.score(torch.from_numpy(u0), torch.from_numpy(u1), emb), r_uint8)  # torch uint8 too
    # one start frame for a batch of predictions (what the planner does)
    b = sc.score(u0[:1], u1, emb)
    assert torch.allclose(b, sc.score(np.repeat(u0[:1], 6, 0), u1, emb))
    # eval mode: dropout off, deterministic
    assert torch.equal(sc.score(u0, u1, emb), r_uint8)
    # chunked scoring gives the same answer as one batch
    sc.chunk = 4
    assert torch.allclose(sc.score(u0, u1, emb), r_uint8, atol=1e-6)


def test_scorer_rejects_bad_shapes():
    sc = _scorer(views=1)
    u = np.zeros((3, 64, 64, 3), np.uint8)
    assert sc.score(u, u, torch.zeros(8)).shape == (3,)  # (B, H, W, 3) means one view
    with pytest.raises(ValueError, match="1 view"):
        sc.score(np.zeros((3, 2, 64, 64, 3), np.uint8), np.zeros((3, 2, 64, 64, 3), np.uint8), torch.zeros(8))
    with pytest.raises(ValueError, match="64x64"):
        sc.score(np.zeros((3, 32, 32, 3), np.uint8), np.zeros((3, 32, 32, 3), np.uint8), torch.zeros(8))
    with pytest.raises(ValueError, match="text_emb"):
        sc.score(u, u, torch.zeros(3, 5))
    with pytest.raises(ValueError, match="batch"):
        sc.score(u[:2], u, torch.zeros(8))
    with pytest.raises(TypeError):
        to_model_images(np.zeros((3, 64, 64, 3), np.int32), 1, 64, "cpu")
    with pytest.raises(ValueError, match="float images"):
        to_model_images(np.zeros((3, 1, 64, 64, 3), np.float32), 1, 64, "cpu")
