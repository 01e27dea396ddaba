"""The steps each training of a run folder got, against the steps asked for, and why it stopped.

    python scripts/steps_report.py runs/reproduce-small/checkpoints
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    root = Path(sys.argv[1])
    runs = sorted(root.glob("*/summary.json"))
    if not runs:
        raise SystemExit(f"{root}: no */summary.json (no finished training there)")
    for f in runs:
        s = json.loads(f.read_text())
        a = s.get("arithmetic", {})
        how = a.get("precision", "fp32") + (" compiled" if a.get("compiled") else "")
        print(f"  {f.parent.name:20s} {s['step']:>7} of {s['steps']:>7} steps, stopped by {s['stopped']:10s} "
              f"{s['elapsed_s']:>7.0f} s  {how}")


if __name__ == "__main__":
    main()
