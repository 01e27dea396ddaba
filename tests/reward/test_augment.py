"""The batched augmentation: the transforms and ranges of docs/protocol.md, s0 and s warped alike."""

import math

import kornia
import pytest
import torch
import torch.nn.functional as F

from lorel.reward.augment import GREY, PairAugment, colour_matrices


def _stepwise(x, b, c, s):
    """torchvision's brightness, contrast and saturation formulas, one after another (no clamping)."""
    grey = torch.tensor(GREY)[None, :, None, None]
    y = x * b[:, None, None, None]
    m = (y * grey).sum(1, keepdim=True).mean((2, 3), keepdim=True)
    y = c[:, None, None, None] * y + (1 - c[:, None, None, None]) * m
    g = (y * grey).sum(1, keepdim=True)
    return s[:, None, None, None] * y + (1 - s[:, None, None, None]) * g


def test_colour_map_equals_the_stepwise_formulas_and_hue_stays_close_to_kornias():
    torch.manual_seed(0)
    x = torch.rand(6, 3, 16, 16) * 0.8 + 0.1
    b, c, s = torch.linspace(0.98, 1.02, 6), torch.linspace(1.02, 0.98, 6), torch.full((6,), 1.02)
    zero = torch.zeros(6)
    got = PairAugment.colour(x, colour_matrices(b, c, s, zero))
    assert torch.allclose(got, _stepwise(x, b, c, s), atol=1e-5)
    # hue: a turn about the grey axis, against kornia's HSV shift; both leave greys alone
    h = torch.full((6,), 0.02)
    one = torch.ones(6)
    ours = PairAugment.colour(x, colour_matrices(one, one, one, h))
    theirs = kornia.enhance.adjust_hue(x, h * 2 * math.pi)
    assert (ours - x).abs().mean() > 0.005  # it does shift colours
    assert (ours - theirs).abs().mean() < 0.5 * (theirs - x).abs().mean() + 0.01
    grey = torch.full((1, 3, 4, 4), 0.4)
    assert torch.allclose(PairAugment.colour(grey, colour_matrices(one[:1], one[:1], one[:1], h[:1])), grey,
                          atol=1e-6)


def test_each_frame_of_a_stack_keeps_its_own_mean():
    torch.manual_seed(1)
    x = torch.rand(4, 6, 8, 8)
    p = colour_matrices(torch.full((4,), 1.01), torch.full((4,), 0.98), torch.full((4,), 1.02),
                        torch.full((4,), 0.01))
    both = PairAugment.colour(x, p)
    assert torch.allclose(both[:, :3], PairAugment.colour(x[:, :3].contiguous(), p), atol=1e-6)
    assert torch.allclose(both[:, 3:], PairAugment.colour(x[:, 3:].contiguous(), p), atol=1e-6)


def test_grid_equals_affine_grid_and_a_shift_moves_a_dot_as_far_as_drawn():
    aug = PairAugment(jitter=0.0, translate=0.1, scale=(0.9, 1.1), degrees=20.0)
    theta = aug.affine(5, torch.Generator().manual_seed(3), "cpu", torch.float32)
    assert torch.allclose(aug.grid(theta, 12, 16), F.affine_grid(theta, [5, 1, 12, 16], align_corners=False),
                          atol=1e-6)
    shift = PairAugment(jitter=0.0, translate=0.1, scale=(1.0, 1.0))
    img = torch.zeros(1, 1, 3, 64, 64)
    img[..., 20, 30] = 1.0
    g = torch.Generator().manual_seed(7)
    out, _ = shift(img, img.clone(), g)
    g = torch.Generator().manual_seed(7)
    tx, ty = (torch.rand(1, generator=g) * 0.2 - 0.1 for _ in range(2))
    y, x = divmod(out[0, 0, 0].flatten().argmax().item(), 64)
    assert abs(x - (30 + tx.item() * 64)) <= 1 and abs(y - (20 + ty.item() * 64)) <= 1


def test_s0_and_s_get_the_same_parameters_and_the_generator_decides_them():
    torch.manual_seed(2)
    s0 = torch.rand(8, 2, 3, 32, 32)
    aug = PairAugment(degrees=20.0)
    a0, a1 = aug(s0, s0.clone(), torch.Generator().manual_seed(5))
    assert torch.equal(a0, a1) and not torch.allclose(a0, s0, atol=1e-3)
    assert a0.shape == s0.shape and a0.min() >= 0 and a0.max() <= 1
    b0, _ = aug(s0, s0.clone(), torch.Generator().manual_seed(5))
    c0, _ = aug(s0, s0.clone(), torch.Generator().manual_seed(6))
    assert torch.equal(a0, b0) and not torch.equal(a0, c0)
    # each view of a sample is drawn on its own
    same = s0[:, :1].expand(-1, 2, -1, -1, -1).contiguous()
    v0, _ = aug(same, same.clone(), torch.Generator().manual_seed(5))
    assert not torch.allclose(v0[:, 0], v0[:, 1])


@pytest.mark.parametrize("kw", [dict(jitter=0.0, translate=0.0, scale=(1.0, 1.0))])
def test_zero_ranges_leave_the_images_alone(kw):
    x = torch.rand(3, 1, 3, 16, 16)
    a, b = PairAugment(**kw)(x, x.clone(), torch.Generator().manual_seed(0))
    assert torch.allclose(a, x, atol=1e-6) and torch.allclose(b, x, atol=1e-6)
