"""The default "limited" scene: pair C's reward recipe trained on 6,000 episodes against pair C (the first 2,000).

The same command and steps (3,800) for both pairs of rewards (training seeds 0 and 1), the same dynamics model
(pair C's 4,200-step one, seed 0, trained on the 2,000) and the same start states, so every trial is paired with
pair C's committed rows (trials_dyn4200.jsonl, trials_ensemble_dyn4200.jsonl) and with the rerun's Pixel
(results/small/eval, as in compare_ensemble.py). Run from the repository root; it prints compare_r6k.txt:

    .venv/bin/python results/small/variants/pair_c/compare_r6k.py
"""

import sys
from pathlib import Path

sys.path.insert(0, ".")
from lorel.envs import TASKS  # noqa: E402
from lorel.eval.report import paired_difference  # noqa: E402
from lorel.eval.runner import load_done  # noqa: E402

HERE = Path("results/small/variants/pair_c")
RERUN = Path("results/small/eval/trials.jsonl")


def rows(path, method):
    """(task, seed, trial) -> success of one method's main-table trials in one trials file."""
    return {(r["task"], r["seed"], r["trial"]): bool(r["success"]) for r in load_done(path).values()
            if r["method"] == method and r.get("experiment", "main") == "main"}


def diff(x, y, keys):
    d = paired_difference([x[k] for k in keys], [y[k] for k in keys])
    return f"{d['diff']:+.1f} [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}], p = {d['p']:.2g} (n = {d['n']})"


def pct(x, keys):
    return 100 * sum(x[k] for k in keys) / len(keys)


def per_task(x, keys):
    return " / ".join(f"{pct(x, [k for k in keys if k[0] == t]):.0f}" for t in TASKS)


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
for t in TASKS:
    ks = [k for k in keys if k[0] == t]
    print(f"    {t:22s} {pct(new['lorel'], ks):3.0f} against {pct(old['lorel'], ks):3.0f} %: "
          f"{diff(new['lorel'], old['lorel'], ks)}")
