"""The paper's simulated experiments: which methods, instructions and trials each one runs."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..envs import TASKS
from ..plan.cem import PRESETS, CEMConfig
from . import report
from .runner import run_trials, with_fingerprints
from .specs import KEYLESS_SCENE, MethodSpec, PlannerSpec, PolicySpec, RandomSpec, TrialSpec

REPHRASINGS_FILE = Path(__file__).with_name("rephrasings.json")
# "project_written": free rephrasings written by this project's authors (the paper's fifth category
# was written by people it recruited; ours were not).
CATEGORIES = ["original", "unseen_verb", "unseen_noun", "unseen_verb_noun", "project_written"]
POOLED = "rephrased_pooled"  # the four rephrased categories together (tables and AUC reports)
MAIN_ORDER = ["lorel", "lorel_ensemble", "lorel_sim", "lorel_ensemble_sim", "oracle", "lcbc", "lcrl", "pixel",
              "pixel_sim", "lpips", "random"]


def rephrasings() -> dict[str, dict[str, list[str]]]:
    data = json.loads(REPHRASINGS_FILE.read_text())
    return {k: v for k, v in data.items() if not k.startswith("_")}


@dataclass
class Checkpoints:
    # One LOReL reward, or one per training seed: evaluation seed s then plans with reward[s] (the paper's
    # seeds are training seeds). The other models were trained once; every seed uses them.
    reward: str | list[str] | None = None
    reward_pm: str | None = None
    reward_no_flipped: str | None = None
    reward_no_diff: str | None = None
    dynamics: str | None = None
    lcbc: str | None = None
    lcrl: str | None = None
    lpips_weights: str | None = None


@dataclass
class EvalConfig:
    out: str
    checkpoints: Checkpoints
    trials: int = 10  # per task per seed
    seeds: int = 2
    workers: int = 2
    experiments: tuple[str, ...] = ("main", "generalisation", "ablations")
    methods: tuple[str, ...] | None = None  # restrict the main experiment
    cem: dict = field(default_factory=dict)  # planner options over the sim preset (CEMConfig fields)
    replan_every: int | None = None
    sim_trials_factor: float = 1.0  # fewer trials for the slow true-simulator methods if < 1
    generalisation_trials: int | None = None  # per task, category and seed (default: trials)
    ablation_trials: int | None = None  # per task and seed for the ablations (default: trials)
    # the scene variant the trials run in (docs/scene.md, "Mug slides"); None: the one the checkpoints' training
    # data was collected in, or the scene's default when none records it
    mug_slides: str | None = None


def reward_seeds(ck: Checkpoints, seeds: int) -> list[str | None]:
    """The LOReL reward checkpoint of each evaluation seed. Several rewards are training seeds and must
    match --seeds one to one, so no seed silently reuses another's model."""
    r = ck.reward
    if r is None or isinstance(r, str):
        return [r] * seeds
    r = list(r)
    if len(r) == 1:
        return r * seeds
    if len(r) != seeds:
        raise ValueError(f"{len(r)} reward checkpoints (one per training seed) but {seeds} evaluation seeds; "
                         "give one reward per seed or set --seeds to the number of rewards (or, for an ensemble "
                         "of all of them, --experiment main --methods lorel_ensemble or lorel_ensemble_sim without lorel "
                         "and lorel_sim)")
    return r


PER_SEED_REWARD = ("lorel", "lorel_sim")  # main-table methods whose seed s plans with reward training seed s
ENSEMBLE_METHODS = ("lorel_ensemble", "lorel_ensemble_sim")  # every seed plans with the mean of all the rewards


def ensemble_only(cfg: EvalConfig) -> bool:
    """Whether the run asks for no method that pairs rewards with seeds (only the main table, and --methods
    without lorel and lorel_sim): then any number of rewards may be given, all of them members of
    lorel_ensemble and lorel_ensemble_sim, which plan every seed with their mean."""
    return (set(cfg.experiments) == {"main"} and bool(cfg.methods)
            and not any(m in cfg.methods for m in PER_SEED_REWARD))


def all_rewards(ck: Checkpoints) -> list:
    r = ck.reward
    return [] if r is None else [r] if isinstance(r, (str, os.PathLike)) else list(r)


