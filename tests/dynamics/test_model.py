"""The predictor's contract: shapes, decoding only requested steps, copy-like start, input checks."""

from __future__ import annotations

import pytest
import torch

from lorel.dynamics.model import DynamicsConfig, LatentRecurrentPredictor
from lorel.dynamics.train import PRESETS


def tiny(views=1):
    return LatentRecurrentPredictor(DynamicsConfig(views=views, **PRESETS["tiny"])).eval()


def test_forward_shapes_and_selected_steps_match_full_rollout():
    torch.manual_seed(0)
    m = tiny()
    x = torch.rand(3, 1, 3, 64, 64)
    a = torch.rand(3, 20, 5) * 2 - 1
    with torch.no_grad():
        full = m(x, a)
        some = m(x, a, [1, 7, 20])
        last = m.predict_final(m.encode(x), a)
    assert full.shape == (3, 20, 1, 3, 64, 64)
    assert torch.allclose(some, full[:, [0, 6, 19]], atol=1e-6)
    assert torch.allclose(last, full[:, -1], atol=1e-6)
    assert full.min() >= 0 and full.max() <= 1


def test_one_context_serves_many_candidates():
    torch.manual_seed(1)
    m = tiny(views=2)
    x = torch.rand(1, 2, 3, 64, 64)
    a = torch.rand(5, 20, 5) * 2 - 1
    with torch.no_grad():
        shared = m.predict_final(m.encode(x), a)
        each = torch.cat([m(x, a[i:i + 1])[:, -1] for i in range(5)])
    assert shared.shape == (5, 2, 3, 64, 64)
    assert torch.allclose(shared, each, atol=1e-5)


def test_actions_change_the_prediction():
    torch.manual_seed(2)
    m = tiny()
    x = torch.rand(1, 1, 3, 64, 64)
    with torch.no_grad():
        ctx = m.encode(x)
        h1 = m.transition(ctx, torch.ones(1, 20, 5))
        h2 = m.transition(ctx, -torch.ones(1, 20, 5))
        p1 = m(x, torch.ones(1, 20, 5))
        p2 = m(x, -torch.ones(1, 20, 5))
    assert (h1 - h2).abs().max() > 1e-2
    assert not torch.equal(p1, p2)


def test_untrained_model_starts_near_copying_the_context():
    """The mask bias makes the output mostly the context frame, so training starts at the copy baseline."""
    torch.manual_seed(3)
    m = tiny()
    x = torch.rand(2, 1, 3, 64, 64)
    with torch.no_grad():
        p = m(x, torch.zeros(2, 20, 5))
    err = (p - x.unsqueeze(1)).abs().mean()
    assert err < 0.15  # a random image would be ~0.33 away


@pytest.mark.parametrize("shape", [(1, 1, 3, 32, 32), (1, 2, 3, 64, 64), (1, 1, 4, 64, 64)])
def test_wrong_frames_are_refused_with_the_expected_shape(shape):
    with pytest.raises(ValueError, match=r"expects frames \(B, 1, 3, 64, 64\)"):
        tiny().encode(torch.rand(*shape))


def test_wrong_action_size_is_refused():
    m = tiny()
    with pytest.raises(ValueError, match="actions must be"):
        m(torch.rand(1, 1, 3, 64, 64), torch.rand(1, 20, 4))


def test_unknown_config_keys_are_refused():
    with pytest.raises(ValueError, match="unknown dynamics model settings"):
        DynamicsConfig.from_dict({"hidden": 8, "bogus": 1})


def test_the_model_with_its_decoder_compiled_computes_and_learns_as_the_eager_one():
    """Training's compile for this family (DecoderCompiled, chosen by DynamicsFamily.compile_model): the same
    predictions and the same gradients as the eager model (fp32: fusion only reorders float sums), the same
    parameters, and under bf16 autocast close to them."""
    from lorel.core.loop import compiler_found
    from lorel.dynamics.model import DecoderCompiled
    from lorel.dynamics.train import DynamicsFamily

    if not compiler_found():
        pytest.skip("torch.compile's CPU backend needs a C++ compiler on PATH")
    torch.manual_seed(2)
    m = tiny().train()
    c = DynamicsFamily.compile_model(m)
    assert isinstance(c, DecoderCompiled) and c.model is m
    assert [id(p) for p in c.parameters()] == [id(p) for p in m.parameters()]
    x = torch.rand(2, 1, 3, 64, 64)
    a = torch.rand(2, 20, 5) * 2 - 1
    steps = torch.tensor([3, 9, 20])
    for autocast in (False, True):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            out = {name: net(x, a, steps) for name, net in (("eager", m), ("compiled", c))}
        grads = {}
        for name, y in out.items():
            m.zero_grad(set_to_none=True)
            y.float().square().mean().backward()
            grads[name] = [p.grad.clone() for p in m.parameters()]
        tol = dict(atol=2e-2, rtol=2e-2) if autocast else dict(atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(out["compiled"].float(), out["eager"].float(), **tol)
        for ge, gc in zip(grads["eager"], grads["compiled"]):
            torch.testing.assert_close(gc, ge, **({"atol": 5e-2, "rtol": 5e-2} if autocast else tol))
