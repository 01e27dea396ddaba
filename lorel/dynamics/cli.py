"""`lorel dynamics train` and `lorel dynamics report`."""

from __future__ import annotations

import argparse
import json
import os


def _train(args) -> int:
    from ..cli import CLIError, print_json
    from ..data.snapshot import SnapshotError
    from .checkpoint import CheckpointError
    from .train import TrainConfig, train

    try:
        model = json.loads(args.model) if args.model else {}
    except ValueError as exc:
        raise CLIError(f"--model is not JSON: {exc}") from exc
    cfg = TrainConfig(snapshot=args.snapshot, out=args.out, preset=args.preset, model=model, steps=args.steps,
                      batch_size=args.batch_size, lr=args.lr, decode_steps=args.decode_steps,
                      val_fraction=args.val_fraction, seed=args.seed, eval_every=args.eval_every,
                      log_every=args.log_every, ckpt_every=args.ckpt_every, max_minutes=args.max_minutes,
                      stop_after=args.stop_after,
                      device=args.device, threads=args.threads, val_episodes=args.val_episodes,
                      warmup=min(args.warmup, max(1, args.steps // 10)) if args.warmup else 0,
                      progress=not args.no_progress)
    try:
        result = train(cfg, resume=args.resume)
    except (SnapshotError, CheckpointError) as exc:
        raise CLIError(str(exc)) from exc
    if int(os.environ.get("RANK", "0")) == 0:
        print_json(result)
    return 0


def _report(args) -> int:
    from ..cli import CLIError
    from ..data.snapshot import SnapshotError
    from .checkpoint import CheckpointError
    from .report import run_report

    try:
        rep = run_report(args.checkpoint, args.out, snapshot=args.snapshot, max_episodes=args.episodes,
                         strip_episodes=args.strip_episodes, device=args.device)
    except (SnapshotError, CheckpointError) as exc:
        raise CLIError(str(exc)) from exc
    print(rep["table"], end="")
    print(rep["summary"])
    print(f"held out: {rep['held_out']} ({rep['episodes']} episodes); wrote {args.out}/report.json, table.md, strip.png")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dynamics", help="action-conditioned video prediction model")
    dsub = p.add_subparsers(dest="dynamics_command", required=True)

    t = dsub.add_parser("train", help="train on every episode of a snapshot (resumable; torchrun for DDP)")
    t.add_argument("--snapshot", required=True)
    t.add_argument("--out", required=True, help="checkpoint folder")
    t.add_argument("--preset", default="small", help="model size: small (default) or tiny")
    t.add_argument("--model", help="JSON overrides of the model settings, e.g. '{\"hidden\": 128}'")
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--batch-size", type=int, default=32)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--warmup", type=int, default=100)
    t.add_argument("--decode-steps", type=int, default=6, help="frames decoded per sequence per step")
    t.add_argument("--val-fraction", type=float, default=0.1)
    t.add_argument("--val-episodes", type=int, default=64)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--eval-every", type=int, default=200)
    t.add_argument("--log-every", type=int, default=25)
    t.add_argument("--ckpt-every", type=int, default=200)
    t.add_argument("--max-minutes", type=float, default=0.0, help="stop and save after this long (resume later)")
    t.add_argument("--stop-after", type=int, default=0, help="stop and save after this many steps (resume later)")
    t.add_argument("--device", default="auto")
    t.add_argument("--threads", type=int, default=0)
    t.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=_train)

    r = dsub.add_parser("report", help="held-out PSNR/SSIM per horizon vs copy-the-first-frame, and a frame strip")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--snapshot", help="default: the training snapshot (its held-out split)")
    r.add_argument("--episodes", type=int, default=200, help="at most this many held-out episodes")
    r.add_argument("--strip-episodes", type=int, default=4)
    r.add_argument("--device", default="cpu")
    r.set_defaults(func=_report)
