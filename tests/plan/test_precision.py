"""The precision switch: bf16 autocast for the planner's networks by default where the CPU has bf16 matrix
units, fp32 on request, for every caller; fp32 scores either way; bf16 plans close to fp32 ones."""

from __future__ import annotations

import argparse

import pytest
import torch

from lorel.core.precision import autocast, resolve_precision
from lorel.plan import CEMConfig, LearnedDynamics, LorelRewardCost, Observation, Planner, SimulatorModel

ONE_LEVEL = 1 / 255  # one step of an 8-bit image


@pytest.fixture(scope="module")
def real_size_reward(plan_scorer):
    """The reward classifier at the paper's size, He-initialised (untrained): it ranks real frames by a
    signal bf16 must keep, unlike the 4-step fixture whose scores are flat to 1e-7."""
    from lorel.reward.model import RewardClassifier
    from lorel.reward.scorer import RewardScorer

    torch.manual_seed(0)
    model = RewardClassifier(plan_scorer.dim).to(memory_format=torch.channels_last)
    scorer = RewardScorer(model, plan_scorer.config, text_encoder=plan_scorer.text_encoder)
    return LorelRewardCost(scorer, "open drawer", "he-init")


@pytest.fixture(scope="module")
def sim():
    m = SimulatorModel()
    yield m
    m.close()


def _scores(model, cost, obs, actions, precision):
    """Scores of the given candidates through the planner's own rollout and cost, in one precision."""
    with torch.inference_mode(), autocast("cpu", precision):
        return cost.bind(obs)(model.bind(obs, need_frames=True)(actions))


def test_bad_precision_is_refused_and_auto_resolves_per_device():
    with pytest.raises(ValueError, match="precision must be one of auto, bf16, fp32"):
        CEMConfig(precision="fp16").validate()
    assert CEMConfig().precision == "auto"
    assert resolve_precision("auto", "cpu") in ("bf16", "fp32")


def test_the_cli_switch_reaches_the_planner_config():
    from lorel.plan import cli

    root = argparse.ArgumentParser().add_subparsers()
    cli.register(root)
    parser = root.choices["plan"]
    args = parser.parse_args(["tasks", "--precision", "fp32"])
    assert cli._config(args).precision == "fp32"
    assert cli._config(parser.parse_args(["tasks"])).precision == "auto"
    with pytest.raises(SystemExit):
        parser.parse_args(["tasks", "--precision", "fp16"])


def test_bf16_frames_are_within_one_image_level_of_fp32():
    """bf16 keeps 8 significant bits (rounding 2^-9 of a value); the frames are sigmoid outputs in [0, 1]
    blended in fp32, so the few bf16 roundings on the way stay under one 8-bit level."""
    from lorel.dynamics.model import DynamicsConfig, LatentRecurrentPredictor

    torch.manual_seed(0)
    m = LatentRecurrentPredictor(DynamicsConfig(mask_bias=0.0)).eval()
    x0, acts = torch.rand(1, 1, 3, 64, 64), torch.rand(32, 20, 5) * 2 - 1
    out = {}
    for p in ("fp32", "bf16"):
        with torch.inference_mode(), autocast("cpu", p):
            out[p] = m.predict_final(m.encode(x0), acts)
    assert out["bf16"].dtype == torch.float32
    err = (out["bf16"] - out["fp32"]).abs().max().item()
    assert 0 < err < ONE_LEVEL  # bf16 really ran, and stayed close


def test_bf16_and_fp32_plans_of_one_seed_pick_nearly_equal_actions(sim, real_size_reward, start_view):
    """One CEM iteration (uniform candidates, identical in both precisions) isolates the arithmetic: with
    eps the largest bf16 score error over those candidates, the bf16 pick's fp32 score is within 2 eps of
    the fp32 best (that is the bound), and eps is small against the spread of the scores it ranks."""
    img, state, qpos = start_view
    obs = Observation(img, state, qpos)
    cfg = CEMConfig(samples=48, horizon=10, iterations=1)
    planner = Planner(sim, real_size_reward, cfg)
    res = {p: planner.plan(obs, seed=5, config=cfg.with_options(precision=p), with_frame=False)
           for p in ("fp32", "bf16")}
    assert res["bf16"].config["precision"] == "bf16" and res["fp32"].config["precision"] == "fp32"
    g = torch.Generator().manual_seed(5)
    cand = cfg.low + (cfg.high - cfg.low) * torch.rand(cfg.samples, cfg.horizon, cfg.action_dim, generator=g)
    s32 = _scores(sim, real_size_reward, obs, cand, "fp32")
    s16 = _scores(sim, real_size_reward, obs, cand, "bf16")
    assert s16.dtype == torch.float32  # scores reach CEM as fp32
    assert res["fp32"].score == pytest.approx(float(s32.max()), abs=1e-7)
    assert res["bf16"].score == pytest.approx(float(s16.max()), abs=1e-7)
    eps = float((s16 - s32).abs().max())
    spread = float(s32.max() - s32.min())
    assert 0 < eps < 0.5 * spread
    assert torch.corrcoef(torch.stack([s16, s32]))[0, 1] > 0.8
    chosen = _scores(sim, real_size_reward, obs, torch.from_numpy(res["bf16"].actions)[None], "fp32")
    assert float(chosen[0]) >= float(s32.max()) - 2 * eps


def test_learned_planner_runs_in_the_precision_asked_and_returns_fp32(plan_dynamics_ckpt, plan_scorer, start_view):
    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    planner = Planner(dyn, LorelRewardCost(plan_scorer, "open drawer"), CEMConfig(samples=16, iterations=2))
    obs = Observation(start_view[0])
    a = planner.plan(obs, seed=1)
    assert a.config["precision"] == resolve_precision("auto", "cpu")
    assert isinstance(a.score, float) and a.final_frame.dtype.name == "uint8"
    b = planner.plan(obs, seed=1, config=planner.config.with_options(precision="bf16"))
    c = planner.plan(obs, seed=1, config=planner.config.with_options(precision="fp32"))
    assert b.score != c.score  # the arithmetic did change
    assert abs(b.score - c.score) < 0.01


def test_compiled_models_plan_as_the_eager_ones(plan_dynamics_ckpt, plan_reward_run, plan_text_cache, start_view):
    """--compile changes how the networks run, not what they compute (fp32 here: fusion reorders float sums)."""
    from lorel.plan.factory import build_cost, load_reward_for_planning

    obs = Observation(start_view[0])
    cfg = CEMConfig(samples=8, iterations=1, precision="fp32")
    out = {}
    for compile in (False, True):
        dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt, compile=compile)
        reward = load_reward_for_planning(plan_reward_run, cache_dir=plan_text_cache, compile=compile)
        planner = Planner(dyn, build_cost("lorel", instruction="open drawer", reward=reward), cfg)
        res = planner.plan(obs, seed=4)
        g = torch.Generator().manual_seed(4)
        cand = cfg.low + (cfg.high - cfg.low) * torch.rand(cfg.samples, cfg.horizon, cfg.action_dim, generator=g)
        with torch.inference_mode():
            out[compile] = res, dyn.bind(obs)(cand).frames
    assert torch.allclose(out[True][1], out[False][1], atol=1e-5)
    assert out[True][0].score == pytest.approx(out[False][0].score, abs=1e-5)
