"""Pair C's recipe on the "unlimited" mug-slide scene, paired trial by trial: LOReL against Random and Pixel in
that scene, the two-reward ensemble against the single rewards, and, per task, each method against its own
rate in the default "limited" scene (the same start-state draws, task by task, seed by seed, trial by trial,
but other physics, so those pairs share the draw, not the state).

Run from the repository root; it prints compare.txt:

    .venv/bin/python results/small/variants/unlimited/compare.py
"""

import sys

sys.path[:0] = [".", "results/small/variants"]
from lorel.envs import TASKS  # noqa: E402
from pairing import pct, rows  # noqa: E402
from pairing import diff as fmt  # noqa: E402

HERE = "results/small/variants/unlimited/"
LIMITED = {"random": "results/small/eval/trials.jsonl", "pixel": "results/small/eval/trials.jsonl",
           "lorel": "results/small/variants/pair_c/trials_dyn4200.jsonl",
           "lorel_ensemble": "results/small/variants/pair_c/trials_ensemble_dyn4200.jsonl"}


unl = {m: rows(HERE + "trials.jsonl", m) for m in ("random", "pixel", "lorel")}
unl["lorel_ensemble"] = rows(HERE + "trials_ensemble.jsonl", "lorel_ensemble")
lim = {m: rows(p, m) for m, p in LIMITED.items()}
keys = sorted(unl["lorel"])
assert all(sorted(v) == keys for v in unl.values()) and all(set(keys) <= set(v) for v in lim.values())

print("== in the unlimited scene (600 paired trials a row)")
for m in ("lorel", "lorel_ensemble", "pixel", "random"):
    print(f"{m:15s} {pct(unl[m], keys):5.1f} %  " + " / ".join(
        f"{pct(unl[m], [k for k in keys if k[0] == t]):.0f}" for t in TASKS))
for a, b in (("lorel", "random"), ("lorel", "pixel"), ("lorel_ensemble", "random"), ("lorel_ensemble", "pixel"),
             ("lorel_ensemble", "lorel"), ("pixel", "random")):
    print(f"  {a} - {b}: {fmt(unl[a], unl[b], keys)}")
print("  per task, lorel - random:")
for t in TASKS:
    ks = [k for k in keys if k[0] == t]
    print(f"    {t:22s} {fmt(unl['lorel'], unl['random'], ks)}")

print()
print("== unlimited - limited, per method (the same start-state draws in the two scenes)")
for m in ("lorel", "lorel_ensemble", "pixel", "random"):
    print(f"{m}: unlimited {pct(unl[m], keys):.1f} %, limited {pct(lim[m], keys):.1f} %, "
          f"difference {fmt(unl[m], lim[m], keys)}")
    for t in TASKS:
        ks = [k for k in keys if k[0] == t]
        print(f"    {t:22s} {pct(unl[m], ks):3.0f} against {pct(lim[m], ks):3.0f} %: {fmt(unl[m], lim[m], ks)}")
# LOReL's gain over Random in each scene, and the difference of the two gains (each trial draw contributes
# LOReL - Random in the unlimited scene minus the same in the limited one)
gain_u = [unl["lorel"][k] - unl["random"][k] for k in keys]
gain_l = [lim["lorel"][k] - lim["random"][k] for k in keys]
d = [u - l for u, l in zip(gain_u, gain_l)]
n = len(d)
mean = 100 * sum(d) / n
sd = (sum((100 * x - mean) ** 2 for x in d) / (n - 1)) ** 0.5
print(f"LOReL - Random: unlimited {100 * sum(gain_u) / n:+.1f}, limited {100 * sum(gain_l) / n:+.1f}; "
      f"difference of the gains {mean:+.1f} [{mean - 1.96 * sd / n ** 0.5:+.1f}, {mean + 1.96 * sd / n ** 0.5:+.1f}] "
      f"(normal interval over the {n} draws)")

print()
print("== the same rewards planning in the true simulator (lorel_sim, 15 trials a task and seed: 180)")
sim_u = rows(HERE + "trials.jsonl", "lorel_sim")
sim_l = rows("results/small/variants/pair_c/trials_lorel_sim.jsonl", "lorel_sim")
ks = sorted(sim_u)
assert set(ks) == set(sim_l)
for name, x in (("unlimited lorel_sim", sim_u), ("unlimited lorel", unl["lorel"]), ("unlimited random", unl["random"]),
                ("limited lorel_sim (pair C)", sim_l), ("limited lorel (pair C)", lim["lorel"])):
    print(f"{name:27s} {pct(x, ks):5.1f} %  " + " / ".join(
        f"{pct(x, [k for k in ks if k[0] == t]):.0f}" for t in TASKS))
print("  unlimited: lorel_sim - lorel:", fmt(sim_u, unl["lorel"], ks))
print("  unlimited: lorel_sim - random:", fmt(sim_u, unl["random"], ks))
print("  limited:   lorel_sim - lorel:", fmt(sim_l, lim["lorel"], ks))
print("  lorel_sim, unlimited - limited:", fmt(sim_u, sim_l, ks))