def checkpoint_paths(ck: Checkpoints) -> list[str]:
    """Every model checkpoint the run was given (not the LPIPS weights, which are not trained on our data)."""
    out = [str(p) for p in all_rewards(ck)]
    for name in ("reward_pm", "reward_no_flipped", "reward_no_diff", "dynamics", "lcbc", "lcrl"):
        p = getattr(ck, name)
        if p:
            out.append(str(p))
    return out


def scene_of_checkpoint(path: str) -> str | list | None:
    """The scene variant a checkpoint's training snapshot was collected in, as its config.json records it (None
    for a checkpoint that does not: trained before snapshots recorded it, or on robot data)."""
    from ..core.checkpoint import CheckpointError, find_checkpoint, read_config, trained_scene

    try:
        return trained_scene(read_config(find_checkpoint(path)))
    except CheckpointError:  # not readable here: the method that loads it says why, in its own words
        return None


def resolve_scene(cfg: EvalConfig) -> str:
    """The scene the trials run in: --mug-slides if given, else the one every checkpoint was trained in. A
    checkpoint trained in another scene than the one asked for, or checkpoints from different scenes, are refused:
    a model planning in a scene it never saw would be measured against the wrong physics without a word."""
    from ..envs import DEFAULT_MUG_SLIDES, MUG_SLIDES

    if cfg.mug_slides is not None and cfg.mug_slides not in MUG_SLIDES:
        raise ValueError(f"unknown scene variant {cfg.mug_slides!r}; choose from {list(MUG_SLIDES)}")
    recorded = {}
    for p in checkpoint_paths(cfg.checkpoints):
        if _exists(p):
            scene = scene_of_checkpoint(p)
            if scene is not None:
                recorded[p] = scene if isinstance(scene, str) else "mixed (" + ", ".join(map(str, scene)) + ")"
    scenes = sorted(set(recorded.values()))
    if cfg.mug_slides is not None:
        other = {p: v for p, v in recorded.items() if v != cfg.mug_slides}
        if other:
            raise ValueError(f"--mug-slides {cfg.mug_slides} asked, but " + "; ".join(
                f"{p} was trained on {v} data" for p, v in sorted(other.items()))
                + " (docs/scene.md, \"Mug slides\"); evaluate in the scene the models were trained in")
        return cfg.mug_slides
    if len(scenes) > 1 or (scenes and scenes[0] not in MUG_SLIDES):
        raise ValueError("the checkpoints were trained in different scene variants: " + "; ".join(
            f"{p}: {v}" for p, v in sorted(recorded.items())) + "; give models of one scene, or --mug-slides")
    return scenes[0] if scenes else DEFAULT_MUG_SLIDES


def _exists(p) -> bool:
    if isinstance(p, (list, tuple)):
        return bool(p) and all(_exists(x) for x in p)
    return bool(p) and Path(p).exists()


def _per_seed(make, rewards: list) -> list:
    """One method spec per evaluation seed, built from that seed's reward (the same spec when they agree)."""
    built = {}
    for r in rewards:
        if r not in built:
            built[r] = make(r)
    return [built[r] for r in rewards]


def cem_config(cfg: EvalConfig) -> CEMConfig:
    """The planner settings of every planning method: the sim preset with the run's options."""
    try:
        return PRESETS["sim"].with_options(**cfg.cem, **({"replan_every": cfg.replan_every}
                                                         if cfg.replan_every else {}))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"planner options {cfg.cem} (replan every {cfg.replan_every}): {exc}") from exc


