"""The "unlimited" scene: the goal-image cost planned on the true simulator (pixel_sim) beside lorel_sim.

The ranking diagnostic (compare_ranking.txt) found that on true frames every reward ranks a start's candidates
far better than Pixel's goal-image cost (AUC +0.17 to +0.25), and that on the dynamics model's predicted frames
the gap shrinks. This asks the same in planning: pixel_sim is Pixel's cost with the true simulator as its model,
lorel_sim the reward's (trials.jsonl, the two 2,000-episode rewards, one a seed), on the same 180 start states
(15 a task and evaluation seed, 2 seeds: --sim-trials-factor 0.3 of 50). Pixel with each of the four learned
dynamics models and Random ran on the same starts, and the oracle (true task progress on the true simulator,
trials_oracle.jsonl: the planner's ceiling at this budget). It also measures, on each of those starts, how far the start
frame already is from the goal image (the goal image keeps the hand at its start, as in the original code), against
the distance of the frame pixel_sim's best plan ends on (its plan score).
Run from the repository root; it prints compare_pixel_sim.txt:

    MUJOCO_GL=egl .venv/bin/python results/small/variants/unlimited/compare_pixel_sim.py
"""

import json
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [".", "results/small/variants"]
from pairing import diff, pct, per_task, rows, task_lines  # noqa: E402

from lorel.envs import TASKS, LorelTabletopEnv  # noqa: E402
from lorel.eval.runner import trial_rng  # noqa: E402

HERE = Path("results/small/variants/unlimited")

px_sim = rows(HERE / "trials_pixel_sim.jsonl", "pixel_sim")
keys = sorted(px_sim)
lorel_sim = rows(HERE / "trials.jsonl", "lorel_sim")
random = rows(HERE / "trials.jsonl", "random")
oracle = rows(HERE / "trials_oracle.jsonl", "oracle")
lorel = rows(HERE / "trials.jsonl", "lorel")
pixel = {"2,000-episode dynamics": rows(HERE / "trials.jsonl", "pixel"),
         "6,000-episode dynamics, seed 0": rows(HERE / "trials_dyn6k.jsonl", "pixel"),
         "6,000-episode dynamics, seed 1": rows(HERE / "trials_dyn6k_s1.jsonl", "pixel"),
         "6,000-episode dynamics, seed 2": rows(HERE / "trials_r6k_dyn6k_s2.jsonl", "pixel")}
assert sorted(lorel_sim) == keys == sorted(oracle) and len(keys) == 180
assert rows(HERE / "trials_pixel_sim.jsonl", "random") == random  # the same Random rows, so the same starts

print("== 180 paired trials a row (15 a task and evaluation seed, 2 seeds); per task in TASKS order")
for name, x in [("oracle", oracle), ("pixel_sim", px_sim), ("lorel_sim", lorel_sim), ("lorel (2,000-episode dynamics)", lorel),
                ("random", random)] + [(f"pixel ({d})", v) for d, v in pixel.items()]:
    print(f"{name:42s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
print()
print(f"  lorel_sim - pixel_sim: {diff(lorel_sim, px_sim, keys)}")
print(f"  pixel_sim - random: {diff(px_sim, random, keys)}")
print(f"  lorel_sim - random: {diff(lorel_sim, random, keys)}")
print("  the true simulator's gain, each cost (sim - learned, the 2,000-episode dynamics model):")
print(f"    lorel: {diff(lorel_sim, lorel, keys)}")
print(f"    pixel: {diff(px_sim, pixel['2,000-episode dynamics'], keys)}")
for d, v in list(pixel.items())[1:]:
    print(f"  pixel_sim - pixel ({d}): {diff(px_sim, v, keys)}")
print("  per task, lorel_sim - pixel_sim:")
task_lines(lorel_sim, px_sim, keys, rates=True)
print()

# How far the start frame is from the goal image, against the end of pixel_sim's best plan.
score = {}
with open(HERE / "trials_pixel_sim.jsonl") as f:
    for line in f:
        r = json.loads(line)
        if r["method"] == "pixel_sim":
            score[(r["task"], r["seed"], r["trial"])] = -r["plan_score"]
env = LorelTabletopEnv(mug_slides="unlimited")
start, end = {}, {}
for task, seed, trial in keys:
    t = TASKS[task]
    env.reset(options={"layout": t.start(trial_rng(task, seed, trial))})
    goal = env.render_goal(t).astype(np.float32) / 255
    start[(task, seed, trial)] = float(((env.render_images().astype(np.float32) / 255 - goal) ** 2).mean())
env.close()
print("== pixel distance to the goal image (mean squared, images in [0, 1]): the start frame against the frame")
print("   pixel_sim's best plan ends on (-plan_score; open loop on the true simulator, the frame the trial ends on")
print("   when it runs all 20 steps)")
for task in list(TASKS) + ["all"]:
    ks = [k for k in keys if task in ("all", k[0])]
    s, e = np.array([start[k] for k in ks]), np.array([score[k] for k in ks])
    print(f"  {task:20s} start {s.mean():.4f}  plan's end {e.mean():.4f}  start nearer in {100 * (s < e).mean():5.1f} %"
          f" of {len(ks)}")
