"""`lorel demo-models export`: the shipped demo checkpoints (models/demo/) from a reward run and a dynamics run."""

from __future__ import annotations

import argparse

from .models import DEMO_MODELS_DIR


def _export(args) -> int:
    from ..cli import CLIError, print_json
    from .models import DemoModelsError, export_demo_models

    try:
        manifest = export_demo_models(args.reward, args.dynamics, args.out, command=args.command, dtype=args.dtype,
                                      commit=args.commit, cache_dir=args.cache_dir, measure=not args.no_measure)
    except DemoModelsError as exc:
        raise CLIError(str(exc)) from exc
    print_json({"out": args.out, "dtype": manifest["dtype"], "commit": manifest["commit"],
                "bytes": {k: m["weights_bytes"] for k, m in manifest["models"].items()},
                "rounding": manifest.get("rounding")})
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo-models", help="the demo checkpoints `lorel serve --demo` plans with (models/demo/)")
    dsub = p.add_subparsers(dest="demo_command", required=True)
    e = dsub.add_parser("export", help="round a reward run and a dynamics run to 16 bits into a demo folder, with "
                                       "a manifest (sizes, commit, training command, held-out figures)")
    e.add_argument("--reward", required=True, help="reward run folder (its best/) or checkpoint folder")
    e.add_argument("--dynamics", required=True, help="dynamics run folder (its best/) or checkpoint folder")
    e.add_argument("--out", default=str(DEMO_MODELS_DIR),
                   help="the demo folder, replaced whole (default: this checkout's models/demo/)")
    e.add_argument("--command", required=True, help="the command(s) that trained the two runs, for the manifest")
    e.add_argument("--dtype", choices=["bf16", "fp16"], default="bf16")
    e.add_argument("--commit", help="the commit the runs were trained at (default: this checkout's HEAD)")
    e.add_argument("--cache-dir", help="text-embedding cache for the rounding check")
    e.add_argument("--no-measure", action="store_true", help="skip the fp32-vs-16-bit output check")
    e.set_defaults(func=_export)