def main_methods(ck: Checkpoints, cfg: EvalConfig) -> tuple[dict[str, MethodSpec | list[MethodSpec]], dict[str, str]]:
    """Method specs for the main table (a list of one spec per seed where the spec depends on the seed's
    reward), and the methods that cannot run here with the reason."""
    cem = cem_config(cfg)
    rewards = all_rewards(ck) if ensemble_only(cfg) else reward_seeds(ck, cfg.seeds)
    specs, skipped = {}, {}
    specs["random"] = RandomSpec()
    specs["oracle"] = PlannerSpec("oracle", "simulator", "oracle", cem=cem)
    if _exists(ck.reward):
        specs["lorel_sim"] = _per_seed(lambda r: PlannerSpec("lorel_sim", "simulator", "lorel", reward=r, cem=cem),
                                       rewards)
    else:
        skipped["lorel_sim"] = "no reward checkpoint"
    if _exists(ck.reward) and _exists(ck.dynamics):
        specs["lorel"] = _per_seed(lambda r: PlannerSpec("lorel", "learned", "lorel", reward=r, dynamics=ck.dynamics,
                                                         cem=cem), rewards)
    else:
        skipped["lorel"] = "needs reward and dynamics checkpoints"
    # Reward ensembles, asked for by name only (not the paper's method): every seed plans with the mean of all
    # the rewards, through the dynamics model (lorel_ensemble) or on the true simulator's frames (_sim)
    distinct = list(dict.fromkeys(str(r) for r in rewards if r))
    for name in ENSEMBLE_METHODS:
        if not (cfg.methods and name in cfg.methods):
            continue
        sim = name.endswith("_sim")
        if len(distinct) >= 2 and (sim or _exists(ck.dynamics)):
            specs[name] = PlannerSpec(name, "simulator" if sim else "learned", "lorel", reward=distinct[0],
                                      reward_ensemble=tuple(distinct[1:]), dynamics=None if sim else ck.dynamics,
                                      cem=cem)
        else:
            skipped[name] = "needs two or more reward checkpoints (--reward A B)" + ("" if sim else " and dynamics")
    if cfg.methods and "pixel_sim" in cfg.methods:  # asked for by name only: a diagnostic, not a paper baseline
        # Pixel's goal-image cost on the true simulator's frames: what the goal image is worth as a cost
        # without the dynamics model's errors, beside lorel_sim (docs/protocol.md, "Evaluation")
        specs["pixel_sim"] = PlannerSpec("pixel_sim", "simulator", "pixel", cem=cem)
    if _exists(ck.dynamics):
        specs["pixel"] = PlannerSpec("pixel", "learned", "pixel", dynamics=ck.dynamics, cem=cem)
        try:
            from ..plan.goal_image import load_lpips

            load_lpips(ck.lpips_weights)
            specs["lpips"] = PlannerSpec("lpips", "learned", "lpips", dynamics=ck.dynamics,
                                         lpips_weights=ck.lpips_weights, cem=cem)
        except FileNotFoundError as exc:
            skipped["lpips"] = str(exc)
    else:
        skipped["pixel"] = skipped["lpips"] = "no dynamics checkpoint"
    for name in ("lcbc", "lcrl"):
        p = getattr(ck, name)
        if _exists(p):
            specs[name] = PolicySpec(name, p)
        else:
            skipped[name] = f"no {name} checkpoint"
    if cfg.methods:
        specs = {k: v for k, v in specs.items() if k in cfg.methods}
    return specs, skipped


def _trials(experiment, method, cfg, instructions_by_task, categories=("original",), factor=1.0, scene=None):
    """``method``: one spec for every seed, or a list with one spec per seed."""
    n = max(1, round(cfg.trials * factor))
    per_seed = method if isinstance(method, list) else [method] * cfg.seeds
    out = []
    for task in TASKS:
        for cat in categories:
            phrases = instructions_by_task[task][cat]
            for seed in range(cfg.seeds):
                for trial in range(n):
                    # Several rephrasings per category: trials cycle through them.
                    out.append(TrialSpec(experiment, per_seed[seed], task, seed, trial,
                                         phrases[trial % len(phrases)], cat, scene=scene or KEYLESS_SCENE))
    return out


