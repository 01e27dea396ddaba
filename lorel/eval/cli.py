"""`lorel evaluate`: the paper's simulated tables, measured by our code."""

from __future__ import annotations

import argparse
import json


def _evaluate(args) -> int:
    from ..cli import CLIError
    from .harness import Checkpoints, EvalConfig, evaluate

    ck = Checkpoints(reward=args.reward, reward_pm=args.reward_pm, reward_no_flipped=args.reward_no_flipped,
                     reward_no_diff=args.reward_no_diff, dynamics=args.dynamics, lcbc=args.lcbc, lcrl=args.lcrl,
                     lpips_weights=args.lpips_weights)
    try:
        cem = json.loads(args.cem) if args.cem else {}
    except ValueError as exc:
        raise CLIError(f"--cem must be a JSON object of planner options: {exc}") from exc
    exps = ("main", "generalisation", "ablations") if args.experiment == "all" else (args.experiment,)
    cfg = EvalConfig(out=args.out, checkpoints=ck, trials=args.trials, seeds=args.seeds, workers=args.workers,
                     experiments=exps, methods=tuple(args.methods) if args.methods else None, cem=cem,
                     replan_every=args.replan_every, sim_trials_factor=args.sim_trials_factor,
                     generalisation_trials=args.gen_trials, ablation_trials=args.ablation_trials,
                     mug_slides=args.mug_slides)
    try:
        summary = evaluate(cfg)
    except ValueError as exc:  # e.g. rewards and seeds that do not pair up
        raise CLIError(str(exc)) from exc
    for name in exps:
        print(summary[name]["markdown"])
    for k, v in summary["skipped"].items():
        print(f"not run: {k}: {v}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="run the six-task evaluation, rephrasings and ablations")
    p.add_argument("--experiment", choices=["main", "generalisation", "ablations", "all"], default="main")
    p.add_argument("--out", required=True, help="results folder (trials.jsonl there makes reruns resume)")
    p.add_argument("--reward", nargs="+", help="LOReL reward checkpoint, or one per training seed (evaluation "
                   "seed s plans with the s-th; their number must equal --seeds, except when --methods names "
                   "lorel_ensemble or lorel_ensemble_sim without lorel and lorel_sim: then any number, all averaged at "
                   "every seed)")
    p.add_argument("--reward-pm", help="reward checkpoint trained without the pretrained LM (-PM)")
    p.add_argument("--reward-no-flipped", help="reward checkpoint trained without flipped negatives")
    p.add_argument("--reward-no-diff", help="reward checkpoint trained without different-instruction negatives")
    p.add_argument("--dynamics", help="dynamics checkpoint")
    p.add_argument("--lcbc", help="LCBC policy checkpoint")
    p.add_argument("--lcrl", help="LCRL policy checkpoint")
    p.add_argument("--lpips-weights", help="folder with alexnet*.pth and alex.pth (LPIPS baseline)")
    p.add_argument("--methods", nargs="+", help="restrict the main table to these methods; lorel_ensemble (the "
                   "mean of every --reward checkpoint, not the paper's method), lorel_ensemble_sim (that mean "
                   "planned on the true simulator) and pixel_sim (the goal-image cost planned on the true simulator, a "
                   "diagnostic) run only when named here")
    p.add_argument("--trials", type=int, default=10, help="trials per task per seed")
    p.add_argument("--gen-trials", type=int, help="trials per task, category and seed in the generalisation "
                   "experiment (default: --trials)")
    p.add_argument("--ablation-trials", type=int, help="trials per task and seed for the ablations "
                   "(default: --trials)")
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--cem", help='planner options as JSON, e.g. \'{"samples": 200, "iterations": 3}\'')
    p.add_argument("--replan-every", type=int, help="closed-loop: replan every k steps (default open-loop)")
    p.add_argument("--sim-trials-factor", type=float, default=1.0,
                   help="fraction of trials for the true-simulator methods (they are the slowest)")
    p.add_argument("--mug-slides", choices=["limited", "unlimited"],
                   help="scene variant the trials run in (docs/scene.md); default: the one the checkpoints' "
                   "training data was collected in (refused if they differ), else the scene's default")
    p.set_defaults(func=_evaluate)
