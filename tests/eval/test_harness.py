import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lorel.envs import STATE_NAMES, TASKS, LorelTabletopEnv
from lorel.eval import report
from lorel.eval.harness import CATEGORIES, Checkpoints, EvalConfig, main_methods, plan_experiments, rephrasings
from lorel.eval.methods import PlannerMethod, build_method, render_goal
from lorel.eval.runner import load_done, run_trial, run_trials, trial_rng
from lorel.eval.specs import PlannerSpec, RandomSpec, TrialSpec
from lorel.plan import PRESETS
from lorel.plan.goal_image import LPIPS, PixelGoalCost, load_lpips


@pytest.fixture(scope="module")
def env():
    e = LorelTabletopEnv()
    yield e
    e.close()


def test_rephrasings_cover_every_task_and_category():
    """Six distinct phrases a category a task, and each category changes what it says it changes: an unseen
    verb keeps the instruction's noun and drops its verb, an unseen noun the other way round, both drops both."""
    import re

    r = rephrasings()
    assert set(r) == set(TASKS)
    for task, cats in r.items():
        assert cats["original"] == [TASKS[task].instruction]
        words_of_task = TASKS[task].instruction.split()
        verb, noun = words_of_task[0], next(w for w in ("drawer", "faucet", "mug") if w in words_of_task)
        for c in CATEGORIES[1:]:
            assert len(set(cats[c])) == len(cats[c]) >= 6, (task, c)
            assert all(p != TASKS[task].instruction for p in cats[c])
        for c, keeps_verb, keeps_noun in (("unseen_verb", False, True), ("unseen_noun", True, False),
                                          ("unseen_verb_noun", False, False)):
            for phrase in cats[c]:
                words = set(re.findall(r"[a-z]+", phrase.lower()))
                assert (verb in words) == keeps_verb and (noun in words) == keeps_noun, (task, c, phrase)


def test_trial_start_states_are_seeded_and_distinct():
    a = TASKS["open_drawer"].start(trial_rng("open_drawer", 0, 3))
    b = TASKS["open_drawer"].start(trial_rng("open_drawer", 0, 3))
    c = TASKS["open_drawer"].start(trial_rng("open_drawer", 1, 3))
    assert a.drawer == b.drawer and a.drawer != c.drawer
    # Disjoint from collection: collection seeds np.random.default_rng(seed) with an int seed.
    collected = {float(np.random.default_rng(s).random()) for s in range(2000)}
    assert float(trial_rng("open_drawer", 0, 0).random()) not in collected


def test_runner_resumes_and_tolerates_a_torn_line(tmp_path):
    spec = RandomSpec()
    specs = [TrialSpec("main", spec, "close_drawer", 0, i, "close drawer") for i in range(3)]
    out = tmp_path / "trials.jsonl"
    rows = run_trials(specs[:2], out, workers=1, progress=False)
    assert len(rows) == 2 and len(out.read_text().splitlines()) == 2
    with open(out, "a") as f:
        f.write('{"key": "torn')  # a kill in the middle of a write
    rows = run_trials(specs, out, workers=1, progress=False)
    assert [r["trial"] for r in rows] == [0, 1, 2]
    assert len(load_done(out)) == 3
    # Same seed, same trial: same outcome.
    again = run_trial(specs[0], env=LorelTabletopEnv(render=True), method=build_method(spec))
    assert again["success"] == rows[0]["success"] and again["best_progress"] == pytest.approx(rows[0]["best_progress"])


def test_success_table_mean_and_standard_error_over_seeds():
    rows = []
    for seed, wins in ((0, [1, 1, 0, 0]), (1, [1, 1, 1, 1])):
        rows += [{"method": "m", "task": "close_drawer", "seed": seed, "success": w} for w in wins]
    t = report.success_table(rows)["m"]
    assert t["per_task"]["close_drawer"] == pytest.approx((75.0, 25.0))
    assert t["n"] == 8
    md = report.markdown_main({"random": t}, ["random"])
    assert "paper: lcbc" in md and "| 50 | 0 | 12 | 31 | 73 | 6 |" in md


