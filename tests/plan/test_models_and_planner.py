"""Rollout models against the real environment, costs, and the planner on real tasks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lorel.dynamics import load_dynamics
from lorel.envs import TASKS, LorelTabletopEnv
from lorel.plan import (PRESETS, CallableCost, CEMConfig, LearnedDynamics, LorelRewardCost, Observation,
                        OracleCost, Planner, SimulatorModel, run_task_episode)


@pytest.fixture(scope="module")
def sim():
    m = SimulatorModel()
    yield m
    m.close()


@pytest.fixture(scope="module")
def env():
    e = LorelTabletopEnv()
    yield e
    e.close()


def test_simulator_model_reproduces_the_real_environment(sim, env, start_view):
    img, state, qpos = start_view
    acts = torch.rand(3, 20, 5, generator=torch.Generator().manual_seed(0)) * 2 - 1
    r = sim.bind(Observation(img, state, qpos), need_frames=True, need_states=True)(acts)
    assert r.frames.shape == (3, 1, 3, 64, 64) and r.states.shape == (3, 15)
    for i in range(3):
        env.set_state(state)
        for a in acts[i].numpy():
            obs, *_ = env.step(a)
        want = torch.from_numpy(obs["image"]).permute(0, 3, 1, 2).float() / 255
        assert torch.equal(r.frames[i], want)
        assert np.array_equal(r.states[i].numpy(), obs["state"])
    # states only: nothing rendered
    assert sim.bind(Observation(img, state, qpos), need_frames=False, need_states=True)(acts).frames is None


def test_learned_model_rolls_all_candidates_at_once(plan_dynamics_ckpt, start_view):
    img = start_view[0]
    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    acts = torch.rand(7, 20, 5, generator=torch.Generator().manual_seed(1)) * 2 - 1
    r = dyn.bind(Observation(img))(acts)
    x = torch.from_numpy(img).permute(0, 3, 1, 2).float().div(255).unsqueeze(0)
    model = load_dynamics(plan_dynamics_ckpt).model
    with torch.no_grad():
        want = model(x.expand(7, -1, -1, -1, -1), acts)[:, -1]
    assert torch.allclose(r.frames, want, atol=1e-5)
    dyn.chunk = 3  # chunking changes memory use, not the answer
    assert torch.allclose(dyn.bind(Observation(img))(acts).frames, r.frames, atol=1e-6)
    one = dyn.bind(Observation(img))
    naive = torch.cat([one(acts[i:i + 1]).frames for i in range(acts.shape[0])])  # one candidate per call
    assert torch.allclose(naive, r.frames, atol=1e-5)
    with pytest.raises(ValueError, match="needs simulator states"):
        dyn.bind(Observation(img), need_states=True)
    with pytest.raises(ValueError, match="1 view"):
        dyn.bind(Observation(np.zeros((2, 64, 64, 3), np.uint8)))


@pytest.mark.parametrize("task", ["turn_faucet_left", "move_black_mug_right"])
def test_oracle_planning_through_the_simulator_solves_tasks(sim, env, task):
    planner = Planner(sim, OracleCost(TASKS[task]), CEMConfig(samples=30))
    res = run_task_episode(env, TASKS[task], planner, seed=11)
    assert res.success, res.to_dict()
    assert res.plans == 1 and res.steps == res.success_step <= 20
    assert res.frames.shape[0] == res.steps + 1


def test_planning_is_deterministic_given_a_seed(sim, start_view):
    img, state, qpos = start_view
    planner = Planner(sim, OracleCost(TASKS["open_drawer"]), CEMConfig(samples=12, iterations=2))
    obs = Observation(img, state, qpos)
    a = planner.plan(obs, seed=5, with_frame=False)
    b = planner.plan(obs, seed=5, with_frame=False)
    c = planner.plan(obs, seed=6, with_frame=False)
    assert np.array_equal(a.actions, b.actions) and a.score == b.score
    assert not np.array_equal(a.actions, c.actions)


def test_reward_cost_scores_the_returned_plan(plan_dynamics_ckpt, plan_scorer, start_view):
    img = start_view[0]
    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    cost = LorelRewardCost(plan_scorer, "open drawer", "tiny")
    planner = Planner(dyn, cost, CEMConfig(samples=16, iterations=2, precision="fp32"))
    res = planner.plan(Observation(img), seed=0)
    assert res.config["precision"] == "fp32"
    assert res.actions.shape == (20, 5) and np.abs(res.actions).max() <= 1
    assert 0.0 <= res.score <= 1.0
    assert res.final_frame.shape == (1, 64, 64, 3) and res.final_frame.dtype == np.uint8
    # the reported score is R(s0, model's final frame for the returned actions, instruction)
    frames = dyn.bind(Observation(img))(torch.from_numpy(res.actions)[None]).frames
    emb = plan_scorer.encode(["open drawer"])[0]
    again = plan_scorer.score(img[None], frames, emb)
    assert abs(float(again[0]) - res.score) < 1e-5
    assert res.versions == {"model": f"learned:{dyn.version}", "cost": "tiny"}
    with pytest.raises(ValueError, match="instruction must not be empty"):
        LorelRewardCost(plan_scorer, "  ")


def test_robot_preset_replans_every_five_steps_with_s0_fixed(plan_dynamics_ckpt, env):
    seen = []

    def record(s0, frames):
        seen.append(s0.clone())
        return frames.mean(dim=(1, 2, 3, 4))

    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    cfg = PRESETS["robot"].with_options(samples=8)
    planner = Planner(dyn, CallableCost(record), cfg)
    never = dataclasses.replace(TASKS["open_drawer"], name="never", instruction="x", tolerance=float("inf"))
    res = run_task_episode(env, never, planner, seed=2)
    assert res.steps == 30 and res.plans == 6 and not res.success
    assert len(seen) == 6 * cfg.iterations
    first = torch.from_numpy(res.frames[0]).permute(0, 3, 1, 2).float().div(255)
    assert all(torch.equal(s[0], first) for s in seen)


def test_the_evaluation_plans_through_the_mpc_loop_with_its_old_random_stream(sim, env):
    """The evaluation's planner method now runs lorel.plan's MPC loop; its plans are the ones the
    evaluation made before (one generator per trial, drawn by every replan), so old figures still hold."""
    from lorel.eval.methods import PlannerMethod
    from lorel.eval.runner import trial_rng
    from lorel.eval.specs import PlannerSpec
    from lorel.plan import cem

    task = TASKS["move_black_mug_right"]
    cfg = PRESETS["sim"].with_options(samples=12, iterations=2, horizon=10, replan_every=5)
    method = PlannerMethod(PlannerSpec("oracle", "simulator", "oracle", cem=cfg))
    method.model.close()
    method.model = sim  # share the module's simulator
    layout = task.start(trial_rng("move_black_mug_right", 0, 1))
    env.reset(options={"layout": layout})
    rng = np.random.default_rng([7, 0, 1])
    method.start(env, task, task.instruction, layout, rng)
    acts = []
    for t in range(12):
        acts.append(method.act(env, None, t))
        env.step(acts[-1])
    assert method.trial_info()["plans"] == 3  # t = 0, 5, 10

    # the same by hand, as lorel/eval/methods.py did it before: cem with one continuing generator
    env.reset(options={"layout": layout})
    g = torch.Generator().manual_seed(int(np.random.default_rng([7, 0, 1]).integers(2**62)))
    q0 = env.qpos_state
    want = []
    for t in range(12):
        if t % 5 == 0:
            obs = Observation(env.render_images(), env.get_state(), env.qpos_state)
            roll = sim.bind(obs, need_frames=False, need_states=True)
            score = OracleCost(task).bind(Observation(None, None, q0))
            plan, t0 = cem(lambda a: score(roll(a)), cfg, generator=g).actions.numpy(), t
        want.append(plan[t - t0])
        env.step(want[-1])
    assert np.array_equal(np.stack(acts), np.stack(want))


def test_candidates_split_over_worker_threads_score_as_one_batch(plan_dynamics_ckpt, plan_scorer, start_view,
                                                                 monkeypatch):
    """Two worker threads of one torch thread each score halves of the candidates: the same scores as one batch
    in the caller's thread, in fp32 and in the default precision; the caller's thread count is left alone.
    (Scores, not plans: the tiny reward scores nearly every candidate alike, so its plans follow rounding.)"""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from lorel.plan import planner as planner_mod
    from lorel.plan.costs import Cost

    class Named(Cost):  # a thread-safe wrapper that notes which threads scored
        thread_safe = True

        def __init__(self, inner, names):
            self.inner, self.names = inner, names

        def bind(self, s0):
            score = self.inner.bind(s0)
            return lambda r: self.names.append(threading.current_thread().name) or score(r)

    fixed = torch.rand(48, 20, 5, generator=torch.Generator().manual_seed(0)) * 2 - 1
    seen, real_cem = [], planner_mod.cem

    def spy(score, cfg, generator, device):
        seen.append(score(fixed))
        return real_cem(score, cfg, generator=generator, device=device)

    monkeypatch.setattr(planner_mod, "cem", spy)
    img = start_view[0]
    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    before = torch.get_num_threads()
    for precision in ("fp32", "auto"):
        cfg = CEMConfig(samples=48, iterations=2, precision=precision)
        names: list[str] = []
        cost = Named(LorelRewardCost(plan_scorer, "open drawer", "tiny"), names)
        Planner(dyn, cost, cfg, candidate_threads=1).plan(Observation(img), seed=4)
        assert set(names) == {threading.current_thread().name}
        names.clear()
        split = Planner(dyn, cost, cfg, candidate_threads=2)
        assert split.threads_for(48) == 2
        split.plan(Observation(img), seed=4)
        assert names and all(n.startswith("lorel-plan") for n in names), names  # the workers, not the caller
        one, two = seen[-2:]
        assert one.shape == two.shape == (48,) and one.std() > 0
        torch.testing.assert_close(two, one, rtol=0, atol=1e-6 if precision == "fp32" else 1e-2)
    assert torch.get_num_threads() == before
    with ThreadPoolExecutor(1) as fresh:  # a thread started later inherits the caller's count, not the workers'
        assert fresh.submit(torch.get_num_threads).result() == before
    pool = planner_mod.candidate_pool(2)
    assert sorted(pool.map(lambda _: torch.get_num_threads(), range(2))) == [1, 1]


def test_only_thread_safe_models_and_costs_are_split(plan_dynamics_ckpt, plan_scorer, sim):
    from app.plan_service import Cancellable
    from lorel.plan.planner import MIN_CANDIDATES_PER_THREAD

    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    cost = LorelRewardCost(plan_scorer, "open drawer", "tiny")
    assert Planner(dyn, cost, candidate_threads=3).threads_for(200) == 3
    # never fewer than MIN_CANDIDATES_PER_THREAD candidates a thread
    assert Planner(dyn, cost, candidate_threads=3).threads_for(2 * MIN_CANDIDATES_PER_THREAD) == 2
    assert Planner(dyn, cost, candidate_threads=3).threads_for(MIN_CANDIDATES_PER_THREAD + 1) == 1
    # the default is torch's thread count (one here: tests/plan/conftest.py)
    assert Planner(dyn, cost).threads_for(200) == torch.get_num_threads()
    # the simulator steps one MuJoCo state; a callable cost promises nothing; the service's wrapper passes it on
    assert Planner(sim, cost, candidate_threads=2).threads_for(200) == 1
    assert Planner(dyn, CallableCost(lambda s0, f: f.mean((1, 2, 3, 4))), candidate_threads=2).threads_for(200) == 1
    assert Planner(dyn, Cancellable(cost, lambda: False), candidate_threads=2).threads_for(200) == 2
    with pytest.raises(ValueError, match="candidate_threads must be >= 1"):
        Planner(dyn, cost, candidate_threads=0)


def test_an_error_in_a_worker_thread_reaches_the_caller(plan_dynamics_ckpt, plan_scorer, start_view):
    from app.plan_service import Cancellable, PlanCancelled

    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    cost = Cancellable(LorelRewardCost(plan_scorer, "open drawer", "tiny"), lambda: True)
    with pytest.raises(PlanCancelled):
        Planner(dyn, cost, CEMConfig(samples=48, iterations=2), candidate_threads=2).plan(Observation(start_view[0]))


def _plan_in_child(dyn_ckpt, scorer, img, out):
    dyn = LearnedDynamics.from_checkpoint(dyn_ckpt)
    cost = LorelRewardCost(scorer, "open drawer", "tiny")
    res = Planner(dyn, cost, CEMConfig(samples=32, iterations=1), candidate_threads=2).plan(Observation(img), seed=1)
    out.put(res.actions.shape)


def test_a_forked_child_plans_on_its_own_worker_threads(plan_dynamics_ckpt, plan_scorer, start_view):
    """The worker pool belongs to the process that started it: a child forked after the parent planned (its copy of
    the pool has no threads) starts its own instead of waiting forever on the parent's."""
    import multiprocessing as mp

    img = start_view[0]
    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    Planner(dyn, LorelRewardCost(plan_scorer, "open drawer", "tiny"), CEMConfig(samples=32, iterations=1),
            candidate_threads=2).plan(Observation(img), seed=0)
    ctx = mp.get_context("fork")
    out = ctx.Queue()
    child = ctx.Process(target=_plan_in_child, args=(plan_dynamics_ckpt, plan_scorer, img, out))
    child.start()
    child.join(120)
    if child.is_alive():
        child.kill()
    assert child.exitcode == 0, "the forked child's plan did not finish"
    assert out.get(timeout=5) == (20, 5)


