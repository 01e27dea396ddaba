"""`lorel baselines train-lcbc` and `lorel baselines train-lcrl`; flags generated from the config dataclasses."""

from __future__ import annotations

import argparse


def _run(train_fn, cfg_cls, args) -> int:
    from ..cli import CLIError, print_json
    from ..core.cli import config_from_args
    from ..text import TextEncoderError

    try:
        result = train_fn(config_from_args(cfg_cls, args))
    except TextEncoderError as exc:
        raise CLIError(str(exc)) from exc
    print_json(result)
    return 0


def _train_lcbc(args) -> int:
    from .lcbc import LCBCConfig, train_lcbc

    return _run(train_lcbc, LCBCConfig, args)


def _train_lcrl(args) -> int:
    from .lcrl import LCRLConfig, train_lcrl

    return _run(train_lcrl, LCRLConfig, args)


def register(sub: argparse._SubParsersAction) -> None:
    from ..core.cli import add_train_parser
    from .lcbc import LCBCConfig
    from .lcrl import LCRLConfig

    p = sub.add_parser("baselines", help="learned baselines: LCBC and LCRL")
    bsub = p.add_subparsers(dest="baselines_command", required=True)
    add_train_parser(bsub, "train-lcbc", LCBCConfig, _train_lcbc,
                     "language-conditioned behaviour cloning (MSE to the data's actions)")
    add_train_parser(bsub, "train-lcrl", LCRLConfig, _train_lcrl,
                     "offline language-conditioned Q-learning (terminal reward 1 for the label)")
