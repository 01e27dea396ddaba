"""Rephrasing suite scored by AUC on fresh random episodes, per category with its spread.

One or more reward checkpoints are scored on the same N fresh random-policy episodes
(seeds from 800,000,000 on, disjoint from collection's 0..49,999), cached under the
output folder so a rerun reuses them (docs/rephrasing_auc.md):

    python scripts/rephrasing_auc.py --checkpoint RUN_A --checkpoint RUN_B --label seed0 --label seed1 \\
        --out results/rephrasings/main --episodes 600

Labels GROUP/NAME group checkpoints (training seeds of one method): each group is reported as
its mean, and each later group minus the first with a paired CI (e.g. minilm/s0 minilm/s1 mpnet/s0 mpnet/s1).

Writes rephrasing_auc.md (tables), rephrasing_auc.json, rephrasing_auc.png and phrase_auc.csv.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

from lorel.eval.rephrasing_auc import DEFAULT_SEED, RephrasingAUCError, run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", required=True,
                    help="reward run folder or checkpoint folder (repeat for several)")
    ap.add_argument("--label", action="append", help="name of each checkpoint in the tables (repeat, same order); GROUP/NAME groups seeds")
    ap.add_argument("--out", required=True, help="output folder (episodes are cached in OUT/episodes)")
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="first episode seed")
    ap.add_argument("--episodes-dir", help="share a cache of fresh episodes between output folders")
    ap.add_argument("--steps", type=int, help="episode length (default: the checkpoint's snapshot's)")
    ap.add_argument("--bootstrap", type=int, default=1000, help="paired bootstrap resamples over episodes")
    ap.add_argument("--boot-seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(max(1, args.threads))
    try:
        res = run(args.checkpoint, args.out, labels=args.label, episodes=args.episodes, seed=args.seed,
                  steps=args.steps, bootstrap=args.bootstrap, boot_seed=args.boot_seed,
                  episodes_dir=args.episodes_dir, device=args.device, progress=not args.no_progress)
    except RephrasingAUCError as exc:
        print(f"rephrasing_auc: error: {exc}", file=sys.stderr)
        return 2
    from lorel.eval.rephrasing_auc import markdown

    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
