"""How well a LOReL reward ranks the futures a planner compares: many candidates from one start state.

The held-out test split and scripts/rephrasing_auc.py score pairs from different episodes; the planner asks
something else: of M action sequences from the same start state, which one completes the instruction. This
script rolls M uniform random sequences from each of K evaluation start states of every task in the true
simulator (the first CEM iteration of the lorel_sim method, without the learned dynamics), scores each final
frame with each reward checkpoint, and reports per task:

- base: the share of candidates that succeed (the task's success test on the final state);
- top-1: how often the best-scored candidate succeeds (what one CEM iteration would execute), against base;
- elite: the share of the top-scored 10 % (CEM's elites, which the next iteration's sampling is refitted to;
  ``--elite-frac``) that succeed, averaged over the start states;
- AUC: the rank AUC of the scores against success within each start state, averaged over the start states
  that have both outcomes.

    MUJOCO_GL=egl .venv/bin/python scripts/ranking_diagnostic.py --checkpoint RUN_A --label A \
        --checkpoint RUN_B --label B --starts 8 --candidates 200 --out OUT

Two options widen what is ranked:

- ``--pixel`` adds the Pixel baseline's score (minus the mean squared error to the trial's goal image, the image
  the evaluation gives that method) as one more column, so the reward and the goal image are ranked on the same
  candidates;
- ``--dynamics RUN`` also scores every candidate on the final frame a learned dynamics model predicts for the same
  actions (what the planner with that model ranks), while success still comes from the true simulator. The
  tables then come twice: on the true frames and on the predicted ones.

Start states are the evaluation's (lorel.eval.runner.trial_rng, seed 0, trials 0..K-1), so they are the main
table's seed-0 starts. Writes OUT/ranking.md, OUT/ranking.json (a row a start state: each candidate's success,
its task progress, the signed distance the task's value moved, and each scorer's scores) and OUT/ranking.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

_W: dict = {}


def _init(checkpoints: list[str], cameras: tuple[str, ...], scene: str, pixel: bool = False,
          dynamics: str | None = None, latent_samples: int = 1, hand_from: str = "observation"):
    import torch

    torch.set_num_threads(1)
    from lorel.envs import LorelTabletopEnv
    from lorel.plan.factory import build_model, load_reward_for_planning

    _W["env"] = LorelTabletopEnv(cameras=cameras, mug_slides=scene)
    _W["model"] = build_model("simulator", cameras=cameras, mug_slides=scene)
    _W["learned"] = build_model("learned", dynamics) if dynamics else None
    _W["rewards"] = [load_reward_for_planning(c) for c in checkpoints]
    _W["pixel"] = pixel
    _W["latent_samples"] = latent_samples
    _W["hand_from"] = hand_from
    _W["costs"] = {}  # (reward index, task) -> its LorelRewardCost: the instruction encoded once a worker


def _one(job: tuple[str, int, int, int]) -> dict:
    import torch

    from lorel.eval.methods import _observe
    from lorel.eval.runner import trial_rng
    from lorel.plan.costs import LorelRewardCost
    from lorel.plan.goal_image import PixelGoalCost
    from lorel.envs import TASKS

    task_name, start, candidates, seed = job
    task = TASKS[task_name]
    env = _W["env"]
    layout = task.start(trial_rng(task_name, 0, start))
    env.reset(options={"layout": layout})
    q0 = env.qpos_state
    obs = _observe(env)
    g = torch.Generator().manual_seed(seed * 1_000_003 + start)
    actions = torch.rand(candidates, 20, 5, generator=g) * 2 - 1
    roll = _W["model"].bind(obs, need_frames=True, need_states=True)(actions)
    progress = [task.progress(q0, s.numpy()) for s in roll.states]  # how far each candidate moved the task's value
    success = np.array([bool(task.success(q0, s.numpy())) for s in roll.states])
    binds = []
    for i, r in enumerate(_W["rewards"]):
        cost = _W["costs"].get((i, task_name))
        if cost is None:
            cost = _W["costs"][(i, task_name)] = LorelRewardCost(r.scorer, task.instruction, r.version)
        binds.append(cost.bind(obs))
    if _W["pixel"]:  # the goal image the evaluation renders for this trial (the env's state is kept)
        binds.append(PixelGoalCost(env.render_goal(task)).bind(obs))

    def scores(rollout) -> list[list[float]]:
        with torch.no_grad():
            return [b(rollout).numpy().astype(float).tolist() for b in binds]

    out = {"task": task_name, "start": start, "success": success.tolist(), "progress": progress,
           "scores": scores(roll)}
    if _W["learned"] is not None:  # the same actions through the learned model: the frames the planner ranks
        k = _W["latent_samples"]  # a stochastic model: each candidate's mean score over k draws of z, as the planner
        extra = {"latent_samples": k} if k > 1 else {}
        if _W["hand_from"] != "observation":
            extra["hand_from"] = _W["hand_from"]
        roll = _W["learned"].bind(obs, need_frames=True, **extra)(actions)
        out["pred_scores"] = [np.asarray(s).reshape(-1, k).mean(1).tolist() for s in scores(roll)]
    return out


def auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """The rank AUC (lorel.reward.train.roc_auc); None when one outcome is absent."""
    from lorel.reward.train import roc_auc

    a = roc_auc(scores, labels)
    return None if np.isnan(a) else a


def elite_count(candidates: int, elite_frac: float) -> int:
    """How many elites CEM keeps of ``candidates`` (lorel.plan.cem.CEMConfig.elites)."""
    from lorel.plan.cem import CEMConfig

    return CEMConfig(samples=candidates, elite_frac=elite_frac).elites


def elite_share(scores: np.ndarray, success: np.ndarray, elite_frac: float = 0.1) -> float:
    """The success share of one start's top-scored candidates as CEM keeps them (ties in candidate order, as
    argmax breaks them for top-1)."""
    return float(success[np.argsort(-scores, kind="stable")[:elite_count(len(scores), elite_frac)]].mean())


def summarise(rows: list[dict], labels: list[str], field: str = "scores", elite_frac: float = 0.1) -> dict:
    """task -> base rate, share of starts with any success, and per scorer (in ``labels`` order, the columns of
    ``field``) its top-1 rate, the success share of its elites (the top ``elite_frac``, as CEM counts them) and
    its mean within-start AUC."""
    from lorel.envs import TASKS

    table = {}
    for t in TASKS:
        mine = [r for r in rows if r["task"] == t]
        per = {}
        for i, lab in enumerate(labels):
            top, elite, aucs = [], [], []
            for r in mine:
                s, y = np.asarray(r[field][i]), np.asarray(r["success"], bool)
                top.append(bool(y[int(np.argmax(s))]))
                elite.append(elite_share(s, y, elite_frac))
                a = auc(s, y)
                if a is not None:
                    aucs.append(a)
            per[lab] = {"top1": float(np.mean(top)), "elite": float(np.mean(elite)),
                        "auc": float(np.mean(aucs)) if aucs else None,
                        "starts_with_both": len(aucs)}
        table[t] = {"base": float(np.mean([np.mean(r["success"]) for r in mine])),
                    "any_success": float(np.mean([any(r["success"]) for r in mine])), "scorers": per}
    return table


def markdown(table: dict, labels: list[str]) -> list[str]:
    lines = ["| task | candidates succeeding | starts with any success | "
             + " | ".join(f"{lab} top-1 | {lab} elite | {lab} AUC" for lab in labels) + " |",
             "| --- | --- | --- | " + " | ".join("--- | --- | ---" for _ in labels) + " |"]
    for t, v in table.items():
        cells = []
        for lab in labels:
            p = v["scorers"][lab]
            cells.append(f"{100 * p['top1']:.0f} % | {100 * p['elite']:.0f} % | "
                         + (f"{p['auc']:.2f} ({p['starts_with_both']})"
                                                          if p["auc"] is not None else "–"))
        lines.append(f"| {t} | {100 * v['base']:.0f} % | {100 * v['any_success']:.0f} % | " + " | ".join(cells) + " |")
    means = []
    for lab in labels:
        tops = [v["scorers"][lab]["top1"] for v in table.values()]
        elites = [v["scorers"][lab]["elite"] for v in table.values()]
        aucs = [v["scorers"][lab]["auc"] for v in table.values() if v["scorers"][lab]["auc"] is not None]
        means.append(f"{100 * np.mean(tops):.0f} % | {100 * np.mean(elites):.0f} % | "
                     + (f"{np.mean(aucs):.2f}" if aucs else "–"))
    lines.append(f"| mean | {100 * np.mean([v['base'] for v in table.values()]):.0f} % | | " + " | ".join(means) + " |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", required=True, help="reward run folder (repeat)")
    ap.add_argument("--label", action="append", help="a name for each checkpoint, same order")
    ap.add_argument("--pixel", action="store_true", help="rank by the Pixel baseline's goal-image cost too")
    ap.add_argument("--dynamics", help="dynamics run folder: also rank on the final frames it predicts")
    ap.add_argument("--latent-samples", type=int, default=1, help="a stochastic dynamics model: draws of z a "
                    "candidate, its predicted-frame score their mean (the planner's latent_samples)")
    ap.add_argument("--hand-from", choices=["observation", "image"], default="observation",
                    help="a hand_walk dynamics model: start its walk at the simulator's measured hand (observation) "
                    "or at its estimate from the image (the planner's hand_from)")
    ap.add_argument("--starts", type=int, default=8, help="start states a task")
    ap.add_argument("--candidates", type=int, default=200, help="random action sequences a start state")
    ap.add_argument("--seed", type=int, default=0, help="seed of the candidates' actions")
    ap.add_argument("--elite-frac", type=float, default=0.1, help="the top share of candidates counted as CEM's "
                    "elites in the elite column (the planner's default: 0.1)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True)
    ap.add_argument("--mug-slides", choices=["limited", "unlimited"], help="scene variant (docs/scene.md); default: "
                    "the one the rewards were trained in, as `lorel evaluate` picks it")
    args = ap.parse_args()
    labels = args.label or [Path(c).name for c in args.checkpoint]
    if len(labels) != len(args.checkpoint):
        ap.error("give one --label per --checkpoint")
    if len(set(labels)) != len(labels) or (args.pixel and "pixel" in labels):
        ap.error("the labels must differ from each other (and from 'pixel' with --pixel)")
    for c in args.checkpoint:
        if not Path(c).exists():
            ap.error(f"{c}: no such reward checkpoint")
    if not 0.0 < args.elite_frac <= 1.0:
        ap.error(f"--elite-frac must be in (0, 1], got {args.elite_frac}")
    if args.dynamics and not Path(args.dynamics).exists():
        ap.error(f"{args.dynamics}: no such dynamics checkpoint")
    if args.latent_samples < 1 or (args.latent_samples > 1 and not args.dynamics):
        ap.error("--latent-samples must be >= 1, and above 1 only with --dynamics")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tqdm import tqdm

    from lorel.eval.harness import Checkpoints, EvalConfig, resolve_scene

    try:
        scene = resolve_scene(EvalConfig(out=args.out, checkpoints=Checkpoints(reward=list(args.checkpoint)),
                                         mug_slides=args.mug_slides))
    except ValueError as exc:
        ap.error(str(exc))
    args.mug_slides = scene  # recorded in ranking.json's config
    if args.dynamics:  # a model that cannot load is named before the workers start
        from lorel.plan.factory import build_model

        try:
            learned = build_model("learned", args.dynamics)
        except ValueError as exc:  # CheckpointError: not a dynamics run, or one of another family
            ap.error(f"{args.dynamics}: {exc}")
        if args.latent_samples > 1 and not learned.latent_dim:
            ap.error(f"--latent-samples {args.latent_samples}: {args.dynamics} is a deterministic model (no latent)")
        if args.hand_from != "observation" and not learned.hand_walk:
            ap.error(f"--hand-from {args.hand_from}: {args.dynamics} has no hand walk")
    elif args.hand_from != "observation":
        ap.error("--hand-from is for a hand_walk --dynamics model")
    scorers = labels + (["pixel"] if args.pixel else [])

    from lorel.envs import TASKS

    jobs = [(t, k, args.candidates, args.seed) for t in TASKS for k in range(args.starts)]
    init = (args.checkpoint, ("lorel_front",), scene, args.pixel, args.dynamics, args.latent_samples, args.hand_from)
    with get_context("spawn").Pool(args.workers, _init, init) as pool:
        rows = list(tqdm(pool.imap(_one, jobs), total=len(jobs), desc="start states"))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = summarise(rows, scorers, elite_frac=args.elite_frac)
    predicted = summarise(rows, scorers, "pred_scores", args.elite_frac) if args.dynamics else None
    (out / "ranking.json").write_text(json.dumps({"config": vars(args), "labels": scorers, "table": table,
                                                  "table_predicted": predicted, "rows": rows}, indent=1))
    lines = [f"Within-start ranking: {args.candidates} uniform random action sequences from each of {args.starts} "
             f"evaluation start states a task (seed-0 starts), rolled in the true simulator ({scene} mug slides); "
             f"success on the final "
             f"state. top-1: the best-scored candidate succeeds; elite: the share of the top-scored "
             f"{elite_count(args.candidates, args.elite_frac)} (CEM's elites) that succeed; AUC: within each start "
             f"state, averaged over the starts with both outcomes (their number in brackets)."
             + (" pixel: minus the mean squared error to the trial's goal image (the Pixel baseline's cost)."
                if args.pixel else ""), ""]
    if predicted is not None:
        lines += ["Scored on the true simulator's final frames:", ""]
    lines += markdown(table, scorers)
    if predicted is not None:
        lines += ["", f"Scored on the final frames the dynamics model {args.dynamics} predicts for the same actions "
                  "(success still from the simulator):", ""] + markdown(predicted, scorers)
    (out / "ranking.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("true simulator", table)] + ([("predicted frames", predicted)] if predicted is not None else [])
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 3.6 * len(panels)), squeeze=False)
    w = 0.8 / (len(scorers) + 1)
    for ax, (name, tab) in zip(axes[:, 0], panels):
        x = np.arange(len(tab))
        ax.bar(x - 0.4 + w / 2, [100 * v["base"] for v in tab.values()], w, label="base rate", color="0.7")
        for i, lab in enumerate(scorers):
            ax.bar(x - 0.4 + w * (i + 1.5), [100 * v["scorers"][lab]["top1"] for v in tab.values()], w,
                   label=f"{lab} top-1")
        ax.set_xticks(x, [t.replace("_", " ") for t in tab], fontsize=8)
        ax.set_ylabel("% of start states / candidates")
        ax.set_title(f"best of {args.candidates} random futures succeeds, scored on {name}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ranking.png", dpi=120)
    return 0


if __name__ == "__main__":
    sys.exit(main())
