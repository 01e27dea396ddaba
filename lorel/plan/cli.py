"""`lorel plan tasks` (plan on the six sim tasks) and `lorel plan image` (one plan from an image file)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..core.precision import PRECISIONS


def _config(args):
    from .cem import PRESETS

    over = {k: v for k, v in {"samples": args.samples, "horizon": args.horizon, "iterations": args.iterations,
                              "elite_frac": args.elite_frac, "precision": args.precision}.items() if v is not None}
    cfg = PRESETS[args.preset].with_options(**over)
    if cfg.replan_every is None and cfg.horizon < cfg.episode_steps:
        cfg = cfg.with_options(episode_steps=cfg.horizon)
    return cfg


def _reward(path, device, compile=False):
    from ..cli import CLIError
    from .factory import load_reward_for_planning

    try:
        return load_reward_for_planning(path, device=device, compile=compile)
    except ImportError as exc:
        raise CLIError(f"the reward model code is not available ({exc})") from exc


def _model(spec: str, device: str, compile: bool = False):
    from .factory import build_model

    return build_model("simulator") if spec == "sim" else build_model("learned", spec, device, compile=compile)


def _tasks(args) -> int:
    from ..cli import CLIError, print_json
    from .tasks import evaluate_tasks, save_task_figures

    try:
        cfg = _config(args)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    if args.cost == "oracle" and args.model != "sim":
        raise CLIError("the oracle cost reads simulator states: use --model sim")
    reward = None
    if args.cost == "reward":
        if not args.reward:
            raise CLIError("--cost reward needs --reward CHECKPOINT (train one with `lorel reward train`)")
        reward = _reward(args.reward, args.device, args.compile)
    model = _model(args.model, args.device, args.compile)
    try:
        res = evaluate_tasks(model, cfg, args.cost, reward, tasks=args.tasks, trials=args.trials,
                             seed=args.seed, progress=not args.no_progress)
    finally:
        if hasattr(model, "close"):
            model.close()
    if args.out:
        save_task_figures(res, args.out)
    print_json({"model": res["model"], "cost": res["cost"], "reward": res["reward"],
                "average_success": res["average_success"], "elapsed_s": res["elapsed_s"],
                "tasks": {k: f"{v['successes']}/{v['trials']}" for k, v in res["tasks"].items()}})
    return 0


def _image(args) -> int:
    import numpy as np
    from PIL import Image

    from ..cli import CLIError, print_json
    from .factory import build_cost
    from .models import Observation
    from .planner import Planner

    def read(paths):
        ims = []
        for p in paths:
            try:
                ims.append(np.asarray(Image.open(p).convert("RGB"), np.uint8))
            except (OSError, ValueError) as exc:
                raise CLIError(f"{p}: not a readable image ({exc})") from exc
        return np.stack(ims)

    cfg = _config(args)
    dyn = _model(args.dynamics, args.device, args.compile)
    reward = _reward(args.reward, args.device, args.compile)
    cur = read(args.image)
    first = read(args.initial) if args.initial else cur
    for name, x in (("--image", cur), ("--initial", first)):
        if x.shape[0] != dyn.views or x.shape[1:3] != (dyn.image_size, dyn.image_size):
            raise CLIError(f"{name}: {x.shape[0]} image(s) of {x.shape[2]}x{x.shape[1]}; the model needs "
                           f"{dyn.views} of {dyn.image_size}x{dyn.image_size}")
    planner = Planner(dyn, build_cost("lorel", instruction=args.instruction, reward=reward), cfg)
    res = planner.plan(Observation(cur), Observation(first), seed=args.seed)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for v, img in enumerate(res.final_frame):
            Image.fromarray(img).save(out / f"predicted_final_view{v}.png")
        (out / "plan.json").write_text(json.dumps({"actions": res.actions.tolist(), "score": res.score}, indent=2))
    print_json({"instruction": args.instruction, "predicted_reward": res.score, "actions": res.actions.round(4).tolist(),
                "timing": res.timing, "versions": res.versions})
    return 0


def _cem_args(p):
    p.add_argument("--preset", choices=["sim", "robot"], default="sim")
    p.add_argument("--samples", type=int)
    p.add_argument("--horizon", type=int)
    p.add_argument("--iterations", type=int)
    p.add_argument("--elite-frac", type=float)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", choices=list(PRECISIONS),
                   help="arithmetic of the rollouts and the reward: auto (default: bf16 where the hardware has "
                        "bf16 matrix units, else fp32), bf16 or fp32")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the dynamics model and the reward (faster plans after tens of seconds of "
                        "compiling; pays for many plans)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="CEM planning: on the six sim tasks, or once from an image")
    ps = p.add_subparsers(dest="plan_command", required=True)

    t = ps.add_parser("tasks", help="plan on the simulated tasks and count successes (first figures)")
    t.add_argument("--model", default="sim", help="'sim' (the true simulator) or a dynamics checkpoint folder")
    t.add_argument("--cost", choices=["reward", "oracle"], default="reward")
    t.add_argument("--reward", help="reward checkpoint (run folder or checkpoint folder)")
    t.add_argument("--tasks", nargs="+", help="task names (default: all six)")
    t.add_argument("--trials", type=int, default=5)
    t.add_argument("--out", help="folder for result.json, table.md, success.png, episodes.png")
    t.add_argument("--no-progress", action="store_true")
    _cem_args(t)
    t.set_defaults(func=_tasks)

    i = ps.add_parser("image", help="one plan from image file(s) with the learned model and the reward")
    i.add_argument("--dynamics", required=True)
    i.add_argument("--reward", required=True)
    i.add_argument("--instruction", required=True)
    i.add_argument("--image", nargs="+", required=True, help="current view, one file per camera")
    i.add_argument("--initial", nargs="+", help="the episode's first view (s0); default: --image")
    i.add_argument("--out")
    _cem_args(i)
    i.set_defaults(func=_image)