def test_oracle_planner_beats_random_on_the_true_simulator(env):
    oracle = PlannerMethod(PlannerSpec("oracle", "simulator", "oracle",
                                       cem=PRESETS["sim"].with_options(samples=30, iterations=2)))
    rnd = build_method(RandomSpec())
    wins = {"oracle": 0, "random": 0}
    for trial in range(3):
        for name, m in (("oracle", oracle), ("random", rnd)):
            spec = TrialSpec("t", RandomSpec(name), "open_drawer", 0, trial, "open drawer")
            wins[name] += run_trial(spec, env=env, method=m)["success"]
    assert wins["oracle"] == 3 and wins["oracle"] > wins["random"]


def test_pixel_sim_plans_the_goal_image_cost_on_true_frames(env):
    """pixel_sim (a diagnostic, not a paper baseline) scores candidates by the goal-image cost on the true
    simulator's frames: open-loop in a deterministic simulator, the plan's score is exactly minus the pixel
    distance of the frame the trial ends on, and that frame is nearer the goal image than random actions'."""
    px = PlannerMethod(PlannerSpec("pixel_sim", "simulator", "pixel",
                                   cem=PRESETS["sim"].with_options(samples=30, iterations=2)))
    rnd = build_method(RandomSpec())
    task = TASKS["open_drawer"]
    for trial in range(2):
        final = {}
        for name, m in (("pixel_sim", px), ("random", rnd)):
            layout = task.start(trial_rng("open_drawer", 0, trial))
            obs, _ = env.reset(options={"layout": layout})
            goal = render_goal(env, task, layout).astype(np.float32) / 255
            m.start(env, task, "open drawer", layout, np.random.default_rng(trial))
            for t in range(20):
                obs, *_ = env.step(m.act(env, obs, t))
            final[name] = float(((env.render_images().astype(np.float32) / 255 - goal) ** 2).mean())
        assert px.trial_info()["plan_score"] == pytest.approx(-final["pixel_sim"], rel=1e-4)
        assert final["pixel_sim"] < final["random"]


def test_pixel_sim_runs_only_when_named_and_needs_no_model(tmp_path):
    cfg = EvalConfig(out=str(tmp_path), checkpoints=Checkpoints(), trials=10, seeds=2, sim_trials_factor=0.3,
                     experiments=("main",))
    assert "pixel_sim" not in {s.method.name for s in plan_experiments(cfg)[0]["main"]}
    cfg.methods = ("random", "pixel_sim")
    rows = plan_experiments(cfg)[0]["main"]
    px = [s for s in rows if s.method.name == "pixel_sim"]
    # a true-simulator method: --sim-trials-factor applies, and its trials are the first of Random's
    assert len(px) == 6 * 2 * 3 and {s.trial for s in px} == {0, 1, 2}
    assert px[0].method.model == "simulator" and px[0].method.cost == "pixel"


def test_goal_image_shows_the_goal_and_leaves_the_state_alone(env):
    task = TASKS["open_drawer"]
    layout = task.start(trial_rng("open_drawer", 0, 0))
    env.reset(options={"layout": layout})
    before_state, before_img = env.get_state(), env.render_images()
    goal = render_goal(env, task, layout)
    after = env.get_state()
    assert np.array_equal(after[:31], before_state[:31])  # time, qpos, qvel exactly
    np.testing.assert_allclose(after, before_state, atol=1e-6)  # solver warm start may differ in the last bits
    assert (np.abs(goal.astype(int) - before_img.astype(int)).sum(-1) > 30).sum() > 20
    from lorel.plan.models import Observation, Rollout, images_to_tensor

    score = PixelGoalCost(goal).bind(Observation(images=before_img))
    s = score(Rollout(frames=torch.cat([images_to_tensor(goal), images_to_tensor(before_img)])))
    assert s[0] == 0 and s[1] < 0


