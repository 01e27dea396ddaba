"""The "unlimited" scene, three more runs, paired trial by trial with the committed ones:

1. the same two rewards planning with a dynamics model trained on 6,000 episodes (the 2,000 + 4,000 more) against
   the one trained on the 2,000 (every trial from the same start state, with the same reward);
2. -PM (a text encoder trained from scratch) on the rephrased instructions against LOReL, both with the
   2,000-episode dynamics model, pooled over the four rephrased categories and per category;
3. a second dynamics model on the 6,000 episodes (training seed 1), planned with the same rewards.

Run from the repository root; it prints compare_dyn6k.txt:

    .venv/bin/python results/small/variants/unlimited/compare_dyn6k.py
"""

import sys

sys.path[:0] = [".", "results/small/variants"]
from lorel.eval.harness import CATEGORIES  # noqa: E402
from pairing import pct, per_task, pool_runs, rows, task_lines  # noqa: E402
from pairing import diff as fmt  # noqa: E402

HERE = "results/small/variants/unlimited/"

old = {m: rows(HERE + "trials.jsonl", m) for m in ("random", "pixel", "lorel")}
old["lorel_ensemble"] = rows(HERE + "trials_ensemble.jsonl", "lorel_ensemble")
new = {m: rows(HERE + "trials_dyn6k.jsonl", m) for m in ("random", "pixel", "lorel")}
new["lorel_ensemble"] = rows(HERE + "trials_ensemble_dyn6k.jsonl", "lorel_ensemble")
keys = sorted(new["lorel"])
assert all(sorted(v) == keys for v in list(new.values()) + list(old.values()))
assert new["random"] == old["random"]  # Random plans with no model: the same trials

print("== planning with the dynamics model of 6,000 episodes (600 paired trials a row; per task in TASKS order)")
for m in ("lorel", "lorel_ensemble", "pixel", "random"):
    print(f"{m:15s} {pct(new[m], keys):5.1f} %  {per_task(new[m], keys)}   (2,000-episode model: "
          f"{pct(old[m], keys):.1f} %  {per_task(old[m], keys)})")
for a, b in (("lorel", "random"), ("lorel", "pixel"), ("lorel_ensemble", "random"), ("lorel_ensemble", "pixel"),
             ("lorel_ensemble", "lorel"), ("pixel", "random")):
    print(f"  {a} - {b}: {fmt(new[a], new[b], keys)}")
print("  per task, lorel - random:")
task_lines(new["lorel"], new["random"], keys)
print()
print("== 6,000-episode dynamics model - 2,000-episode one, per method (same rewards, same start states)")
for m in ("lorel", "lorel_ensemble", "pixel"):
    print(f"{m}: {fmt(new[m], old[m], keys)}")
    task_lines(new[m], old[m], keys, rates=True)

print()
print("== the same rewards in the true simulator (lorel_sim, 180 trials) against the 6,000-episode model")
sim = rows(HERE + "trials.jsonl", "lorel_sim")
ks = sorted(sim)
print(f"lorel_sim {pct(sim, ks):.1f} %, lorel (6,000-episode model) {pct(new['lorel'], ks):.1f} %, "
      f"(2,000-episode model) {pct(old['lorel'], ks):.1f} % on those {len(ks)} start states")
print("  lorel_sim - lorel (6,000):", fmt(sim, new["lorel"], ks))

print()
print("== rephrasings: -PM against LOReL (both with the 2,000-episode dynamics model; 72 trials a category)")
gen = {m: rows(HERE + "trials.jsonl", m, "generalisation") for m in ("lorel", "lorel_pm")}
gk = sorted(gen["lorel_pm"])
assert set(gk) == set(gen["lorel"])
for c in CATEGORIES:
    ks = [k for k in gk if k[3] == c]
    print(f"  {c:18s} lorel {pct(gen['lorel'], ks):3.0f} %, -PM {pct(gen['lorel_pm'], ks):3.0f} %; "
          f"lorel - -PM {fmt(gen['lorel'], gen['lorel_pm'], ks)}")
pooled = [k for k in gk if k[3] != "original"]
print(f"  pooled rephrasings: lorel {pct(gen['lorel'], pooled):.1f} %, -PM {pct(gen['lorel_pm'], pooled):.1f} %; "
      f"lorel - -PM {fmt(gen['lorel'], gen['lorel_pm'], pooled)}")

print()
print("== a second dynamics model on the 6,000 episodes (training seed 1), the same rewards and start states")
s1 = {m: rows(HERE + "trials_dyn6k_s1.jsonl", m) for m in ("random", "pixel", "lorel")}
assert all(sorted(v) == keys for v in s1.values()) and s1["random"] == new["random"]
for m in ("lorel", "pixel"):
    both = pool_runs(new[m], s1[m])
    print(f"{m:6s} seed 1 {pct(s1[m], keys):5.1f} %  {per_task(s1[m], keys)}; seed 0 {pct(new[m], keys):.1f} %; "
          f"mean of the two {pct(both, list(both)):.1f} %")
    print(f"  {m} seed 1 - seed 0: {fmt(s1[m], new[m], keys)}")
for a, b in (("lorel", "random"), ("lorel", "pixel")):
    print(f"  seed 1: {a} - {b}: {fmt(s1[a], s1[b], keys)}")
