"""CEM on scores with a known optimum: convergence, batching, the paper's sampling rules, determinism."""

from __future__ import annotations

import pytest
import torch

from lorel.plan import PRESETS, CEMConfig, cem


def quadratic(target):
    return lambda a: -((a - target) ** 2).sum(dim=(1, 2))


def test_converges_towards_a_known_optimum():
    target = torch.linspace(-0.8, 0.8, 20 * 5).reshape(20, 5)
    cfg = CEMConfig(iterations=8)
    res = cem(quadratic(target), cfg, torch.Generator().manual_seed(0))
    # 100 dimensions, 200 samples: the mean moves well over halfway from 0 to the optimum
    assert (res.mean - target).abs().mean() < 0.5 * target.abs().mean()
    # refitting helps: every iteration's elites beat the uniform first round
    assert res.iteration_elite_mean[-1] > res.iteration_elite_mean[0]
    assert res.score == max(res.iteration_best)
    assert torch.allclose(quadratic(target)(res.actions[None]), torch.tensor([res.score]))


def test_every_iteration_scores_all_candidates_in_one_batch_and_follows_the_paper():
    calls = []

    def score(a):
        calls.append(a.clone())
        return -(a[:, :, 0] - 0.5).abs().sum(1)

    cfg = PRESETS["sim"]
    assert (cfg.samples, cfg.horizon, cfg.iterations, cfg.elite_frac) == (200, 20, 3, 0.1)
    cem(score, cfg, torch.Generator().manual_seed(1))
    assert len(calls) == 3
    assert all(c.shape == (200, 20, 5) for c in calls)
    first = calls[0]
    assert first.min() >= -1 and first.max() <= 1
    assert abs(first.mean()) < 0.02 and abs(first.std() - 3 ** -0.5) < 0.02  # U(-1, 1)
    # after refitting on the top 10%, dimension 0 concentrates near 0.5; the others stay spread out
    later = calls[2]
    assert later.min() >= -1 and later.max() <= 1
    assert (later[:, :, 0] - 0.5).abs().mean() < 0.45  # 0.625 under U(-1, 1)
    assert later[:, :, 1:].std() > 0.3


def test_elite_count_and_robot_preset():
    assert PRESETS["sim"].elites == 20
    robot = PRESETS["robot"]
    assert (robot.samples, robot.horizon, robot.replan_every, robot.episode_steps, robot.fix_s0) == (48, 5, 5, 30, True)
    assert robot.elites == 5  # ceil(10% of 48)


def test_same_seed_same_plan_other_seed_other_plan():
    target = torch.zeros(20, 5)
    a = cem(quadratic(target), CEMConfig(), torch.Generator().manual_seed(7))
    b = cem(quadratic(target), CEMConfig(), torch.Generator().manual_seed(7))
    c = cem(quadratic(target), CEMConfig(), torch.Generator().manual_seed(8))
    assert torch.equal(a.actions, b.actions)
    assert not torch.equal(a.actions, c.actions)


def test_bad_settings_and_bad_costs_are_refused():
    with pytest.raises(ValueError, match="samples must be"):
        CEMConfig(samples=1).validate()
    with pytest.raises(ValueError, match="elite_frac"):
        CEMConfig(elite_frac=0).validate()
    with pytest.raises(ValueError, match="unknown planner options"):
        CEMConfig().with_options(temperature=3)
    with pytest.raises(ValueError, match="replan_every"):
        CEMConfig(horizon=5, replan_every=6).validate()
    with pytest.raises(ValueError, match="expected \\(200,\\)"):
        cem(lambda a: torch.zeros(len(a), 2), CEMConfig())
