"""The "unlimited" scene: the 6,000-episode rewards planned on the true simulator, beside the goal image's cost.

compare_pixel_sim.txt found that on true frames the two 2,000-episode rewards plan no better than Pixel's
goal-image cost (lorel_sim 49.4 against pixel_sim 48.9 %, 180 trials). The rewards of 6,000 episodes planned 9-13
points above those with the learned dynamics models, but had not been run on the true simulator, and their
checkpoints were lost. This reruns their recipe (the same snapshot, rebuilt bit for bit by the same collection
command, and the same training command, seeds 0 and 1) and plans them with the true simulator as the model
(lorel_sim), the planner in fp32 like every other row here, on all 600 start states of the main table (50 a task
and evaluation seed, 2 seeds; --sim-trials-factor 1.0), with pixel_sim extended from its 180 to the same 600.
The retrained rewards are new draws of the recipe, not the rewards of the committed learned-dynamics rows: this
machine has AVX-512 BF16, so `--precision auto` trained them in bf16 where the lost ones were fp32.
trials_r6k_sim.jsonl holds Random's 600 rows (reused), lorel_sim's and pixel_sim's 600 (pixel_sim's first 180 are
trials_pixel_sim.jsonl's, reused). Run from the repository root; it prints compare_r6k_sim.txt:

    python results/small/variants/unlimited/compare_r6k_sim.py
"""

import sys
from pathlib import Path

sys.path[:0] = [".", "results/small/variants", "results/small/variants/unlimited"]
from draws import r6k_lorel  # noqa: E402
from pairing import diff, pct, per_task, rows, start_bootstrap, task_lines  # noqa: E402

HERE = Path("results/small/variants/unlimited")
TRIALS = HERE / "trials_r6k_sim.jsonl"

r6k_sim = rows(TRIALS, "lorel_sim")
px_sim = rows(TRIALS, "pixel_sim")
random = rows(TRIALS, "random")
keys = sorted(r6k_sim)
# the lost fp32 6,000-episode rewards with each 6,000-episode dynamics model (the same recipe, other draws)
learned = r6k_lorel()
pixel = {"dynamics seed 0": rows(HERE / "trials_r6k.jsonl", "pixel"),
         "dynamics seed 1": rows(HERE / "trials_dyn6k_s1.jsonl", "pixel"),
         "dynamics seed 2": rows(HERE / "trials_r6k_dyn6k_s2.jsonl", "pixel")}
assert len(keys) == 600 and sorted(px_sim) == sorted(random) == keys
assert all(sorted(v) == keys for v in list(learned.values()) + list(pixel.values()))
assert random == rows(HERE / "trials.jsonl", "random")  # the same Random rows, so the same starts
# pixel_sim's first 180 trials are the committed ones, reused rather than rerun
old_px = rows(HERE / "trials_pixel_sim.jsonl", "pixel_sim")
assert all(px_sim[k] == v for k, v in old_px.items()) and len(old_px) == 180

print("== 600 paired trials a row (50 a task and evaluation seed, 2 seeds); per task in TASKS order")
table = [("lorel_sim, 6,000-episode rewards (retrained, bf16)", r6k_sim), ("pixel_sim", px_sim), ("random", random)]
table += [(f"lorel, lost 6,000-episode rewards, {d}", v) for d, v in learned.items()]
table += [(f"pixel, {d}", v) for d, v in pixel.items()]
for name, x in table:
    print(f"{name:52s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
print()
print(f"  lorel_sim - pixel_sim: {diff(r6k_sim, px_sim, keys)}")
print(f"  lorel_sim - random: {diff(r6k_sim, random, keys)}")
print(f"  pixel_sim - random: {diff(px_sim, random, keys)}")
print("  per task, lorel_sim - pixel_sim:")
task_lines(r6k_sim, px_sim, keys, rates=True)
for s in (0, 1):
    ks = [k for k in keys if k[1] == s]
    print(f"  evaluation seed {s} (lorel_sim plans with reward seed {s}): lorel_sim {pct(r6k_sim, ks):.1f} % "
          f"({per_task(r6k_sim, ks)}), pixel_sim {pct(px_sim, ks):.1f} %; lorel_sim - pixel_sim {diff(r6k_sim, px_sim, ks)}")
print("  the true simulator against the learned dynamics models, each cost (the rewards: other draws of one recipe):")
for d in learned:
    print(f"    {d}: lorel_sim - lorel {diff(r6k_sim, learned[d], keys)}; pixel_sim - pixel {diff(px_sim, pixel[d], keys)}")
print(f"    on the three draws' mean: lorel_sim - lorel {start_bootstrap([r6k_sim] * 3, list(learned.values()), keys)}")
print(f"                              pixel_sim - pixel {start_bootstrap([px_sim] * 3, list(pixel.values()), keys)}")
print()

# The first 180 start states (15 a task and evaluation seed), where the oracle and the 2,000-episode rewards ran.
k180 = sorted(old_px)
r2k_sim = rows(HERE / "trials.jsonl", "lorel_sim")
oracle = rows(HERE / "trials_oracle.jsonl", "oracle")
assert sorted(r2k_sim) == sorted(oracle) == k180
print("== the first 180 of those start states (15 a task and evaluation seed), with the oracle and the")
print("   2,000-episode rewards' lorel_sim (compare_pixel_sim.txt)")
for name, x in [("oracle", oracle), ("lorel_sim, 6,000-episode rewards", r6k_sim),
                ("lorel_sim, 2,000-episode rewards", r2k_sim), ("pixel_sim", px_sim), ("random", random)]:
    print(f"{name:52s} {pct(x, k180):5.1f} %  {per_task(x, k180)}")
print(f"  lorel_sim (6,000) - lorel_sim (2,000): {diff(r6k_sim, r2k_sim, k180)}")
print(f"  lorel_sim (6,000) - pixel_sim: {diff(r6k_sim, px_sim, k180)}")
print(f"  lorel_sim (6,000) - oracle: {diff(r6k_sim, oracle, k180)}")