def test_lpips_needs_its_weights_and_loads_them_in_the_published_layouts(tmp_path):
    with pytest.raises(FileNotFoundError, match="LPIPS weights not found"):
        load_lpips(tmp_path)
    ref = LPIPS()
    torch.save({f"features.{k}": v for k, v in ref.net.features.state_dict().items()}
               | {"classifier.1.weight": torch.zeros(1)}, tmp_path / "alexnet-owt-test.pth")
    torch.save({f"lin{i}.model.1.weight": m.weight.detach().abs() for i, m in enumerate(ref.lins)},
               tmp_path / "alex.pth")
    m = load_lpips(tmp_path)
    x, y = torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64)
    assert torch.allclose(m(x, x), torch.zeros(2))
    assert (m(x, y) > 0).all()
    assert torch.allclose(m.net.features[0].weight, ref.net.features[0].weight)


def test_experiment_plan_names_what_cannot_run(tmp_path):
    cfg = EvalConfig(out=str(tmp_path), checkpoints=Checkpoints(), trials=2, seeds=2)
    exps, skipped = plan_experiments(cfg)
    methods = {s.method.name for s in exps["main"]}
    assert methods == {"random", "oracle"}
    assert "lorel" in skipped and "lpips" in skipped and "generalisation/lorel" in skipped
    assert len(exps["main"]) == 2 * 6 * 2 * 2
    specs, _ = main_methods(Checkpoints(dynamics=str(tmp_path)), cfg)
    assert "pixel" in specs


def test_a_retrained_model_makes_old_trial_rows_stale_and_they_are_refused(tmp_path):
    from lorel.eval.runner import StaleTrialsError
    from lorel.eval.specs import PolicySpec, method_fingerprint

    # a "checkpoint" is any folder of model files; its content is what the fingerprint covers
    ck = tmp_path / "lcbc"
    ck.mkdir()
    (ck / "model.safetensors").write_bytes(b"weights v1")
    (ck / "config.json").write_text("{}")
    spec = PolicySpec("lcbc", str(ck))
    v1 = method_fingerprint(spec)
    (ck / "train_state.pt").write_bytes(b"optimizer")  # training state is not model content
    assert method_fingerprint(spec) == v1
    assert method_fingerprint(PolicySpec("lcbc", str(ck), device="cuda")) == v1

    out = tmp_path / "trials.jsonl"
    rnd = [TrialSpec("main", RandomSpec(), "close_drawer", 0, i, "close drawer") for i in range(2)]
    run_trials(rnd, out, workers=1, progress=False)
    fake = TrialSpec("main", spec, "close_drawer", 0, 0, "close drawer", fingerprint=v1)
    with open(out, "a") as f:  # a row as an earlier run with the v1 model wrote it
        f.write(json.dumps({"key": fake.key, "fingerprint": v1, "method": "lcbc", "success": True}) + "\n")

    (ck / "model.safetensors").write_bytes(b"weights v2")  # retrained
    assert method_fingerprint(spec) != v1
    with pytest.raises(StaleTrialsError, match=r"1 trial row\(s\) were made with other models or settings.*lcbc"):
        run_trials(rnd + [TrialSpec("main", spec, "close_drawer", 0, 0, "close drawer")], out, workers=1,
                   progress=False)
    # rows written before trial identity had fingerprints are refused too
    old = tmp_path / "old.jsonl"
    old.write_text(json.dumps({"key": rnd[0].base_key, "method": "random", "success": False}) + "\n")
    with pytest.raises(StaleTrialsError, match="none"):
        run_trials(rnd[:1], old, workers=1, progress=False)
    # the planner's settings are part of the identity as well
    a = PlannerSpec("oracle", "simulator", "oracle")
    b = PlannerSpec("oracle", "simulator", "oracle", cem=PRESETS["sim"].with_options(samples=50))
    assert method_fingerprint(a) != method_fingerprint(b)


