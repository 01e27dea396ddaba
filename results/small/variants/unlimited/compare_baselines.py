"""The "unlimited" scene: LOReL against the two language-conditioned policy baselines, LCBC and LCRL.

LCBC and LCRL were trained on the same 6,000-episode snapshot as the rewards of trials_r6k*.jsonl, with the
small scale's baseline command of scripts/reproduce.sh (2,400 steps, lr 1e-4), and evaluated on the same start
states, so every trial pairs with Random, LOReL and its ensemble there (the three 6,000-episode dynamics
models).
Run from the repository root; it prints compare_baselines.txt:

    .venv/bin/python results/small/variants/unlimited/compare_baselines.py
"""

import sys
from pathlib import Path

sys.path[:0] = [".", "results/small/variants", "results/small/variants/unlimited"]
from draws import r6k_lorel  # noqa: E402
from pairing import diff, pct, per_task, rows, task_lines  # noqa: E402

HERE = Path("results/small/variants/unlimited")

bl = {m: rows(HERE / "trials_baselines.jsonl", m) for m in ("random", "lcbc", "lcrl")}
lorel = r6k_lorel()
ens = {"dynamics seed 0": rows(HERE / "trials_ensemble_r6k.jsonl", "lorel_ensemble"),
       "dynamics seed 1": rows(HERE / "trials_ensemble_r6k_dyn6k_s1.jsonl", "lorel_ensemble"),
       "dynamics seed 2": rows(HERE / "trials_ensemble_r6k_dyn6k_s2.jsonl", "lorel_ensemble")}
keys = sorted(bl["random"])
assert all(sorted(v) == keys for v in list(bl.values()) + list(lorel.values()) + list(ens.values()))
assert bl["random"] == rows(HERE / "trials_r6k.jsonl", "random")  # the same Random rows, so the same starts

print("== 600 paired trials a row (50 a task and evaluation seed, 2 seeds); per task in TASKS order")
for m in ("random", "lcbc", "lcrl"):
    print(f"{m:32s} {pct(bl[m], keys):5.1f} %  {per_task(bl[m], keys)}")
for name, x in [(f"lorel, {d}", v) for d, v in lorel.items()] + [(f"lorel_ensemble, {d}", v) for d, v in ens.items()]:
    print(f"{name:32s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
print()
for b in ("lcbc", "lcrl"):
    print(f"  {b} - random: {diff(bl[b], bl['random'], keys)}")
for name, x in [(f"lorel ({d})", v) for d, v in lorel.items()] + [(f"lorel_ensemble ({d})", v) for d, v in ens.items()]:
    for b in ("lcbc", "lcrl"):
        print(f"  {name} - {b}: {diff(x, bl[b], keys)}")
for b in ("lcbc", "lcrl"):
    print(f"  per task, lorel (dynamics seed 0) - {b}:")
    task_lines(lorel["dynamics seed 0"], bl[b], keys, rates=True)
