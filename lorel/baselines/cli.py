"""`lorel baselines train-lcbc` and `lorel baselines train-lcrl`."""

from __future__ import annotations

import argparse
from dataclasses import fields


def _common_args(p: argparse.ArgumentParser, defaults) -> None:
    p.add_argument("--snapshot", required=True, help="dataset snapshot folder (lorel snapshot)")
    p.add_argument("--out", required=True, help="checkpoint folder")
    p.add_argument("--steps", type=int, default=defaults.steps)
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--lr", type=float, default=defaults.lr,
                   help=f"Adam learning rate (default {defaults.lr:g}; the paper's reward used 1e-5)")
    p.add_argument("--weight-decay", type=float, default=defaults.weight_decay)
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--val-fraction", type=float, default=defaults.val_fraction, help="held-out share of episodes")
    p.add_argument("--split-seed", type=int, default=defaults.split_seed)
    p.add_argument("--val-samples", type=int, default=defaults.val_samples,
                   help="held-out (label, step) pairs scored at each evaluation")
    p.add_argument("--keep-flagged", action="store_true",
                   help="also train on labels flagged did_nothing / cant_tell (dropped by default)")
    p.add_argument("--eval-every", type=int, default=defaults.eval_every)
    p.add_argument("--log-every", type=int, default=defaults.log_every)
    p.add_argument("--ckpt-every", type=int, default=defaults.ckpt_every)
    p.add_argument("--max-minutes", type=float, default=0.0, help="stop and save after this wall time (0: no limit)")
    p.add_argument("--conv-width", type=float, default=defaults.conv_width,
                   help="channel multiplier of the conv stack (1: the paper's; smaller trains faster)")
    p.add_argument("--text-encoder", default=None, help="model name or folder (default: bundled all-MiniLM-L6-v2)")
    p.add_argument("--pooling", default=defaults.pooling, choices=["mean", "cls", "last_token"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--resume", action="store_true", help="continue the checkpoint in --out exactly")
    p.add_argument("--no-progress", action="store_true")


def _config(cls, args, **extra):
    names = {f.name for f in fields(cls)}
    vals = {k: v for k, v in vars(args).items() if k in names}
    vals.update(drop_flagged=not args.keep_flagged, progress=not args.no_progress, **extra)
    return cls(**vals)


def _run(train_fn, cfg, resume: bool) -> int:
    from ..cli import CLIError, print_json
    from ..data.snapshot import SnapshotError
    from ..text import TextEncoderError
    from .common import BaselineError

    try:
        result = train_fn(cfg, resume=resume)
    except (SnapshotError, BaselineError, TextEncoderError) as exc:
        raise CLIError(str(exc)) from exc
    print_json(result)
    return 0


def _train_lcbc(args) -> int:
    from .lcbc import LCBCConfig, train_lcbc

    return _run(train_lcbc, _config(LCBCConfig, args), args.resume)


def _train_lcrl(args) -> int:
    from .lcrl import LCRLConfig, train_lcrl

    return _run(train_lcrl, _config(LCRLConfig, args, act_refine=not args.no_refine), args.resume)


def register(sub: argparse._SubParsersAction) -> None:
    from .lcbc import LCBCConfig
    from .lcrl import LCRLConfig

    p = sub.add_parser("baselines", help="learned baselines: LCBC and LCRL")
    bsub = p.add_subparsers(dest="baselines_command", required=True)

    d = LCBCConfig(snapshot="", out="")
    t = bsub.add_parser("train-lcbc", help="language-conditioned behaviour cloning (MSE to the data's actions)")
    _common_args(t, d)
    t.set_defaults(func=_train_lcbc)

    d = LCRLConfig(snapshot="", out="")
    t = bsub.add_parser("train-lcrl", help="offline language-conditioned Q-learning (terminal reward 1 for the label)")
    _common_args(t, d)
    t.add_argument("--gamma", type=float, default=d.gamma)
    t.add_argument("--tau", type=float, default=d.tau, help="Polyak rate of the target network")
    t.add_argument("--target-samples", type=int, default=d.target_samples,
                   help="uniform action samples in the max of the TD target")
    t.add_argument("--neg-fraction", type=float, default=d.neg_fraction,
                   help="share of a batch relabelled with another episode's instruction (reward 0)")
    t.add_argument("--terminal-fraction", type=float, default=d.terminal_fraction,
                   help="share of a batch drawn at the episode's last transition")
    t.add_argument("--act-samples", type=int, default=d.act_samples, help="action samples per act() call")
    t.add_argument("--no-refine", action="store_true", help="act() without the CEM-style refit")
    t.set_defaults(func=_train_lcrl)