def test_bf16_and_fp32_planner_trials_have_different_fingerprints_and_fp32_keeps_the_old_one(tmp_path):
    import hashlib
    from dataclasses import asdict

    from lorel.core.precision import resolve_precision
    from lorel.eval.specs import method_fingerprint

    ck = tmp_path / "reward"
    ck.mkdir()
    (ck / "model.safetensors").write_bytes(b"weights")
    (ck / "config.json").write_text("{}")

    def spec(precision, model="simulator", cost="lorel"):
        return PlannerSpec("m", model, cost, reward=str(ck) if cost == "lorel" else None,
                           cem=PRESETS["sim"].with_options(precision=precision))

    fp32, bf16 = method_fingerprint(spec("fp32")), method_fingerprint(spec("bf16"))
    assert fp32 != bf16
    assert method_fingerprint(spec("auto")) == (bf16 if resolve_precision("auto", "cpu") == "bf16" else fp32)
    # the fingerprint of an fp32 method is the one it had before the precision switch existed, so the trials
    # of earlier (all fp32) runs still count; recomputed here the way the code did then
    from lorel.plan.factory import checkpoint_hash

    cem = asdict(PRESETS["sim"])
    del cem["precision"], cem["latent_samples"], cem["hand_from"]  # none of these fields existed then
    ident = {"model": "simulator", "cost": "lorel", "dynamics": None, "reward": checkpoint_hash(ck),
             "lpips_weights": None, "cem": cem, "kind": "planner"}
    assert fp32 == hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]
    # with no network in the method (simulator and oracle) the precision changes nothing, nor the fingerprint
    assert method_fingerprint(spec("bf16", cost="oracle")) == method_fingerprint(spec("fp32", cost="oracle"))


def _model_folder(root, name: str, content: bytes) -> str:
    """A "checkpoint" for trial identity: any folder of model files; its content is what the fingerprint covers."""
    d = root / name
    d.mkdir()
    (d / "model.safetensors").write_bytes(content)
    (d / "config.json").write_text("{}")
    return str(d)


def test_reward_training_seeds_pair_with_evaluation_seeds_and_must_match_in_number(tmp_path):
    """Two reward checkpoints are two training seeds: evaluation seed s plans with the s-th, wherever LOReL's
    reward is used (main, rephrasings, the ablations' reference row); the models trained once serve every seed;
    a count that does not pair up is refused instead of silently reusing a model."""
    from lorel.eval.specs import method_fingerprint

    def folder(name, content):
        return _model_folder(tmp_path, name, content)

    r0, r1, pm, dyn = folder("r0", b"seed 0"), folder("r1", b"seed 1"), folder("pm", b"pm"), folder("dyn", b"d")
    ck = Checkpoints(reward=[r0, r1], reward_pm=pm, reward_no_flipped=pm, dynamics=dyn)
    cfg = EvalConfig(out=str(tmp_path / "eval"), checkpoints=ck, trials=4, seeds=2, generalisation_trials=2,
                     ablation_trials=2, sim_trials_factor=0.5)
    exps, skipped = plan_experiments(cfg)
    for exp in ("main", "generalisation", "ablations"):
        lorel_rows = [s for s in exps[exp] if s.method.name in ("lorel", "lorel_sim")]
        assert lorel_rows, exp
        for s in lorel_rows:
            assert s.method.reward == (r0, r1)[s.seed], (exp, s)
    # different models, different trial identities
    fps = {s.seed: method_fingerprint(s.method) for s in exps["main"] if s.method.name == "lorel"}
    assert fps[0] != fps[1]
    for s in exps["generalisation"] + exps["ablations"]:
        if s.method.name in ("lorel_pm", "lorel_no_flipped_negatives"):
            assert s.method.reward == pm
    n_main = {m: sum(1 for s in exps["main"] if s.method.name == m) for m in ("random", "lorel", "lorel_sim")}
    assert n_main == {"random": 6 * 2 * 4, "lorel": 6 * 2 * 4, "lorel_sim": 6 * 2 * 2}
    assert sum(1 for s in exps["ablations"] if s.method.name == "lorel_no_flipped_negatives") == 6 * 2 * 2
    assert "ablations/lorel_no_diff_instr_negatives" in skipped
    # the ablations' LOReL trials are the main table's first ones: the same identity, so they run once
    main_ids = {(s.method.reward, s.task, s.seed, s.trial) for s in exps["main"] if s.method.name == "lorel"}
    assert all((s.method.reward, s.task, s.seed, s.trial) in main_ids
               for s in exps["ablations"] if s.method.name == "lorel")

    # one reward serves every seed; a single-item list is the same thing
    one = plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=Checkpoints(reward=[r0], dynamics=dyn),
                                      trials=1, seeds=3, experiments=("main",)))[0]["main"]
    assert {s.method.reward for s in one if s.method.name == "lorel"} == {r0}
    with pytest.raises(ValueError, match="2 reward checkpoints .* but 3 evaluation seeds"):
        plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=ck, trials=1, seeds=3))
    with pytest.raises(ValueError, match="2 reward checkpoints"):
        plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=ck, trials=1, seeds=1))


