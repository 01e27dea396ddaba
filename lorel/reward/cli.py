"""`lorel reward train` and `lorel reward report`.

The train flags are generated from TrainConfig's fields (lorel.core.cli), so a
new hyperparameter is one line in the dataclass.
"""

from __future__ import annotations

import argparse


def _train(args) -> int:
    from ..cli import CLIError, print_json
    from ..core.cli import config_from_args
    from ..text import TextEncoderError
    from .sampler import RewardDataError
    from .train import TrainConfig, train

    cfg = config_from_args(TrainConfig, args, **({"alpha": 0.0} if args.no_noisy_positives else {}))
    try:
        summary = train(cfg)
    except (RewardDataError, TextEncoderError) as exc:
        raise CLIError(str(exc)) from exc
    if _rank() == 0:
        print_json(summary)
    return 0


def _rank() -> int:
    import os

    return int(os.environ.get("RANK", "0"))


def _report(args) -> int:
    from ..cli import CLIError, print_json
    from ..text import TextEncoderError
    from .checkpoint import CheckpointError
    from .predicted import PredictedFramesError
    from .report import reward_report
    from .sampler import RewardDataError

    try:
        rep = reward_report(args.checkpoint, args.out, snapshot=args.snapshot, fresh_episodes=args.fresh_episodes,
                            fresh_seed=args.fresh_seed, top=args.top, device=args.device, progress=not args.quiet,
                            predicted_frames=args.predicted_frames)
    except (RewardDataError, TextEncoderError, CheckpointError, PredictedFramesError) as exc:
        raise CLIError(str(exc)) from exc
    print_json({k: rep[k] for k in ("held_out", "rankings", "fresh", "predicted_frames") if k in rep})
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from ..core.cli import add_train_parser
    from .train import TrainConfig

    p = sub.add_parser("reward", help="LOReL reward classifier: train, report")
    rs = p.add_subparsers(dest="reward_command", required=True)
    t = add_train_parser(rs, "train", TrainConfig, _train,
                         "train R(s0, s, l) on a dataset snapshot (torchrun for several processes)")
    t.add_argument("--no-noisy-positives", action="store_true", help="ablation: alpha = 0 whatever --alpha says")

    r = rs.add_parser("report", help="reward quality on held-out and fresh episodes, ranking grids",
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("--checkpoint", required=True, help="run folder (uses best/) or checkpoint folder")
    r.add_argument("--out", required=True, help="folder for report.json, CSVs and PNGs")
    r.add_argument("--snapshot", help="snapshot to evaluate on (default: the one the checkpoint names)")
    r.add_argument("--fresh-episodes", type=int, default=200, help="new random sim episodes (0 = skip)")
    r.add_argument("--fresh-seed", type=int, default=900_000_000)
    r.add_argument("--top", type=int, default=6, help="transitions per row in the ranking grids")
    r.add_argument("--device", default="cpu")
    r.add_argument("--predicted-frames", metavar="DYNAMICS",
                   help="a dynamics checkpoint: also score held-out pairs and rankings on its predicted last frames")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_report)
