"""Accuracy parity of two training runs of one family that differ only in arithmetic (issue 10).

Prints, for each run, what it used (summary.json "arithmetic"), its steps and wall time, the held-out
test figures of its best/ checkpoint, and the validation metric at every step both runs evaluated; then
the difference at the last common step. For the reward, the figures are accuracy and balanced accuracy
(points) and AUC; for dynamics, PSNR (dB).

    python scripts/parity.py RUN_A RUN_B [--out results/speed/parity_reward.md]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

FIGURES = {"reward": [("acc", 100, "pt"), ("bal_acc", 100, "pt"), ("auc", 1, "")],
           "dynamics": [("psnr", 1, "dB"), ("mse", 1, "")]}


def load(run: Path) -> tuple[dict, dict, list[dict]]:
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "best" / "config.json").read_text())
    with open(run / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get(next(k for k in r if k.startswith("val_")))]
    return summary, config, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs=2, type=Path)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    loaded = [load(r) for r in args.runs]
    family = loaded[0][1]["family"]
    if loaded[1][1]["family"] != family:
        raise SystemExit(f"{args.runs[0]} is a {family} run, {args.runs[1]} a {loaded[1][1]['family']} run")
    figs = FIGURES[family]
    lines = [f"# {family}: {args.runs[0].name} against {args.runs[1].name}", ""]
    lines.append("| run | arithmetic | steps | wall s | best step | " + " | ".join(f"test {k}" for k, _, _ in figs)
                 + " |")
    lines.append("|---" * (5 + len(figs)) + "|")
    for run, (s, _, _) in zip(args.runs, loaded):
        a = s.get("arithmetic", {})
        how = a.get("precision", "fp32") + (" compiled" if a.get("compiled") else "") + \
            (" channels-last" if a.get("channels_last") else "") + \
            (" fast-conv-backward" if a.get("fast_conv_backward") else "") + \
            (" fused-adam" if a.get("fused_optimizer") else "")
        t = s.get("test", {})
        lines.append(f"| {run.name} | {how} | {s['step']} | {s['elapsed_s']:.0f} | {s.get('test_step')} | "
                     + " | ".join(f"{t.get(k, float('nan')) * m:.3f}" for k, m, _ in figs) + " |")
    ta, tb = loaded[0][0].get("test", {}), loaded[1][0].get("test", {})
    lines += ["", "Held-out test difference (first minus second, best/ of each): "
              + ", ".join(f"{k} {(ta[k] - tb[k]) * m:+.3f} {u}".rstrip() for k, m, u in figs if k in ta and k in tb)]
    va = {int(r["step"]): r for r in loaded[0][2]}
    vb = {int(r["step"]): r for r in loaded[1][2]}
    common = sorted(set(va) & set(vb))
    key = f"val_{figs[0][0]}" if family == "dynamics" else "val_bal_acc"
    lines += ["", f"Validation at the steps both evaluated ({key}; elapsed s):", "",
              "| step | " + " | ".join(f"{r.name}" for r in args.runs) + " | difference |", "|---|---|---|---|"]
    for k in common:
        x, y = float(va[k][key]), float(vb[k][key])
        lines.append(f"| {k} | {x:.4f} ({float(va[k]['elapsed_s']):.0f}) | {y:.4f} ({float(vb[k]['elapsed_s']):.0f}) "
                     f"| {x - y:+.4f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
