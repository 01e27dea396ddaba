"""Pair C's reward ensemble against its single rewards, Random and Pixel, paired trial by trial; then two more
rewards of the same recipe (seeds 2, 3) alone, and the ensemble of all four.

Run from the repository root; it prints compare_ensemble.txt:

    .venv/bin/python results/small/variants/pair_c/compare_ensemble.py
"""

import json
import sys

sys.path.insert(0, ".")
from lorel.eval.report import paired_difference  # noqa: E402

HERE = "results/small/variants/pair_c/"
RERUN = "results/small/eval/trials.jsonl"


def rows(path, method):
    out = {}
    for line in open(path):
        r = json.loads(line)
        if r["method"] == method and r.get("experiment", "main") == "main":
            out[(r["task"], r["seed"], r["trial"])] = bool(r["success"])
    return out


def fmt(x, y, keys):
    r = paired_difference([x[k] for k in keys], [y[k] for k in keys])
    return (f"{r['diff']:+.1f} [{r['ci'][0]:+.1f}, {r['ci'][1]:+.1f}], p = {r['p']:.2g} "
            f"(n = {r['n']}; {r['b']} / {r['c']} discordant)")


def pct(x, keys):
    return 100 * sum(x[k] for k in keys) / len(keys)


rnd, pix = rows(RERUN, "random"), rows(RERUN, "pixel")
single = {0: rows(HERE + "trials_dyn4200.jsonl", "lorel"), 1: rows(HERE + "trials_dyn4200_s1.jsonl", "lorel")}
ens = {0: rows(HERE + "trials_ensemble_dyn4200.jsonl", "lorel_ensemble"),
       1: rows(HERE + "trials_ensemble_dyn4200_s1.jsonl", "lorel_ensemble")}
for s in (0, 1):
    keys = sorted(ens[s])
    print(f"dynamics seed {s}: ensemble {pct(ens[s], keys):.1f} %, single {pct(single[s], keys):.1f} %")
    print("  ensemble - single:", fmt(ens[s], single[s], keys))
    print("  ensemble - random:", fmt(ens[s], rnd, keys))
    print("  ensemble - pixel: ", fmt(ens[s], pix, keys))
    for seed in (0, 1):
        ks = [k for k in keys if k[1] == seed]
        print(f"   start-state seed {seed}: ensemble {pct(ens[s], ks):.1f} %, "
              f"single (reward seed {seed}) {pct(single[s], ks):.1f} %, "
              f"ensemble - single {fmt(ens[s], single[s], ks)}")
# pooled over the two dynamics models: 1,200 pairs, each start state once per model
E = [ens[s][k] for s in (0, 1) for k in sorted(ens[s])]
S = [single[s][k] for s in (0, 1) for k in sorted(ens[s])]
r = paired_difference(E, S)
print(f"pooled over dynamics seeds 0, 1: ensemble {100 * sum(E) / len(E):.1f} %, single {100 * sum(S) / len(S):.1f} %, "
      f"ensemble - single {r['diff']:+.1f} [{r['ci'][0]:+.1f}, {r['ci'][1]:+.1f}], p = {r['p']:.2g} (n = {r['n']}; "
      "pairs of trials on the same start states, each start state counted once per dynamics seed)")

# Two more reward trainings (seeds 2, 3; the same recipe): their single rows with dynamics seed 0 (start-state
# seed s plans with reward 2 + s), and the ensemble of all four rewards with both dynamics models.
print()
single23 = rows(HERE + "trials_lorel_r23_dyn4200.jsonl", "lorel")
ens4 = {0: rows(HERE + "trials_ensemble4_dyn4200.jsonl", "lorel_ensemble"),
        1: rows(HERE + "trials_ensemble4_dyn4200_s1.jsonl", "lorel_ensemble")}
keys = sorted(single23)
print(f"rewards 2, 3 alone (dynamics seed 0): {pct(single23, keys):.1f} %; "
      f"rewards 0, 1 alone {pct(single[0], keys):.1f} %")
print("  rewards 2, 3 - rewards 0, 1:", fmt(single23, single[0], keys))
print("  rewards 2, 3 - random:      ", fmt(single23, rnd, keys))
for seed in (0, 1):
    ks = [k for k in keys if k[1] == seed]
    print(f"   start-state seed {seed}: reward seed {2 + seed} {pct(single23, ks):.1f} %, "
          f"reward seed {seed} {pct(single[0], ks):.1f} %")
F = [single[0][k] for k in keys] + [single23[k] for k in keys]
R = [rnd[k] for k in keys] * 2
r = paired_difference(F, R)
print(f"  the four rewards alone, mean: {100 * sum(F) / len(F):.1f} %, - random {r['diff']:+.1f} "
      f"[{r['ci'][0]:+.1f}, {r['ci'][1]:+.1f}] (each start state twice: 1,200 pairs, a somewhat narrow interval)")
for s in (0, 1):
    keys = sorted(ens4[s])
    print(f"dynamics seed {s}: ensemble of four {pct(ens4[s], keys):.1f} %, of two {pct(ens[s], keys):.1f} %, "
          f"single {pct(single[s], keys):.1f} %")
    print("  four - two:   ", fmt(ens4[s], ens[s], keys))
    print("  four - single:", fmt(ens4[s], single[s], keys))
    print("  four - random:", fmt(ens4[s], rnd, keys))
    print("  four - pixel: ", fmt(ens4[s], pix, keys))
E4 = [ens4[s][k] for s in (0, 1) for k in sorted(ens4[s])]
E2 = [ens[s][k] for s in (0, 1) for k in sorted(ens4[s])]
RR = [rnd[k] for s in (0, 1) for k in sorted(ens4[s])]
for name, other in (("two", E2), ("random", RR)):
    r = paired_difference(E4, other)
    print(f"pooled over dynamics seeds 0, 1: four {100 * sum(E4) / len(E4):.1f} %, - {name} {r['diff']:+.1f} "
          f"[{r['ci'][0]:+.1f}, {r['ci'][1]:+.1f}], p = {r['p']:.2g} (n = {r['n']})")