def test_the_seed_note_says_when_seeds_are_trainings():
    one = report.comparison_note(("random",), training_seeds=1)
    two = report.comparison_note(("random",), training_seeds=2)
    assert "one trained model" in one and "trained 2 times" in two and "start-state streams" in two
    none = report.comparison_note(("random",), training_seeds=0)  # e.g. random and pixel_sim: nothing trained
    assert "trained model" not in none and "start-state streams only" in none


def test_a_reward_ensemble_is_asked_for_by_name_and_has_its_own_identity(tmp_path):
    """lorel_ensemble (not the paper's method) plans with the mean of every reward checkpoint given: only when
    named in --methods, one spec for all seeds, a fingerprint over each member's content; with one reward it is
    skipped with the reason."""
    from lorel.eval.specs import method_fingerprint

    def folder(name, content):
        return _model_folder(tmp_path, name, content)

    r0, r1, dyn = folder("r0", b"seed 0"), folder("r1", b"seed 1"), folder("dyn", b"d")
    ck = Checkpoints(reward=[r0, r1], dynamics=dyn)
    plain = plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=ck, trials=1, seeds=2,
                                        experiments=("main",)))[0]["main"]
    assert "lorel_ensemble" not in {s.method.name for s in plain}
    exps, skipped = plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=ck, trials=1, seeds=2,
                                                experiments=("main",), methods=("lorel", "lorel_ensemble")))
    ens = [s for s in exps["main"] if s.method.name == "lorel_ensemble"]
    assert len(ens) == 6 * 2 and {(s.method.reward, s.method.reward_ensemble) for s in ens} == {(r0, (r1,))}
    lorel_fps = {method_fingerprint(s.method) for s in exps["main"] if s.method.name == "lorel"}
    fp = method_fingerprint(ens[0].method)
    assert fp not in lorel_fps and len(lorel_fps) == 2
    Path(r1, "model.safetensors").write_bytes(b"seed 1, retrained")  # a member retrained: a new identity
    assert method_fingerprint(ens[0].method) != fp
    _, skipped = plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=Checkpoints(reward=[r0], dynamics=dyn),
                                             trials=1, seeds=2, experiments=("main",), methods=("lorel_ensemble",)))
    assert "two or more reward checkpoints" in skipped["lorel_ensemble"]
    with pytest.raises(ValueError, match="for the LOReL cost only"):
        PlannerSpec("x", "simulator", "oracle", reward_ensemble=(r1,))


def test_an_ensemble_alone_takes_more_rewards_than_seeds(tmp_path):
    """Asked for without lorel and lorel_sim (which plan seed s with reward s), lorel_ensemble may average
    more rewards than there are seeds, every seed planning with all of them; naming a per-seed method with it
    brings the one-to-one rule back."""
    rewards = [_model_folder(tmp_path, f"r{i}", f"seed {i}".encode()) for i in range(4)]
    dyn = _model_folder(tmp_path, "dyn", b"d")
    ck = Checkpoints(reward=rewards, dynamics=dyn)
    cfg = EvalConfig(out=str(tmp_path), checkpoints=ck, trials=1, seeds=2, experiments=("main",),
                     methods=("random", "lorel_ensemble"))
    rows = plan_experiments(cfg)[0]["main"]
    ens = [s for s in rows if s.method.name == "lorel_ensemble"]
    assert {s.seed for s in ens} == {0, 1} and len(ens) == 6 * 2
    assert {(s.method.reward, s.method.reward_ensemble) for s in ens} == {(rewards[0], tuple(rewards[1:]))}
    assert {s.method.name for s in rows} == {"random", "lorel_ensemble"}
    with pytest.raises(ValueError, match="4 reward checkpoints .* but 2 evaluation seeds"):
        plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=ck, trials=1, seeds=2, experiments=("main",),
                                    methods=("lorel", "lorel_ensemble")))
    with pytest.raises(ValueError, match="4 reward checkpoints"):  # the other tables pair rewards with seeds
        plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=ck, trials=1, seeds=2,
                                    experiments=("main", "ablations"), methods=("lorel_ensemble",)))


