"""How well a LOReL reward ranks the futures a planner compares: many candidates from one start state.

The held-out test split and scripts/rephrasing_auc.py score pairs from different episodes; the planner asks
something else: of M action sequences from the same start state, which one completes the instruction. This
script rolls M uniform random sequences from each of K evaluation start states of every task in the true
simulator (the first CEM iteration of the lorel_sim method, without the learned dynamics), scores each final
frame with each reward checkpoint, and reports per task:

- base: the share of candidates that succeed (the task's success test on the final state);
- top-1: how often the best-scored candidate succeeds (what one CEM iteration would execute), against base;
- AUC: the rank AUC of the scores against success within each start state, averaged over the start states
  that have both outcomes.

    MUJOCO_GL=egl .venv/bin/python scripts/ranking_diagnostic.py --checkpoint RUN_A --label A \
        --checkpoint RUN_B --label B --starts 8 --candidates 200 --out OUT

Start states are the evaluation's (lorel.eval.runner.trial_rng, seed 0, trials 0..K-1), so they are the main
table's seed-0 starts. Writes OUT/ranking.md, OUT/ranking.json and OUT/ranking.png.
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


def _init(checkpoints: list[str], cameras: tuple[str, ...], scene: str):
    import torch

    torch.set_num_threads(1)
    from lorel.envs import LorelTabletopEnv
    from lorel.plan.factory import build_model, load_reward_for_planning

    _W["env"] = LorelTabletopEnv(cameras=cameras, mug_slides=scene)
    _W["model"] = build_model("simulator", cameras=cameras, mug_slides=scene)
    _W["rewards"] = [load_reward_for_planning(c) for c in checkpoints]
    _W["costs"] = {}  # (reward index, task) -> its LorelRewardCost: the instruction encoded once a worker


def _one(job: tuple[str, int, int, int]) -> dict:
    import torch

    from lorel.eval.methods import _observe
    from lorel.eval.runner import trial_rng
    from lorel.plan.costs import LorelRewardCost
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
    success = np.array([bool(task.success(q0, s.numpy())) for s in roll.states])
    scores = []
    with torch.no_grad():
        for i, r in enumerate(_W["rewards"]):
            cost = _W["costs"].get((i, task_name))
            if cost is None:
                cost = _W["costs"][(i, task_name)] = LorelRewardCost(r.scorer, task.instruction, r.version)
            scores.append(cost.bind(obs)(roll).numpy().astype(float).tolist())
    return {"task": task_name, "start": start, "success": success.tolist(), "scores": scores}


def auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """The rank AUC (lorel.reward.train.roc_auc); None when one outcome is absent."""
    from lorel.reward.train import roc_auc

    a = roc_auc(scores, labels)
    return None if np.isnan(a) else a


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", required=True, help="reward run folder (repeat)")
    ap.add_argument("--label", action="append", help="a name for each checkpoint, same order")
    ap.add_argument("--starts", type=int, default=8, help="start states a task")
    ap.add_argument("--candidates", type=int, default=200, help="random action sequences a start state")
    ap.add_argument("--seed", type=int, default=0, help="seed of the candidates' actions")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True)
    ap.add_argument("--mug-slides", choices=["limited", "unlimited"], help="scene variant (docs/scene.md); default: "
                    "the one the rewards were trained in, as `lorel evaluate` picks it")
    args = ap.parse_args()
    labels = args.label or [Path(c).name for c in args.checkpoint]
    if len(labels) != len(args.checkpoint):
        ap.error("give one --label per --checkpoint")
    for c in args.checkpoint:
        if not Path(c).exists():
            ap.error(f"{c}: no such reward checkpoint")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from tqdm import tqdm

    from lorel.eval.harness import Checkpoints, EvalConfig, resolve_scene

    try:
        scene = resolve_scene(EvalConfig(out=args.out, checkpoints=Checkpoints(reward=list(args.checkpoint)),
                                         mug_slides=args.mug_slides))
    except ValueError as exc:
        ap.error(str(exc))
    args.mug_slides = scene  # recorded in ranking.json's config

    from lorel.envs import TASKS

    jobs = [(t, k, args.candidates, args.seed) for t in TASKS for k in range(args.starts)]
    with get_context("spawn").Pool(args.workers, _init, (args.checkpoint, ("lorel_front",), scene)) as pool:
        rows = list(tqdm(pool.imap(_one, jobs), total=len(jobs), desc="start states"))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = {}
    for t in TASKS:
        mine = [r for r in rows if r["task"] == t]
        base = float(np.mean([np.mean(r["success"]) for r in mine]))
        per = {}
        for i, lab in enumerate(labels):
            top, aucs = [], []
            for r in mine:
                s, y = np.asarray(r["scores"][i]), np.asarray(r["success"], bool)
                top.append(bool(y[int(np.argmax(s))]))
                a = auc(s, y)
                if a is not None:
                    aucs.append(a)
            per[lab] = {"top1": float(np.mean(top)), "auc": float(np.mean(aucs)) if aucs else None,
                        "starts_with_both": len(aucs)}
        table[t] = {"base": base, "any_success": float(np.mean([any(r["success"]) for r in mine])), "rewards": per}
    (out / "ranking.json").write_text(json.dumps({"config": vars(args), "labels": labels, "table": table,
                                                  "rows": rows}, indent=1))
    lines = [f"Within-start ranking: {args.candidates} uniform random action sequences from each of {args.starts} "
             f"evaluation start states a task (seed-0 starts), rolled in the true simulator ({scene} mug slides); "
             f"success on the final "
             f"state. top-1: the best-scored candidate succeeds; AUC: within each start state, averaged over the "
             f"starts with both outcomes (their number in brackets).", "",
             "| task | candidates succeeding | starts with any success | "
             + " | ".join(f"{lab} top-1 | {lab} AUC" for lab in labels) + " |",
             "| --- | --- | --- | " + " | ".join("--- | ---" for _ in labels) + " |"]
    for t, v in table.items():
        cells = []
        for lab in labels:
            p = v["rewards"][lab]
            cells.append(f"{100 * p['top1']:.0f} % | " + (f"{p['auc']:.2f} ({p['starts_with_both']})"
                                                          if p["auc"] is not None else "–"))
        lines.append(f"| {t} | {100 * v['base']:.0f} % | {100 * v['any_success']:.0f} % | " + " | ".join(cells) + " |")
    means = []
    for lab in labels:
        tops = [v["rewards"][lab]["top1"] for v in table.values()]
        aucs = [v["rewards"][lab]["auc"] for v in table.values() if v["rewards"][lab]["auc"] is not None]
        means.append(f"{100 * np.mean(tops):.0f} % | {np.mean(aucs):.2f}")
    lines.append(f"| mean | {100 * np.mean([v['base'] for v in table.values()]):.0f} % | | " + " | ".join(means) + " |")
    (out / "ranking.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 3.6))
    x = np.arange(len(table))
    w = 0.8 / (len(labels) + 1)
    ax.bar(x - 0.4 + w / 2, [100 * v["base"] for v in table.values()], w, label="base rate", color="0.7")
    for i, lab in enumerate(labels):
        ax.bar(x - 0.4 + w * (i + 1.5), [100 * v["rewards"][lab]["top1"] for v in table.values()], w,
               label=f"{lab} top-1")
    ax.set_xticks(x, [t.replace("_", " ") for t in table], fontsize=8)
    ax.set_ylabel("% of start states / candidates")
    ax.set_title(f"best of {args.candidates} random futures (true simulator) succeeds", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ranking.png", dpi=120)
    return 0


if __name__ == "__main__":
    sys.exit(main())
