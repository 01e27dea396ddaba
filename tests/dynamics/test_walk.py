"""The hand-walk input of the dynamics model (DynamicsConfig.hand_walk, ``--preset walk``): the walk is the
simulator's, the start estimate is trained toward the measured start, and the model plans like any other."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from lorel.core.loop import TrainingError
from lorel.dynamics import load_dynamics
from lorel.dynamics.model import DynamicsConfig, LatentRecurrentPredictor, model_for
from lorel.dynamics.train import PRESETS, train
from lorel.envs.tabletop import ACTION_SCALE, HAND_HIGH, HAND_LOW, LorelTabletopEnv, hand_positions
from lorel.plan.models import LearnedDynamics, Observation, images_to_tensor


def walker(**kw):
    return LatentRecurrentPredictor(DynamicsConfig(hand_walk=True, **PRESETS["tiny"], **kw)).eval()


def box(p):
    return (np.asarray(p) - HAND_LOW) / (HAND_HIGH - HAND_LOW)


def test_the_walk_is_the_simulators_target_and_fk_is_its_hand():
    """From the mocap target at the reset, the model's walk is the target the simulator sets after every action
    (actions past [-1, 1] included, walls hit), and hand_positions of the logged states is the hand's position."""
    m = walker()
    cfg = m.cfg
    assert np.allclose(cfg.walk_low, HAND_LOW) and np.allclose(cfg.walk_high, HAND_HIGH)
    assert cfg.walk_step == pytest.approx(ACTION_SCALE)
    env = LorelTabletopEnv(render=False)
    rng = np.random.default_rng(0)
    try:
        for seed in range(3):
            _, info = env.reset(seed=seed)
            start, states, hands, targets = info["mocap"].copy(), [], [info["hand"]], []
            acts = rng.uniform(-1.6, 1.6, (20, 5))
            for a in acts:
                obs, *_, info = env.step(a)
                targets.append(info["mocap"].copy())
                hands.append(info["hand"])
                states.append(obs["state"])
            walk = m.hand_walk(torch.tensor(box(start), dtype=torch.float32)[None],
                               torch.tensor(acts, dtype=torch.float32)[None])[0].numpy()
            assert np.abs(walk * (HAND_HIGH - HAND_LOW) + HAND_LOW - np.array(targets)).max() < 1e-5
            assert (walk == 0).any() or (walk == 1).any()  # a wall was hit, so the clip was exercised
            assert np.abs(hand_positions(np.array(states)) - np.array(hands[1:])).max() < 1e-4
    finally:
        env.close()
    with pytest.raises(ValueError, match="states must be"):
        hand_positions(np.zeros((2, 7)))


def test_clipping_forgets_the_start_and_the_cell_reads_the_walk():
    m = walker()
    push = torch.zeros(1, 20, 5)
    push[:, :, 2] = 1.0  # straight up: the top wall (0.15 m) within a step or two
    a, b = torch.tensor([[0.2, 0.3, 0.1]]), torch.tensor([[0.7, 0.6, 0.5]])
    wa, wb = m.hand_walk(a, push), m.hand_walk(b, push)
    assert torch.equal(wa[:, -1, 2], wb[:, -1, 2]) and float(wa[0, -1, 2]) == 1.0
    for start, walk in ((a, wa), (b, wb)):  # x and y untouched by a move along z
        assert torch.allclose(walk[0, :, :2], start[:, :2].expand(20, -1))
    x = torch.rand(1, 1, 3, 64, 64)
    with torch.no_grad():
        ctx = m.encode(x)
        assert ctx.hand.shape == (1, 3) and bool(((ctx.hand > 0) & (ctx.hand < 1)).all())
        moved = m.transition(ctx, push) - m.transition(type(ctx)(ctx.frame, ctx.h0, ctx.skips, ctx.hand * 0), push)
        # the final-frame path is the full rollout's last frame, a batch-1 context serving every candidate
        acts = torch.rand(4, 20, 5) * 2 - 1
        last = m.predict_final(ctx, acts)
        full = torch.cat([m(x, acts[i:i + 1])[:, -1] for i in range(4)])
        # a measured start replaces the estimate, and rollout from it is the manual path
        measured = torch.tensor([[0.0, 0.45, 0.1]])
        given = m.encode(x, measured)
        assert torch.allclose(given.hand, m.to_box(measured)) and not torch.allclose(given.hand, ctx.hand)
        by_hand = type(ctx)(ctx.frame, ctx.h0, ctx.skips, m.to_box(measured)).expand(4)
        manual = m.decode(by_hand, m.transition(by_hand, acts)[:, -1:])[:, 0]
        assert torch.allclose(m.rollout(given, acts)[:, -1], manual, atol=1e-5)
    assert moved.abs().max() > 1e-3
    assert torch.allclose(last, full, atol=1e-5)
    for bad in (torch.zeros(1, 2), torch.zeros(3, 3), torch.tensor([[0.0, float("inf"), 0.1]])):
        with pytest.raises(ValueError, match="3 finite numbers"):
            m.encode(x, bad)


