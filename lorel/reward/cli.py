"""`lorel reward train` and `lorel reward report`.

The train flags are generated from TrainConfig's fields (CleanRL style), so a
new hyperparameter is one line in the dataclass.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing


def _add_config_args(p: argparse.ArgumentParser) -> None:
    from .train import TrainConfig

    hints = typing.get_type_hints(TrainConfig)
    skip = {"snapshot", "out", "progress"}
    for f in dataclasses.fields(TrainConfig):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        t, default = hints[f.name], f.default
        if t is bool:
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
        elif f.name == "scale":
            p.add_argument(flag, type=float, nargs=2, default=list(default), metavar=("MIN", "MAX"))
        elif t in (int, float):
            p.add_argument(flag, type=t, default=default)
        else:  # str | None
            p.add_argument(flag, default=default)


def _train(args) -> int:
    from ..cli import CLIError, print_json
    from ..text import TextEncoderError
    from .checkpoint import CheckpointError
    from .sampler import RewardDataError
    from .train import TrainConfig, train

    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
          if hasattr(args, f.name) and f.name != "progress"}
    kw["scale"] = tuple(kw["scale"])
    if args.no_noisy_positives:
        kw["alpha"] = 0.0
    cfg = TrainConfig(**kw, progress=not args.quiet)
    try:
        summary = train(cfg)
    except (RewardDataError, TextEncoderError, CheckpointError, FileExistsError) as exc:
        raise CLIError(str(exc)) from exc
    if summary.get("out") and (not summary.get("ddp") or _rank() == 0):
        print_json(summary)
    return 0


def _rank() -> int:
    import os

    return int(os.environ.get("RANK", "0"))


def _report(args) -> int:
    from ..cli import CLIError, print_json
    from ..text import TextEncoderError
    from .checkpoint import CheckpointError
    from .report import reward_report
    from .sampler import RewardDataError

    try:
        rep = reward_report(args.checkpoint, args.out, snapshot=args.snapshot, fresh_episodes=args.fresh_episodes,
                            fresh_seed=args.fresh_seed, top=args.top, device=args.device, progress=not args.quiet)
    except (RewardDataError, TextEncoderError, CheckpointError) as exc:
        raise CLIError(str(exc)) from exc
    print_json({k: rep[k] for k in ("held_out", "rankings", "fresh") if k in rep})
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reward", help="LOReL reward classifier: train, report")
    rs = p.add_subparsers(dest="reward_command", required=True)

    t = rs.add_parser("train", help="train R(s0, s, l) on a dataset snapshot (torchrun for several processes)",
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument("--snapshot", required=True, help="dataset snapshot folder")
    t.add_argument("--out", default="runs/reward", help="run folder (best/, last/, metrics.csv, learning_curve.png)")
    _add_config_args(t)
    t.add_argument("--no-noisy-positives", action="store_true", help="ablation: alpha = 0 whatever --alpha says")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)

    r = rs.add_parser("report", help="reward quality on held-out and fresh episodes, ranking grids",
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("--checkpoint", required=True, help="run folder (uses best/) or checkpoint folder")
    r.add_argument("--out", required=True, help="folder for report.json, CSVs and PNGs")
    r.add_argument("--snapshot", help="snapshot to evaluate on (default: the one the checkpoint names)")
    r.add_argument("--fresh-episodes", type=int, default=200, help="new random sim episodes (0 = skip)")
    r.add_argument("--fresh-seed", type=int, default=900_000_000)
    r.add_argument("--top", type=int, default=6, help="transitions per row in the ranking grids")
    r.add_argument("--device", default="cpu")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_report)
