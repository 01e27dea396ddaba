"""The `lorel` command. Each stage registers its own subcommands (see COMMAND_MODULES)."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys

# Modules that add subcommands: each has `register(subparsers)`; a stage whose
# module is not written yet simply has no commands.
COMMAND_MODULES = [
    "lorel.data.cli",
    "lorel.reward.cli",
    "lorel.dynamics.cli",
    "lorel.plan.cli",
    "lorel.baselines.cli",
    "lorel.eval.cli",
    "app.cli",
]


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lorel", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        mod.register(sub)
    return p


def print_json(obj) -> None:
    print(json.dumps(obj, indent=2, default=str))


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    try:
        rc = args.func(args)
    except CLIError as exc:
        print(f"lorel: error: {exc}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as exc:
        # Library errors name the file and the problem; show them without a traceback.
        if type(exc).__module__.startswith(("lorel", "app", "builtins")):
            print(f"lorel: error: {exc}", file=sys.stderr)
            return 2
        raise
    return int(rc or 0)


if __name__ == "__main__":
    # Run the canonical module so subcommands' `lorel.cli.CLIError` is the class caught here.
    from lorel.cli import main as _main

    sys.exit(_main())