def test_an_ensemble_on_the_true_simulator_needs_no_dynamics_and_has_its_own_identity(tmp_path):
    """lorel_ensemble_sim plans the mean of every reward on the true simulator's frames: only when named, one
    spec for all seeds (any number of rewards when no per-seed method is named), no dynamics model needed, the
    slow methods' trial count, and an identity apart from lorel_ensemble's over the same rewards."""
    from lorel.eval.specs import method_fingerprint

    rewards = [_model_folder(tmp_path, f"r{i}", f"seed {i}".encode()) for i in range(3)]
    cfg = EvalConfig(out=str(tmp_path), checkpoints=Checkpoints(reward=rewards), trials=10, seeds=2,
                     sim_trials_factor=0.3, experiments=("main",), methods=("random", "pixel_sim"))
    assert "lorel_ensemble_sim" not in {s.method.name for s in plan_experiments(cfg)[0]["main"]}
    cfg.methods = ("random", "pixel_sim", "lorel_ensemble_sim")
    exps, skipped = plan_experiments(cfg)
    ens = [s for s in exps["main"] if s.method.name == "lorel_ensemble_sim"]
    assert len(ens) == 6 * 2 * 3 and {s.trial for s in ens} == {0, 1, 2} and {s.seed for s in ens} == {0, 1}
    assert {(s.method.model, s.method.dynamics, s.method.reward, s.method.reward_ensemble) for s in ens} == {
        ("simulator", None, rewards[0], tuple(rewards[1:]))}
    assert "lorel_ensemble_sim" not in skipped
    cfg.checkpoints = Checkpoints(reward=rewards, dynamics=_model_folder(tmp_path, "dyn", b"d"))
    cfg.methods = ("lorel_ensemble", "lorel_ensemble_sim")
    by_name = {s.method.name: s.method for s in plan_experiments(cfg)[0]["main"]}
    assert method_fingerprint(by_name["lorel_ensemble"]) != method_fingerprint(by_name["lorel_ensemble_sim"])
    cfg.checkpoints = Checkpoints(reward=rewards[:1])
    _, skipped = plan_experiments(cfg)
    assert skipped["lorel_ensemble_sim"] == "needs two or more reward checkpoints (--reward A B)"


def test_an_ensemble_of_one_reward_twice_plans_as_that_reward_on_the_true_simulator(tiny_reward, tmp_path, env):
    """On the true simulator (deterministic) with the same random stream, the mean of a reward and its copy is
    that reward: lorel_ensemble_sim's plan and score are lorel_sim's, so the members are loaded and averaged."""
    import shutil

    ckpt, cache = tiny_reward
    copy = tmp_path / "copy"
    shutil.copytree(ckpt, copy)
    cem = PRESETS["sim"].with_options(samples=12, iterations=1, precision="fp32")
    single = PlannerMethod(PlannerSpec("lorel_sim", "simulator", "lorel", reward=str(ckpt), cem=cem))
    ens = PlannerMethod(PlannerSpec("lorel_ensemble_sim", "simulator", "lorel", reward=str(ckpt),
                                    reward_ensemble=(str(copy),), cem=cem))
    assert isinstance(ens.reward, list) and len(ens.reward) == 2
    rows = [run_trial(TrialSpec("main", m.spec, "open_drawer", 0, 1, "open drawer"), env=env, method=m)
            for m in (single, ens)]
    assert rows[0]["plan_score"] == pytest.approx(rows[1]["plan_score"], rel=1e-5)
    assert 0 <= rows[0]["plan_score"] <= 1
    assert rows[0]["success"] == rows[1]["success"] and rows[0]["best_progress"] == rows[1]["best_progress"]


