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
    from ..core.cli import add_config_args
    from .lcbc import LCBCConfig
    from .lcrl import LCRLConfig

    p = sub.add_parser("baselines", help="learned baselines: LCBC and LCRL")
    bsub = p.add_subparsers(dest="baselines_command", required=True)
    fmt = argparse.ArgumentDefaultsHelpFormatter
    t = bsub.add_parser("train-lcbc", formatter_class=fmt,
                        help="language-conditioned behaviour cloning (MSE to the data's actions)")
    add_config_args(t, LCBCConfig)
    t.set_defaults(func=_train_lcbc)
    t = bsub.add_parser("train-lcrl", formatter_class=fmt,
                        help="offline language-conditioned Q-learning (terminal reward 1 for the label)")
    add_config_args(t, LCRLConfig)
    t.set_defaults(func=_train_lcrl)
