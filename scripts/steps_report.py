"""The steps each training of a run folder got, against the steps asked for, and why it stopped; with the
held-out test figures of the checkpoint each run selected (on its validation split), and for a reward whether
it left the class prior.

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
    runs = [(f, json.loads(f.read_text())) for f in sorted(root.glob("*/summary.json"))]
    runs = [(f, s) for f, s in runs if "family" in s and "step" in s]  # an evaluation's summary.json is not one
    if not runs:
        raise SystemExit(f"{root}: no */summary.json of a training (no finished training there)")
    for f, s in runs:
        a = s.get("arithmetic", {})
        how = a.get("precision", "fp32") + (" compiled" if a.get("compiled") else "")
        how += f" ema {s['ema']:g}" if s.get("ema") else ""
        print(f"  {f.parent.name:20s} {s['step']:>7} of {s['steps']:>7} steps, stopped by {s['stopped']:10s} "
              f"{s['elapsed_s']:>7.0f} s  {how:14s} {_held_out(s)}")


def _held_out(s: dict) -> str:
    t = s.get("test") or {}
    if not t:
        return ""
    at = f"test at step {s.get('test_step', (s.get('best') or {}).get('step', '?'))}:"
    if "auc" in t:
        prior = s.get("left_prior", t.get("left_prior"))
        left = "" if prior is None else f", left the prior {'yes' if prior else 'NO'}"
        pred = (f"; on predicted last frames balanced {100 * t['pred_bal_acc']:.1f} %, AUC {t['pred_auc']:.3f}"
                if "pred_bal_acc" in t else "")
        return f"{at} acc {100 * t['acc']:.1f} %, balanced {100 * t['bal_acc']:.1f} %, AUC {t['auc']:.3f}{left}{pred}"
    if "psnr" in t:
        copy = f" (copying the first frame {t['copy_psnr']:.2f})" if "copy_psnr" in t else ""
        return f"{at} PSNR {t['psnr']:.2f} dB{copy}"
    return at + " " + ", ".join(f"{k} {v:.3g}" for k, v in t.items() if isinstance(v, (int, float)))


if __name__ == "__main__":
    main()