def _trained_on(tmp_path, name: str, scene) -> str:
    """A checkpoint folder whose config.json records the scene variant of its training snapshot."""
    d = tmp_path / name
    d.mkdir()
    snapshot = {"path": "snap", "content_hash": "0" * 64}
    if scene is not None:
        snapshot["mug_slides"] = scene
    (d / "config.json").write_text(json.dumps({"format": "lorel-checkpoint/2", "family": "reward", "step": 1,
                                               "model_class": "RewardClassifier", "snapshot": snapshot}))
    return str(d)


def test_trials_run_in_the_scene_the_models_were_trained_in(tmp_path):
    """The scene variant comes from the checkpoints' training data unless asked for; a model of one scene is
    refused in the other, and models of two scenes together are refused."""
    from lorel.envs import DEFAULT_MUG_SLIDES
    from lorel.eval.harness import resolve_scene

    unl, lim, old = (_trained_on(tmp_path, n, s) for n, s in (("u", "unlimited"), ("l", "limited"), ("o", None)))

    def scene(mug_slides=None, **ck):
        return resolve_scene(EvalConfig(out=str(tmp_path), checkpoints=Checkpoints(**ck), mug_slides=mug_slides))

    assert scene(reward=[unl], dynamics=unl) == "unlimited"
    assert scene(reward=old, dynamics=lim) == "limited"
    assert scene(reward=old) == scene() == DEFAULT_MUG_SLIDES  # nothing recorded: the scene's default
    assert scene("unlimited", reward=old) == "unlimited"
    with pytest.raises(ValueError, match=f"--mug-slides limited asked, but {unl} was trained on unlimited"):
        scene("limited", reward=[unl])
    with pytest.raises(ValueError, match="different scene variants"):
        scene(reward=[lim], dynamics=unl)
    with pytest.raises(ValueError, match="unknown scene variant"):
        scene("loose")
    specs = plan_experiments(EvalConfig(out=str(tmp_path), checkpoints=Checkpoints(), trials=1, seeds=1,
                                        experiments=("main",), mug_slides="unlimited"))[0]["main"]
    assert specs and {s.scene for s in specs} == {"unlimited"}


def test_the_scene_is_part_of_a_trials_identity_and_of_where_it_runs(tmp_path):
    from lorel.eval import runner

    lim = TrialSpec("main", RandomSpec(), "move_black_mug_right", 0, 0, "move black mug right")
    unl = TrialSpec("main", RandomSpec(), "move_black_mug_right", 0, 0, "move black mug right", scene="unlimited")
    # the scene every trial ran in before the variants were part of a trial keeps the old key
    assert lim.base_key == "main|random|move_black_mug_right|original|move black mug right|0|0"
    assert unl.base_key == lim.base_key + "|scene=unlimited"
    rows = run_trials([lim, unl], tmp_path / "trials.jsonl", workers=1, progress=False)
    assert [r["scene"] for r in rows] == ["limited", "unlimited"]
    assert {k: e.mug_slides for k, e in runner._WORKER["envs"].items()} == {"limited": "limited",
                                                                             "unlimited": "unlimited"}
    layout = TASKS["move_black_mug_right"].start(trial_rng("move_black_mug_right", 0, 0))
    black_x = {}
    for k, e in runner._WORKER["envs"].items():
        e.reset(options={"layout": layout})
        black_x[k] = float(e.qpos_state[STATE_NAMES.index("black_mug_x")])
    # the task puts the mug at x = -0.2 +- 0.05; the limited slide holds it at -0.1 (docs/scene.md, "Mug slides")
    assert black_x["unlimited"] < -0.12 and black_x["limited"] > -0.105, black_x
    with pytest.raises(ValueError, match="is for the 'unlimited' scene"):
        run_trial(unl, env=runner._WORKER["envs"]["limited"], method=build_method(RandomSpec()))
    # the true simulator plans in its trials' scene
    method = build_method(PlannerSpec("oracle", "simulator", "oracle"), "unlimited")
    assert method.model.env.mug_slides == "unlimited"