def plan_experiments(cfg: EvalConfig) -> tuple[dict[str, list[TrialSpec]], dict[str, str]]:
    ck = cfg.checkpoints
    scene = resolve_scene(cfg)
    reph = rephrasings()
    original = {t: {"original": [TASKS[t].instruction]} for t in TASKS}
    experiments, skipped = {}, {}
    if "main" in cfg.experiments:
        specs, skipped = main_methods(ck, cfg)
        rows = []
        for name, spec in specs.items():
            first = spec[0] if isinstance(spec, list) else spec
            slow = isinstance(first, PlannerSpec) and first.slow
            rows += _trials("main", spec, cfg, original, factor=cfg.sim_trials_factor if slow else 1.0, scene=scene)
        experiments["main"] = rows
    cem = cem_config(cfg)

    def planner(name, rewards):
        return _per_seed(lambda r: PlannerSpec(name, "learned", "lorel", reward=r, dynamics=ck.dynamics, cem=cem),
                         rewards)

    if "generalisation" in cfg.experiments:
        rows = []
        for name, reward in (("lorel", ck.reward), ("lorel_pm", ck.reward_pm)):
            if _exists(reward) and _exists(ck.dynamics):
                spec = planner(name, reward_seeds(Checkpoints(reward=reward), cfg.seeds))
                factor = (cfg.generalisation_trials or cfg.trials) / cfg.trials
                rows += _trials("generalisation", spec, cfg, reph, categories=CATEGORIES, factor=factor, scene=scene)
            else:
                skipped[f"generalisation/{name}"] = "needs its reward checkpoint and the dynamics checkpoint"
        experiments["generalisation"] = rows
    if "ablations" in cfg.experiments:
        rows = []
        for name, reward in (("lorel", ck.reward), ("lorel_no_flipped_negatives", ck.reward_no_flipped),
                             ("lorel_no_diff_instr_negatives", ck.reward_no_diff)):
            if _exists(reward) and _exists(ck.dynamics):
                spec = planner(name, reward_seeds(Checkpoints(reward=reward), cfg.seeds))
                factor = (cfg.ablation_trials or cfg.trials) / cfg.trials
                rows += _trials("ablations", spec, cfg, original, factor=factor, scene=scene)
            else:
                skipped[f"ablations/{name}"] = "needs its reward checkpoint and the dynamics checkpoint"
        experiments["ablations"] = rows
    return experiments, skipped


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    experiments, skipped = plan_experiments(cfg)
    experiments = {k: with_fingerprints(v) for k, v in experiments.items()}
    all_specs = [s for rows in experiments.values() for s in rows]
    # The same (method and its models, task, seed, trial, instruction) in two experiments is run once.
    unique = {}
    for s in all_specs:
        unique.setdefault(_identity(s), s)
    done = {_identity(s): r for s, r in zip(unique.values(),
                                            run_trials(list(unique.values()), out / "trials.jsonl",
                                                       workers=cfg.workers, progress=progress))}
    rewards = ck_rewards(cfg)
    summary = {"skipped": skipped, "config": {"trials_per_task_per_seed": cfg.trials, "seeds": cfg.seeds,
                                             "generalisation_trials": cfg.generalisation_trials,
                                             "ablation_trials": cfg.ablation_trials,
                                             "sim_trials_factor": cfg.sim_trials_factor,
                                             "reward_per_seed": rewards,
                                             "training_seeds": len(set(rewards)) if any(rewards) else 0,
                                             "ensemble_rewards": [str(r) for r in all_rewards(cfg.checkpoints)]
                                             if set(ENSEMBLE_METHODS) & set(cfg.methods or ()) else [],
                                             "cem": cfg.cem, "replan_every": cfg.replan_every,
                                             # the scene every planned trial runs in (resolve_scene)
                                             "mug_slides": all_specs[0].scene if all_specs else resolve_scene(cfg)}}
    rows_of = {name: [dict(done[_identity(s)], experiment=name, category=s.category) for s in specs]
               for name, specs in experiments.items()}
    refs = references(rows_of)
    for name, rows in rows_of.items():
        summary[name] = write_experiment(name, rows, out, skipped, refs,
                                         training_seeds=summary["config"]["training_seeds"])
    report.write_json(summary, out / "summary.json")
    return summary


def ck_rewards(cfg: EvalConfig) -> list[str | None]:
    """Each seed's own reward; none where no method plans a seed with its own (ensemble_only)."""
    if ensemble_only(cfg):
        return [None] * cfg.seeds
    return [str(r) if r else None for r in reward_seeds(cfg.checkpoints, cfg.seeds)]


def _identity(s: TrialSpec):
    return (s.method.name, s.fingerprint, s.task, s.seed, s.trial, s.instruction)


