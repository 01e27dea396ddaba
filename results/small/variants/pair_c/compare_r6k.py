"""The default "limited" scene: pair C's reward recipe trained on 6,000 episodes against pair C (the first 2,000).

The same command and steps (3,800) for both pairs of rewards (training seeds 0 and 1), the same dynamics model
(pair C's 4,200-step one, seed 0, trained on the 2,000) and the same start states, so every trial is paired with
pair C's committed rows (trials_dyn4200.jsonl, trials_ensemble_dyn4200.jsonl) and with the rerun's Pixel
(results/small/eval, as in compare_ensemble.py). Run from the repository root; it prints compare_r6k.txt:

    .venv/bin/python results/small/variants/pair_c/compare_r6k.py
"""

import sys
from pathlib import Path

sys.path[:0] = [".", "results/small/variants"]
from pairing import diff, pct, per_task, rows, task_lines  # noqa: E402

HERE = Path("results/small/variants/pair_c")
RERUN = Path("results/small/eval/trials.jsonl")

new = {m: rows(HERE / "trials_r6k_dyn4200.jsonl", m) for m in ("lorel", "random")}
old = {"lorel": rows(HERE / "trials_dyn4200.jsonl", "lorel"), "random": rows(RERUN, "random")}  # pair C's file: lorel
pixel = rows(RERUN, "pixel")
keys = sorted(new["lorel"])
assert all(sorted(v) == keys for v in list(new.values()) + list(old.values()) + [pixel])
assert new["random"] == old["random"]  # the same start states and random actions as the rerun's Random

print("== pair C's recipe, rewards of 6,000 episodes, pair C's dynamics model (600 paired trials a row; per task in")
print("   TASKS order)")
print(f"lorel (6,000)  {pct(new['lorel'], keys):5.1f} %  {per_task(new['lorel'], keys)}")
print(f"lorel (2,000)  {pct(old['lorel'], keys):5.1f} %  {per_task(old['lorel'], keys)}")
print(f"pixel (rerun)  {pct(pixel, keys):5.1f} %  {per_task(pixel, keys)}")
print(f"random         {pct(new['random'], keys):5.1f} %  {per_task(new['random'], keys)}")
print(f"  lorel (6,000) - lorel (2,000): {diff(new['lorel'], old['lorel'], keys)}")
print(f"  lorel (6,000) - random: {diff(new['lorel'], new['random'], keys)}")
print(f"  lorel (6,000) - pixel: {diff(new['lorel'], pixel, keys)}")
print("  per task, lorel (6,000) against lorel (2,000):")
task_lines(new["lorel"], old["lorel"], keys, rates=True)
