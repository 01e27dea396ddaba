"""Training CLIs generated from their config dataclasses: one flag a field, the default and the help from the
field itself (its trailing comment), so no default is repeated by hand.

``--snapshot`` and ``--out`` are required; a bool becomes ``--x/--no-x``; a dict or list field takes JSON;
a ``tuple[float, float]`` two numbers; ``CHOICES`` (a class attribute) limits a field's values; ``--quiet``
is an alias of ``--no-progress``.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import textwrap
import typing

REQUIRED = ("snapshot", "out")


def field_comments(cls) -> dict[str, str]:
    """The trailing comment of each annotated field in ``cls`` and its bases (nearest class wins)."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            src = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        lines = src.splitlines()
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                line = lines[node.end_lineno - 1]
                if "#" in line:
                    out[node.target.id] = line.split("#", 1)[1].strip()
    return out


def _json_arg(text: str):
    try:
        return json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from exc


def add_config_args(p: argparse.ArgumentParser, cls, skip: tuple[str, ...] = ()) -> None:
    hints = typing.get_type_hints(cls)
    helps = field_comments(cls)
    choices = getattr(cls, "CHOICES", {})
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        flag = "--" + f.name.replace("_", "-")
        t = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        kw: dict = {"help": helps.get(f.name, ""), "dest": f.name}
        if f.name in REQUIRED:
            p.add_argument(flag, required=True, **kw)
            continue
        origin, args = typing.get_origin(t), typing.get_args(t)
        if t is bool:
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, **kw)
        elif origin is tuple:
            p.add_argument(flag, type=args[0], nargs=len(args), default=list(default), metavar=("A", "B")[:len(args)],
                           **kw)
        elif t in (dict, list) or origin in (dict, list):
            p.add_argument(flag, type=_json_arg, default=default, metavar="JSON", **kw)
        else:
            base = next((a for a in args if a is not type(None)), str) if origin is not None else t
            p.add_argument(flag, type=base, default=default, choices=choices.get(f.name), **kw)
    if any(f.name == "progress" for f in dataclasses.fields(cls)):
        p.add_argument("--quiet", dest="progress", action="store_false", help="no progress bar (= --no-progress)")


def config_from_args(cls, args: argparse.Namespace, **overrides):
    hints = typing.get_type_hints(cls)
    kw = {}
    for f in dataclasses.fields(cls):
        if hasattr(args, f.name):
            v = getattr(args, f.name)
            kw[f.name] = tuple(v) if typing.get_origin(hints[f.name]) is tuple else v
    kw.update(overrides)
    return cls(**kw)


def add_train_parser(sub: argparse._SubParsersAction, name: str, cls, func, help: str) -> argparse.ArgumentParser:
    """A training subcommand: flags from ``cls``, defaults shown in --help; returns it for extra flags."""
    t = sub.add_parser(name, help=help, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_config_args(t, cls)
    t.set_defaults(func=func)
    return t
