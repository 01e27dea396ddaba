"""`lorel dynamics train` and `lorel dynamics report`."""

from __future__ import annotations

import argparse
import os


def _train(args) -> int:
    from ..cli import print_json
    from ..core.cli import config_from_args
    from .train import TrainConfig, train

    result = train(config_from_args(TrainConfig, args))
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
    from ..core.cli import add_train_parser
    from .train import TrainConfig

    p = sub.add_parser("dynamics", help="action-conditioned video prediction model")
    dsub = p.add_subparsers(dest="dynamics_command", required=True)
    add_train_parser(dsub, "train", TrainConfig, _train,
                     "train on the training episodes of a snapshot (resumable; torchrun for DDP)")

    r = dsub.add_parser("report", help="held-out PSNR/SSIM per horizon vs copy-the-first-frame, and a frame strip")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--snapshot", help="default: the training snapshot (its held-out split)")
    r.add_argument("--episodes", type=int, default=200, help="at most this many held-out episodes")
    r.add_argument("--strip-episodes", type=int, default=4)
    r.add_argument("--device", default="cpu")
    r.set_defaults(func=_report)
