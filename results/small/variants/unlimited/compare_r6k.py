"""The "unlimited" scene: rewards trained on the 6,000 episodes against the ones trained on the first 2,000.

The same command and steps (3,800) for both pairs of rewards (training seeds 0 and 1), the same dynamics model
(the 6,000-episode one, seed 0) and the same start states, so every trial is paired with the committed run of
trials_dyn6k.jsonl / trials_ensemble_dyn6k.jsonl. Run from the repository root; it prints compare_r6k.txt:

    .venv/bin/python results/small/variants/unlimited/compare_r6k.py
"""

import sys
from pathlib import Path

sys.path[:0] = [".", "results/small/variants"]
from pairing import diff, pct, per_task, pool_runs, rows, start_bootstrap, task_lines  # noqa: E402

HERE = Path("results/small/variants/unlimited")

old = {m: rows(HERE / "trials_dyn6k.jsonl", m) for m in ("random", "pixel", "lorel")}
old["lorel_ensemble"] = rows(HERE / "trials_ensemble_dyn6k.jsonl", "lorel_ensemble")
new = {m: rows(HERE / "trials_r6k.jsonl", m) for m in ("random", "pixel", "lorel")}
new["lorel_ensemble"] = rows(HERE / "trials_ensemble_r6k.jsonl", "lorel_ensemble")
keys = sorted(new["lorel"])
assert all(sorted(v) == keys for v in list(new.values()) + list(old.values()))
assert new["random"] == old["random"] and new["pixel"] == old["pixel"]  # neither uses a reward

print("== rewards of the 6,000 episodes, planning with the 6,000-episode dynamics model (600 paired trials a row;")
print("   per task in TASKS order)")
for m in ("lorel", "lorel_ensemble", "pixel", "random"):
    print(f"{m:15s} {pct(new[m], keys):5.1f} %  {per_task(new[m], keys)}   (rewards of 2,000 episodes: "
          f"{pct(old[m], keys):.1f} %  {per_task(old[m], keys)})")
for a, b in (("lorel", "random"), ("lorel", "pixel"), ("lorel_ensemble", "random"), ("lorel_ensemble", "pixel"),
             ("lorel_ensemble", "lorel")):
    print(f"  {a} - {b}: {diff(new[a], new[b], keys)}")
for a, b in (("lorel", "random"), ("lorel", "pixel")):
    print(f"  per task, {a} - {b}:")
    task_lines(new[a], new[b], keys)
print()
print("== rewards of 6,000 episodes - rewards of 2,000, per method (same dynamics model, same start states)")
for m in ("lorel", "lorel_ensemble"):
    print(f"{m}: {diff(new[m], old[m], keys)}")
    task_lines(new[m], old[m], keys, rates=True)

print()
print("== the same rewards of 6,000 episodes with the second dynamics model of 6,000 (training seed 1)")
d1 = {m: rows(HERE / "trials_r6k_dyn6k_s1.jsonl", m) for m in ("random", "pixel", "lorel")}
d1_old = rows(HERE / "trials_dyn6k_s1.jsonl", "lorel")  # the rewards of 2,000 episodes with that model
assert all(sorted(v) == keys for v in list(d1.values()) + [d1_old]) and d1["random"] == new["random"]
for m in ("lorel", "pixel"):
    both = pool_runs(new[m], d1[m])
    print(f"{m:6s} {pct(d1[m], keys):5.1f} %  {per_task(d1[m], keys)}; with dynamics seed 0 {pct(new[m], keys):.1f} %; "
          f"mean of the two {pct(both, list(both)):.1f} %")
for a, b in (("lorel", "random"), ("lorel", "pixel")):
    print(f"  {a} - {b}: {diff(d1[a], d1[b], keys)}")
print(f"  lorel, rewards of 6,000 - rewards of 2,000 (this dynamics model): {diff(d1['lorel'], d1_old, keys)}")
both = {m: pool_runs(new[m], d1[m]) for m in ("lorel", "pixel")}
print("  both dynamics models pooled (1,200 pairs; each start state twice, so the interval is a little narrow):")
print(f"    lorel - pixel: {diff(both['lorel'], both['pixel'], list(both['lorel']))}")
ens1 = rows(HERE / "trials_ensemble_r6k_dyn6k_s1.jsonl", "lorel_ensemble")
assert sorted(ens1) == keys
print(f"lorel_ensemble {pct(ens1, keys):5.1f} %  {per_task(ens1, keys)}; with dynamics seed 0 "
      f"{pct(new['lorel_ensemble'], keys):.1f} %")
for b, y in (("random", d1["random"]), ("pixel", d1["pixel"]), ("lorel", d1["lorel"])):
    print(f"  lorel_ensemble - {b}: {diff(ens1, y, keys)}")

print()
print("== the same rewards with a third dynamics model of 6,000 episodes (training seed 2, the same command)")
d2 = {m: rows(HERE / "trials_r6k_dyn6k_s2.jsonl", m) for m in ("random", "pixel", "lorel")}
ens2 = rows(HERE / "trials_ensemble_r6k_dyn6k_s2.jsonl", "lorel_ensemble")
assert all(sorted(v) == keys for v in list(d2.values()) + [ens2]) and d2["random"] == new["random"]
for m, x in (("lorel", d2["lorel"]), ("pixel", d2["pixel"]), ("lorel_ensemble", ens2)):
    print(f"{m:15s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
for a, x in (("lorel", d2["lorel"]), ("lorel_ensemble", ens2)):
    for b in ("random", "pixel"):
        print(f"  {a} - {b}: {diff(x, d2[b], keys)}")
print("  the three dynamics models pooled (1,800 pairs; each start state three times, so the interval is a little "
      "narrow):")
three = {m: pool_runs(new[m], d1[m], d2[m]) for m in ("lorel", "pixel")}
three["lorel_ensemble"] = pool_runs(new["lorel_ensemble"], ens1, ens2)
for m in ("lorel", "lorel_ensemble", "pixel"):
    print(f"    {m:15s} {pct(three[m], list(three[m])):5.1f} %")
for a in ("lorel", "lorel_ensemble"):
    print(f"    {a} - pixel: {diff(three[a], three['pixel'], list(three[a]))}")
runs = {"lorel": [new["lorel"], d1["lorel"], d2["lorel"]], "pixel": [new["pixel"], d1["pixel"], d2["pixel"]],
        "lorel_ensemble": [new["lorel_ensemble"], ens1, ens2]}
print("  the same, resampling start states:")
for a in ("lorel", "lorel_ensemble"):
    print(f"    {a} - pixel: {start_bootstrap(runs[a], runs['pixel'], keys)}")
