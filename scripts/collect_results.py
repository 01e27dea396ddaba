"""Copy a reproduction run's results (tables, JSON, plots) into the repository's results/ folder,
with the command, commit and machine they came from. Checkpoints and data stay behind."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import subprocess
from pathlib import Path

KEEP = {".json", ".jsonl", ".md", ".png", ".csv", ".txt"}
MAX_FILE = 4 * 1024 * 1024


def _cpu() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", required=True)
    ap.add_argument("--dest", required=True)
    ap.add_argument("--scale", default="small")
    args = ap.parse_args(argv)
    run, dest = Path(args.run), Path(args.dest)
    dest.mkdir(parents=True, exist_ok=True)
    copied = []
    for sub in ("eval", "reward_report", "dynamics_report"):
        for p in sorted((run / sub).rglob("*")) if (run / sub).is_dir() else []:
            if p.is_file() and p.suffix in KEEP and p.stat().st_size <= MAX_FILE:
                target = dest / sub / p.relative_to(run / sub)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(p, target)
                copied.append(str(target.relative_to(dest)))
    for name in ("stage_times.txt", "snapshot.json", "steps.txt"):
        if (run / name).exists():
            shutil.copy2(run / name, dest / name)
    ck = run / "checkpoints"
    for p in sorted(ck.rglob("*")) if ck.is_dir() else []:
        if p.name in ("metrics.csv", "learning_curve.png") or (p.suffix == ".png" and p.stat().st_size < MAX_FILE):
            target = dest / "training" / p.relative_to(ck)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, target)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    # The results folder itself is being rewritten now; only changes elsewhere make the commit inexact.
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                 f":(exclude){dest}"], capture_output=True, text=True).stdout.strip())
    try:
        import torch

        torch_v = torch.__version__
    except ImportError:
        torch_v = "?"
    info = {
        "command": f"bash scripts/reproduce.sh --scale {args.scale}",
        "commit": commit + (" (with uncommitted changes)" if dirty else ""),
        "finished": dt.datetime.now(dt.timezone.utc).isoformat(),
        "machine": {"cpu": _cpu(), "cores": os.cpu_count(), "python": platform.python_version(), "torch": torch_v,
                    "platform": platform.platform()},
    }
    (dest / "run_info.json").write_text(json.dumps(info, indent=2))
    parts = [f"# Reproduction results ({args.scale})\n",
             f"Command: `{info['command']}`  \nCommit: `{info['commit']}`  \n"
             f"Machine: {info['machine']['cpu']}, {info['machine']['cores']} cores, no GPU, torch {torch_v}  \n"
             f"Finished: {info['finished']}\n"]
    if (run / "stage_times.txt").exists():
        parts.append("## Stage times\n\n```\n" + (run / "stage_times.txt").read_text() + "```\n")
    for name in ("main", "generalisation", "ablations"):
        md = run / "eval" / f"{name}.md"
        if md.exists():
            parts.append(md.read_text())
    (dest / "README.md").write_text("\n".join(parts))
    print(f"copied {len(copied)} files to {dest}")


if __name__ == "__main__":
    main()