def test_configs_refuse_what_does_not_fit():
    with pytest.raises(ValueError, match="first 3 action values"):
        walker(action_dim=2)
    with pytest.raises(ValueError, match="walk_low < walk_high"):
        walker(walk_low=[0.0, 0.0, 0.0], walk_high=[1.0, 0.0, 1.0])
    m = walker()
    with pytest.raises(ValueError, match="hand estimate"):
        m.action_inputs(torch.zeros(1, 20, 5))
    plain = model_for(DynamicsConfig(**PRESETS["tiny"]))
    with pytest.raises(ValueError, match="hand_walk model"):
        plain(torch.rand(1, 1, 3, 64, 64), torch.zeros(1, 20, 5), hand_target=torch.zeros(1, 3))
    # a deterministic checkpoint's config (no hand_walk field) builds the model it was
    old = {k: v for k, v in DynamicsConfig(**PRESETS["tiny"]).to_dict().items() if not k.startswith(("hand", "walk"))}
    assert not DynamicsConfig.from_dict(old).hand_walk


@pytest.fixture(scope="module")
def tiny_walk(sim_snapshot_path, tiny_train_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("dynwalk") / "walk"
    train(tiny_train_config(sim_snapshot_path, out, model={"hand_walk": True}, steps=60))
    return out


def test_training_learns_the_hand_start_and_the_model_plans(tiny_walk, sim_snapshot_path):
    from lorel.data.snapshot import Snapshot

    with open(tiny_walk / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    train_pct = [float(r["train_hand_pct"]) for r in rows if r.get("train_hand_pct")]
    val_pct = [float(r["val_hand_pct"]) for r in rows if r.get("val_hand_pct")]
    assert train_pct and val_pct
    snap = Snapshot(sim_snapshot_path)
    starts = box(hand_positions(snap.states[:, 0]))
    centre = float(np.sqrt(((starts - 0.5) ** 2).mean()) * 100)  # the untrained head's guess, the box's centre
    assert val_pct[-1] < centre and train_pct[-1] < train_pct[0]
    best = json.loads((tiny_walk / "best" / "config.json").read_text())
    assert best["model"]["hand_walk"] is True
    dyn = LearnedDynamics(load_dynamics(tiny_walk))
    img = np.array(snap.frames[0, :, 0])
    acts = torch.rand(5, 20, 5, generator=torch.Generator().manual_seed(0)) * 2 - 1
    roll = dyn.bind(Observation(images=img))
    whole = roll(acts).frames
    assert torch.allclose(whole, torch.cat([roll(acts[:2]).frames, roll(acts[2:]).frames]), atol=1e-6)
    with torch.no_grad():
        direct = dyn.model(images_to_tensor(img).expand(5, -1, -1, -1, -1), acts)[:, -1]
    assert torch.allclose(whole, direct, atol=1e-5)


def test_the_report_measures_the_start_estimate(tiny_walk, tmp_path):
    from lorel.dynamics.report import run_report

    rep = run_report(str(tiny_walk), str(tmp_path / "rep"), max_episodes=8, strip_episodes=1)
    hw = rep["hand_walk"]
    assert hw["episodes"] == rep["episodes"] and len(hw["start_rms_cm"]) == 3
    assert all(0 < x < 30 for x in hw["start_rms_cm"]) and "hand start estimated within" in rep["summary"]
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["hand_walk"] == hw


def test_a_snapshot_without_the_tabletop_state_is_refused(sim_snapshot_path, tiny_train_config, tmp_path):
    import shutil

    copy = tmp_path / "robot_like"
    shutil.copytree(sim_snapshot_path, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["mug_slides"] = None  # what a robot or older snapshot records
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(TrainingError, match="simulated tabletop"):
        train(tiny_train_config(copy, tmp_path / "out", model={"hand_walk": True}))
    assert not (tmp_path / "out" / "best").exists()


def test_the_planner_starts_the_walk_at_the_observed_hand(tiny_walk, tiny_dynamics, sim_snapshot_path):
    """With the hand's measured position in the observation the walk starts there (CEMConfig.hand_from
    "observation", the default); "image" keeps the estimate; the choice is part of a walk model's trial identity
    and of no other model's."""
    from dataclasses import asdict

    from lorel.data.snapshot import Snapshot
    from lorel.eval.methods import _observe
    from lorel.eval.specs import PlannerSpec, _cem_identity, method_fingerprint
    from lorel.plan.cem import PRESETS as CEM_PRESETS, CEMConfig
    from lorel.plan.costs import CallableCost
    from lorel.plan.planner import Planner

    dyn = LearnedDynamics(load_dynamics(tiny_walk))
    assert dyn.hand_walk
    img = np.array(Snapshot(sim_snapshot_path).frames[0, :, 0])
    acts = torch.rand(3, 20, 5, generator=torch.Generator().manual_seed(1)) * 2 - 1
    hand = np.array([0.0, 0.45, 0.1])  # a task start no collection episode begins at
    seen = dyn.bind(Observation(images=img, hand=hand))(acts).frames
    guessed = dyn.bind(Observation(images=img, hand=hand), hand_from="image")(acts).frames
    with torch.no_grad():
        ctx = dyn.model.encode(images_to_tensor(img))
        assert torch.equal(guessed, dyn.model.predict_final(ctx, acts))
        ctx.hand = dyn.model.to_box(torch.tensor(hand, dtype=torch.float32)[None])
        assert torch.allclose(seen, dyn.model.predict_final(ctx, acts), atol=1e-6)
    assert not torch.equal(seen, guessed)
    assert torch.equal(dyn.bind(Observation(images=img))(acts).frames, guessed)  # no hand given: the estimate
    with pytest.raises(ValueError, match="3 finite numbers"):
        dyn.bind(Observation(images=img, hand=np.array([0.0, np.nan, 0.1])))
    with pytest.raises(ValueError, match="for a hand_walk model"):  # a model without the walk has no start to take
        LearnedDynamics(load_dynamics(tiny_dynamics)).model.encode(images_to_tensor(img), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="hand_from must be"):
        CEMConfig(hand_from="mocap").validate()
    # the evaluation's observation carries the simulator's hand
    env = LorelTabletopEnv()
    try:
        env.reset(seed=0)
        assert np.array_equal(_observe(env).hand, env.hand)
    finally:
        env.close()
    # "image" with a model that has no walk is refused, not ignored
    det = LearnedDynamics(load_dynamics(tiny_dynamics))
    cost = CallableCost(lambda x0, f: f.float().mean((1, 2, 3, 4)))
    with pytest.raises(ValueError, match="no hand walk"):
        Planner(det, cost, CEMConfig(samples=4, iterations=1, hand_from="image")).plan(Observation(images=img))
    # identity: a walk model's trials say where the walk started; any other model's are as before the option
    cem_img = CEM_PRESETS["sim"].with_options(hand_from="image")
    walk_obs = PlannerSpec("pixel", model="learned", cost="pixel", dynamics=str(tiny_walk))
    walk_img = PlannerSpec("pixel", model="learned", cost="pixel", dynamics=str(tiny_walk), cem=cem_img)
    assert method_fingerprint(walk_obs) != method_fingerprint(walk_img)
    plain = PlannerSpec("pixel", model="learned", cost="pixel", dynamics=str(tiny_dynamics))
    assert method_fingerprint(plain) == method_fingerprint(
        PlannerSpec("pixel", model="learned", cost="pixel", dynamics=str(tiny_dynamics), cem=cem_img))
    assert "hand_from" not in _cem_identity(plain, plain.cem) and "hand_from" in asdict(plain.cem)
    assert _cem_identity(walk_obs, walk_obs.cem)["hand_from"] == "observation"
