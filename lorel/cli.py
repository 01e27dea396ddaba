"""The `lorel` command. Each stage registers its own subcommands (see COMMAND_MODULES); other
packages (the annotation service in app/) add theirs through the "lorel.commands" entry points."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from importlib.metadata import entry_points

# The library's own stages: each module has `register(subparsers)`.
COMMAND_MODULES = [
    "lorel.data.cli",
    "lorel.reward.cli",
    "lorel.dynamics.cli",
    "lorel.plan.cli",
    "lorel.baselines.cli",
    "lorel.eval.cli",
    "lorel.demo.cli",
]
# Entry points of this group name a command and the `register(subparsers)` that adds it (one function may
# add several commands; it is called once). lorel never imports those packages by name.
ENTRY_POINT_GROUP = "lorel.commands"


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def _load_problem(ep, exc: BaseException) -> str:
    module = ep.value.split(":", 1)[0]
    dist = f" (declared by {ep.dist.name} {ep.dist.version})" if getattr(ep, "dist", None) else ""
    where = f"entry point {ep.name} = {ep.value}{dist}"
    if isinstance(exc, ModuleNotFoundError) and exc.name and module.startswith(exc.name):
        return (f"`lorel {ep.name}` comes from the package {module.split('.')[0]!r}, which is not installed "
                f"({where}); install it, e.g. `pip install -e .` in the repository")
    return (f"`lorel {ep.name}` is unavailable: its package failed to load ({where}): "
            f"{type(exc).__name__}: {exc}; reinstall it (`pip install -e .`) or fix the error")


def _unavailable(sub, name: str, problem: str) -> None:
    """A stand-in command, listed in --help, that says why the real one is missing (main() answers it
    before parsing, so whatever options the user gave do not matter)."""
    sub.add_parser(name, help=f"(unavailable: {problem.split(':')[0]})", add_help=False)


def register_entry_points(sub) -> dict[str, str]:
    """Add each entry point's commands; -> {command: why it is unavailable} for those that failed."""
    unavailable: dict[str, str] = {}
    by_target: dict[str, list] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        by_target.setdefault(ep.value, []).append(ep)
    for eps in by_target.values():
        try:
            eps[0].load()(sub)
        except Exception as exc:  # noqa: BLE001 - any failure of a plug-in is reported, never fatal to lorel
            for ep in eps:
                if ep.name not in sub.choices:
                    unavailable[ep.name] = _load_problem(ep, exc)
                    _unavailable(sub, ep.name, unavailable[ep.name])
    return unavailable


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lorel", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    p.unavailable = register_entry_points(sub)  # on the parser, not in every command's namespace
    return p


def print_json(obj) -> None:
    print(json.dumps(obj, indent=2, default=str))


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    missing = parser.unavailable
    if argv and argv[0] in missing:
        print(f"lorel: error: {missing[argv[0]]}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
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