def test_a_reward_ensemble_scores_the_mean_of_its_members(plan_dynamics_ckpt, plan_scorer, start_view):
    """EnsembleRewardCost: the mean of its members' probabilities, candidate by candidate; factory.build_cost
    makes one from a list of rewards (a list of one is that reward's own cost); the planner reports it."""
    from lorel.plan import factory
    from lorel.plan.costs import EnsembleRewardCost
    from lorel.reward.model import RewardClassifier
    from lorel.reward.scorer import RewardScorer

    torch.manual_seed(0)  # a second, different classifier of the same shape (He-initialised)
    other = RewardScorer(RewardClassifier(plan_scorer.dim).to(memory_format=torch.channels_last),
                         plan_scorer.config, text_encoder=plan_scorer.text_encoder)
    a, b = factory.LoadedReward(plan_scorer, "a", ""), factory.LoadedReward(other, "b", "")
    ens = factory.build_cost("lorel", instruction="open drawer", reward=[a, b])
    assert isinstance(ens, EnsembleRewardCost) and ens.version == "mean(a, b)"
    assert isinstance(factory.build_cost("lorel", instruction="open drawer", reward=[a]), LorelRewardCost)
    with pytest.raises(ValueError, match="at least two"):
        EnsembleRewardCost([LorelRewardCost(plan_scorer, "open drawer")])
    obs = Observation(start_view[0])
    dyn = LearnedDynamics.from_checkpoint(plan_dynamics_ckpt)
    actions = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (8, 20, 5)).astype(np.float32))
    with torch.inference_mode():
        rollout = dyn.bind(obs, need_frames=True)(actions)
        sa = LorelRewardCost(plan_scorer, "open drawer").bind(obs)(rollout)
        sb = LorelRewardCost(other, "open drawer").bind(obs)(rollout)
        se = ens.bind(obs)(rollout)
    assert not torch.allclose(sa, sb)
    assert torch.allclose(se, (sa + sb) / 2, atol=1e-6)
    res = Planner(dyn, ens, CEMConfig(samples=16, iterations=2, precision="fp32")).plan(obs, seed=0)
    assert res.versions["cost"] == "mean(a, b)" and 0.0 <= res.score <= 1.0
