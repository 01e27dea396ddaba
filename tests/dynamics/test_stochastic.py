"""The stochastic predictor (a latent code z per sequence): its contract, its training, its use by the planner."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from lorel.dynamics import StochasticLatentPredictor, load_dynamics
from lorel.dynamics.model import DynamicsConfig, LatentRecurrentPredictor, model_for
from lorel.dynamics.report import run_report
from lorel.dynamics.train import PRESETS, TrainConfig, kl_weight_at, train
from lorel.plan.models import LearnedDynamics, Observation, images_to_tensor


def tiny(latent=4):
    return StochasticLatentPredictor(DynamicsConfig(latent_dim=latent, **PRESETS["tiny"])).eval()


def test_z_changes_the_future_and_the_final_frame_path_matches_the_full_rollout():
    torch.manual_seed(0)
    m = tiny()
    x = torch.rand(3, 1, 3, 64, 64)
    a = torch.rand(3, 20, 5) * 2 - 1
    z = torch.randn(3, 4)
    with torch.no_grad():
        full = m(x, a, z=z)
        last = m.predict_final(m.encode(x), a, z)
        other = m(x, a, [20], z=z + 3)
        ctx = m.encode(x)
        moved = (m.transition(ctx, a, z + 3) - m.transition(ctx, a, z)).abs().max()
    assert full.shape == (3, 20, 1, 3, 64, 64)
    assert torch.allclose(last, full[:, -1], atol=1e-5)
    # the untrained output is mostly the copied context frame, so z shows in the recurrent state first
    assert moved > 1e-2 and not torch.equal(other[:, 0], full[:, -1])
    # one z of batch 1 serves every candidate, as one context does
    with torch.no_grad():
        shared = m.predict_final(m.encode(x[:1]), a, z[:1])
        each = torch.cat([m(x[:1], a[i:i + 1], z=z[:1])[:, -1] for i in range(3)])
    assert torch.allclose(shared, each, atol=1e-5)


def test_posterior_draw_and_kl():
    torch.manual_seed(1)
    m = tiny()
    x, final = torch.rand(2, 1, 3, 64, 64), torch.rand(2, 1, 3, 64, 64)
    a = torch.rand(2, 20, 5) * 2 - 1
    with torch.no_grad():
        mu, logvar = m.posterior(x, final)
        pred, kl = m(x, a, [5, 20], final=final)
        at_mean = m(x, a, [5, 20], z=mu)
    assert mu.shape == logvar.shape == (2, 4)
    expected = 0.5 * (mu.pow(2) + logvar.exp() - logvar - 1).sum(-1)
    assert torch.allclose(kl, expected, atol=1e-6) and (kl >= 0).all()
    assert torch.allclose(pred, at_mean, atol=1e-6)  # eps omitted: the posterior mean
    with pytest.raises(ValueError, match="either z or final"):
        m(x, a, z=mu, final=final)
    with pytest.raises(ValueError, match="z must be"):
        m(x, a, z=torch.zeros(2, 3))


def test_configs_pick_the_class_and_refuse_what_does_not_fit():
    assert type(model_for(DynamicsConfig(**PRESETS["tiny"]))) is LatentRecurrentPredictor
    assert type(model_for(DynamicsConfig(latent_dim=2, **PRESETS["tiny"]))) is StochasticLatentPredictor
    det = LatentRecurrentPredictor(DynamicsConfig(**PRESETS["tiny"]))
    with pytest.raises(ValueError, match="takes no latent"):
        det(torch.rand(1, 1, 3, 64, 64), torch.zeros(1, 20, 5), z=torch.zeros(1, 4))
    with pytest.raises(ValueError, match="latent_dim >= 1"):
        StochasticLatentPredictor(DynamicsConfig(**PRESETS["tiny"]))
    cfg = TrainConfig(snapshot="s", out="o", steps=100, kl_weight=1e-3, kl_warmup=0.5)
    assert kl_weight_at(cfg, 0) == pytest.approx(2e-5) and kl_weight_at(cfg, 49) == pytest.approx(1e-3)
    assert kl_weight_at(cfg, 99) == pytest.approx(1e-3)


@pytest.fixture(scope="module")
def tiny_stochastic(sim_snapshot_path, tiny_train_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("dyn") / "stoch"
    train(tiny_train_config(sim_snapshot_path, out, model={"latent_dim": 4}, kl_weight=1e-3, kl_warmup=0.5))
    return out


def test_training_logs_kl_selects_on_the_loss_and_resumes_exactly(tiny_stochastic, tiny_train_config,
                                                                  sim_snapshot_path, tmp_path):
    with open(tiny_stochastic / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert float(rows[-1]["train_mse"]) < float(rows[0]["train_mse"])
    assert all(float(r["train_kl"]) >= 0 for r in rows)
    # the KL weight ramps over the first half of the 40 steps, then holds
    assert float(rows[0]["kl_weight"]) < float(rows[-1]["kl_weight"]) == pytest.approx(1e-3)
    val = {int(r["step"]): float(r["val_loss"]) for r in rows if r["val_loss"]}
    for r in rows:
        if r["val_loss"]:
            assert float(r["val_loss"]) == pytest.approx(float(r["val_post_mse"]) + 1e-3 * float(r["val_kl"]), rel=1e-4)
    best = json.loads((tiny_stochastic / "best" / "config.json").read_text())
    assert best["model_class"] == "StochasticLatentPredictor" and best["best"]["metric"] == "val_loss"
    assert best["step"] == min(val, key=val.get)
    loaded = load_dynamics(tiny_stochastic)
    assert isinstance(loaded.model, StochasticLatentPredictor) and loaded.model.latent_dim == 4
    # the posterior's noise comes from the run's stream: an interrupted run resumes to the same weights
    out = tmp_path / "resumed"
    train(tiny_train_config(sim_snapshot_path, out, model={"latent_dim": 4}, kl_weight=1e-3, kl_warmup=0.5,
                            stop_after=20))
    train(tiny_train_config(sim_snapshot_path, out, model={"latent_dim": 4}, kl_weight=1e-3, kl_warmup=0.5),
          resume=True)
    a = (tiny_stochastic / "last" / "model.safetensors").read_bytes()
    assert a == (out / "last" / "model.safetensors").read_bytes()


def test_report_names_the_prior_draw_and_is_reproducible(tiny_stochastic, tmp_path):
    one = run_report(str(tiny_stochastic), str(tmp_path / "a"), max_episodes=8, strip_episodes=1)
    two = run_report(str(tiny_stochastic), str(tmp_path / "b"), max_episodes=8, strip_episodes=1)
    assert one["psnr_mean"] == two["psnr_mean"]
    lat = one["latent"]
    assert lat["dim"] == 4 and lat["kl_mean"] >= 0 and len(lat["posterior_mean_psnr"]) == 20
    assert "posterior mean" in one["summary"]


def test_planner_rollouts_draw_z_per_candidate_the_same_way_however_split(tiny_stochastic, sim_snapshot_path):
    from lorel.data.snapshot import Snapshot

    dyn = LearnedDynamics(load_dynamics(tiny_stochastic))
    assert dyn.latent_dim == 4
    img = np.array(Snapshot(sim_snapshot_path).frames[0, :, 0])
    roll = dyn.bind(Observation(images=img))
    g = torch.Generator().manual_seed(0)
    acts = torch.rand(6, 20, 5, generator=g) * 2 - 1
    whole = roll(acts).frames
    parts = torch.cat([roll(acts[:2]).frames, roll(acts[2:5]).frames, roll(acts[5:]).frames])
    assert torch.allclose(whole, parts, atol=1e-6)
    # the draw is the prior's: the same actions, the same z; other actions, another z
    z = LearnedDynamics.latent_for(acts, 4)
    assert torch.equal(z, LearnedDynamics.latent_for(acts.clone(), 4))
    assert not torch.equal(z[0], z[1])
    with torch.no_grad():
        direct = dyn.model.predict_final(dyn.model.encode(images_to_tensor(img)), acts, z)
    assert torch.allclose(whole, direct, atol=1e-6)


def test_several_draws_a_candidate_average_their_scores(tiny_stochastic, sim_snapshot_path):
    from lorel.data.snapshot import Snapshot
    from lorel.plan.cem import CEMConfig
    from lorel.plan.costs import CallableCost
    from lorel.plan.planner import Planner

    dyn = LearnedDynamics(load_dynamics(tiny_stochastic))
    img = np.array(Snapshot(sim_snapshot_path).frames[0, :, 0])

    def brightness(x0, frames):
        return frames.float().mean((1, 2, 3, 4))

    cfg = CEMConfig(samples=8, iterations=2, latent_samples=3, precision="fp32")
    res = Planner(dyn, CallableCost(brightness), cfg, candidate_threads=1).plan(Observation(images=img), seed=0)
    acts = torch.from_numpy(res.actions)[None]
    # the plan's score is the mean over the winner's three draws, draw 0 being the one-draw future
    frames = dyn.bind(Observation(images=img), latent_samples=3)(acts).frames
    assert frames.shape[0] == 3
    assert res.score == pytest.approx(float(brightness(None, frames).mean()), abs=1e-5)
    one = dyn.bind(Observation(images=img))(acts).frames
    assert torch.allclose(one[0], frames[0], atol=1e-6) and not torch.equal(frames[0], frames[1])
    with pytest.raises(ValueError, match="latent_samples must be"):
        CEMConfig(latent_samples=0).validate()


def test_draws_need_a_stochastic_model_and_one_draw_keeps_fingerprints(tiny_dynamics, sim_snapshot_path):
    from lorel.data.snapshot import Snapshot
    from lorel.eval.specs import PlannerSpec, method_fingerprint
    from lorel.plan.cem import PRESETS as CEM_PRESETS, CEMConfig
    from lorel.plan.costs import CallableCost
    from lorel.plan.planner import Planner

    det = LearnedDynamics(load_dynamics(tiny_dynamics))
    img = np.array(Snapshot(sim_snapshot_path).frames[0, :, 0])
    planner = Planner(det, CallableCost(lambda x0, f: f.mean((1, 2, 3, 4))), CEMConfig(samples=4, latent_samples=2))
    with pytest.raises(ValueError, match="needs a stochastic dynamics model"):
        planner.plan(Observation(images=img))
    spec = PlannerSpec("pixel", model="learned", cost="pixel", dynamics=str(tiny_dynamics))
    two = PlannerSpec("pixel", model="learned", cost="pixel", dynamics=str(tiny_dynamics),
                      cem=CEM_PRESETS["sim"].with_options(latent_samples=2))
    assert method_fingerprint(spec) != method_fingerprint(two)
    # one draw is what every trial before the option ran: its settings hash as they did then
    from dataclasses import asdict

    from lorel.eval.specs import _cem_identity
    assert "latent_samples" not in _cem_identity(spec, spec.cem) and "latent_samples" in asdict(spec.cem)


def test_action_sums_are_what_the_cell_reads_beside_each_action():
    from lorel.dynamics.model import ACTION_SUM_SCALE

    torch.manual_seed(4)
    m = LatentRecurrentPredictor(DynamicsConfig(action_sums=True, **PRESETS["tiny"])).eval()
    a = torch.rand(2, 20, 5) * 2 - 1
    with torch.no_grad():
        inp = m.cell_inputs(a)
        x = torch.rand(2, 1, 3, 64, 64)
        full, last = m(x, a), m.predict_final(m.encode(x), a)
    assert inp.shape == (2, 20, 16 + 5) and m.cell.input_size == 21
    assert torch.allclose(inp[:, -1, 16:], a.sum(1) * ACTION_SUM_SCALE, atol=1e-5)
    assert torch.allclose(inp[:, :, :16], m.act(a))
    assert torch.allclose(last, full[:, -1], atol=1e-5)
    # a stochastic model can read both
    s = StochasticLatentPredictor(DynamicsConfig(action_sums=True, latent_dim=3, **PRESETS["tiny"]))
    assert s.cell.input_size == 16 + 5 + 3 and s.cell_inputs(a, torch.zeros(2, 3)).shape == (2, 20, 24)