def references(rows_of: dict[str, list[dict]]) -> dict[str, list[dict]]:
    """The trials every table is compared with: Random and LOReL on the original instructions, from the
    main experiment (or LOReL's own rows of the experiment when main was not run)."""
    main = rows_of.get("main", [])
    refs = {"random": [r for r in main if r["method"] == "random"],
            "lorel": [r for r in main if r["method"] == "lorel"]}
    if not refs["lorel"]:
        for rows in rows_of.values():
            refs["lorel"] = [r for r in rows if r["method"] == "lorel" and r["category"] == "original"]
            if refs["lorel"]:
                break
    return refs


SAME = "lorel, same instruction"
GEN_NOTE = ("Δ vs lorel: against LOReL on the original instructions (the main table's trials, or this "
            "experiment's original row), so LOReL's own rows show what a rephrasing costs. Δ vs lorel, same "
            "instruction: against LOReL's trial of the same instruction from the same start state (task, seed, "
            "trial, category, instruction), so another method's rows show whether it is below LOReL on the same "
            f"words. {POOLED}: the four rephrased categories' trials together (its Δ vs random and vs lorel "
            "are left out: its trials share their start states, four to one original trial).")


def _same_key(row: dict) -> tuple:
    return (row["task"], row["seed"], row["trial"], row["category"], row["instruction"])


def write_experiment(name: str, rows: list[dict], out: Path, skipped: dict,
                     refs: dict[str, list[dict]] | None = None, training_seeds: int = 1) -> dict:
    refs = refs if refs is not None else references({name: rows})
    with open(out / f"{name}_trials.json", "w") as f:
        json.dump(rows, f)
    if name == "main":
        table = report.success_table(rows)
        compared = report.comparisons(rows, refs)
        order = MAIN_ORDER + sorted(m for m in table if m not in MAIN_ORDER)  # a method of its own is shown too
        md = report.markdown_main(table, order, compared, training_seeds=training_seeds)
        report.bar_chart(table, order, out / "main_average.png", "Six-task average success",
                         paper=report.PAPER_AVERAGE)
        report.per_task_chart(table, order, out / "main_per_task.png", "Success per task")
    elif name == "generalisation":
        tables, compared = {}, {}
        md_parts = []
        lorel_gen = [r for r in rows if r["method"] == "lorel"]
        for method in sorted({r["method"] for r in rows}):
            mine = [r for r in rows if r["method"] == method]
            t = report.success_table(mine, group="category")
            rephrased = [dict(r, category=POOLED) for r in mine if r["category"] != "original"]
            if rephrased:
                t[POOLED] = report.success_table(rephrased, group="category")[POOLED]
            tables[method] = t
            compared[method] = report.comparisons(mine, refs, group="category")
            if method != "lorel" and lorel_gen:  # against LOReL's own trials of the same instruction and start
                for c in list(CATEGORIES) + [POOLED]:
                    ours = [r for r in mine if (r["category"] != "original" if c == POOLED else r["category"] == c)]
                    compared[method].setdefault(c, {})[SAME] = report.compare(ours, lorel_gen, key=_same_key)
            col = 0 if method == "lorel" else 1
            paper = {k: v[col] for k, v in report.PAPER_GENERALISATION.items()}
            md_parts.append(f"### {method}\n\n" + report.markdown_grouped(
                t, list(CATEGORIES) + [POOLED], paper, compared=compared[method], training_seeds=training_seeds,
                references=("random", "lorel", SAME)) + "\n\n" + GEN_NOTE)
            report.bar_chart(t, CATEGORIES, out / f"generalisation_{method}.png",
                             f"Rephrased instructions: {method}", paper=paper)
        md = "\n\n".join(md_parts)
        table = tables
    else:
        table = report.success_table(rows)
        compared = report.comparisons(rows, refs)
        order = ["lorel", "lorel_no_flipped_negatives", "lorel_no_diff_instr_negatives"]
        md = report.markdown_grouped(table, order, report.PAPER_ABLATIONS, compared=compared,
                                     training_seeds=training_seeds)
        report.bar_chart(table, order, out / "ablations.png", "Ablations", paper=report.PAPER_ABLATIONS)
    notes = [f"- {k}: not run ({v})" for k, v in skipped.items() if k.startswith(f"{name}/") or
             (name == "main" and "/" not in k)]
    text = f"## {name}\n\n{md}\n" + ("\n" + "\n".join(notes) + "\n" if notes else "")
    (out / f"{name}.md").write_text(text)
    return {"table": table, "comparisons": compared, "markdown": text}
