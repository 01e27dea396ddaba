"""Scene fidelity check: the uniform random policy from each task's start states.

Prints our success rate per task, the paper's Random row, and the difference
with its 95 % interval (docs/scene.md, "Fidelity"). Large gaps mean the scene,
the action scaling or the start states differ from the paper's. Rendering is
off: success depends on the state alone.

    python scripts/fidelity.py --trials 1000 --workers 2 --json fid.json --plot fid.png
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from lorel.envs import DEFAULT_MUG_SLIDES, MUG_SLIDES
from lorel.envs.fidelity import PAPER_RANDOM, PAPER_TRIALS, random_policy_rates


def table(rates, trials: int, mug_slides: str) -> str:
    lines = [f"uniform random policy, {trials} trials a task, mug slides {mug_slides!r}",
             f"{'task':24s} {'ours %':>7s} {'paper %':>8s} {'diff':>6s}   95 % CI",
             ]
    for name, r in rates.items():
        d, lo, hi = r.diff_ci(PAPER_RANDOM[name])
        lines.append(f"{name:24s} {100 * r.rate:7.1f} {PAPER_RANDOM[name]:8d} {d:+6.1f}   [{lo:+.1f}, {hi:+.1f}]")
    ours = 100 * np.mean([r.rate for r in rates.values()])
    paper = np.mean([PAPER_RANDOM[n] for n in rates])
    # The average's interval: independent tasks, each with both sampling errors.
    var = sum(r.rate * (1 - r.rate) / r.trials + (PAPER_RANDOM[n] / 100) * (1 - PAPER_RANDOM[n] / 100) / PAPER_TRIALS
              for n, r in rates.items()) / len(rates) ** 2
    half = 196 * np.sqrt(var)
    lines.append(f"{'average':24s} {ours:7.1f} {paper:8.1f} {ours - paper:+6.1f}   "
                 f"[{ours - paper - half:+.1f}, {ours - paper + half:+.1f}]")
    return "\n".join(lines)


def plot(rates, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rates)
    x = np.arange(len(names))
    ours = [100 * rates[n].rate for n in names]
    err = [196 * np.sqrt(rates[n].rate * (1 - rates[n].rate) / rates[n].trials) for n in names]
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.bar(x - 0.2, ours, 0.4, yerr=err, label="ours (95 % CI)")
    ax.bar(x + 0.2, [PAPER_RANDOM[n] for n in names], 0.4, label="paper")
    ax.set_xticks(x, [n.replace("_", "\n") for n in names], fontsize=7)
    ax.set_ylabel("random-policy success %")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = Path(path).with_name(f".{Path(path).name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=1000, help="trials a task (default 1000)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mug-slides", choices=MUG_SLIDES, default=DEFAULT_MUG_SLIDES)
    ap.add_argument("--tasks", nargs="+", help="a subset of the six tasks")
    ap.add_argument("--json", help="also write the rates here")
    ap.add_argument("--plot", help="also draw ours against the paper's as a PNG here")
    ap.add_argument("--faucet-study", action="store_true",
                    help="instead: the faucet tasks' drag before s0 and success from the set value (one process)")
    args = ap.parse_args(argv)
    if args.trials < 1:
        ap.error("--trials must be at least 1")
    if args.faucet_study:
        from lorel.envs import LorelTabletopEnv
        from lorel.envs.fidelity import faucet_drag_study

        study = faucet_drag_study(LorelTabletopEnv(render=False, mug_slides=args.mug_slides), args.trials, args.seed)
        print(json.dumps({"trials": args.trials, "seed": args.seed, "mug_slides": args.mug_slides, **study}, indent=2))
        return 0
    t0 = time.time()
    try:
        rates = random_policy_rates(args.trials, args.seed, args.workers, args.mug_slides, args.tasks)
    except ValueError as exc:
        print(f"fidelity: error: {exc}", file=sys.stderr)
        return 2
    text = table(rates, args.trials, args.mug_slides)
    print(f"\n{text}\n({time.time() - t0:.0f} s, {args.workers} workers, seed {args.seed})")
    if args.json:
        out = {"trials": args.trials, "seed": args.seed, "mug_slides": args.mug_slides,
               "successes": {n: r.successes for n, r in rates.items()},
               "rates": {n: r.rate for n, r in rates.items()}, "paper_random_percent": PAPER_RANDOM}
        tmp = Path(args.json).with_name(f".{Path(args.json).name}.tmp")
        tmp.write_text(json.dumps(out, indent=2))
        os.replace(tmp, args.json)
    if args.plot:
        plot(rates, args.plot, f"random policy, {args.trials} trials a task, mug slides {args.mug_slides}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
