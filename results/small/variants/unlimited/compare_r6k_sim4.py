"""The "unlimited" scene: four trainings of the 6,000-episode reward recipe, on the true simulator and with a
learned dynamics model, and the four rewards' mean on the true simulator.

compare_r6k_sim.txt planned two trainings of the recipe (reward seeds 0 and 1) with the true simulator as the
model, beside the goal image's cost (pixel_sim): +4.8 [-0.2, +9.9] over 600 trials, but +15.7 for one training
and -6.0 for the other. A difference between two trainings of one recipe says little about the recipe, so this
adds two more trainings (seeds 2 and 3, the same command) on the 600 start states of 25 trials a task and
evaluation seed, 4 seeds, where evaluation seed s plans with reward training s (the first 25 of seeds 0 and 1's
50 are compare_r6k_sim.txt's rows, reused):

    lorel evaluate --experiment main --methods random lorel_sim pixel_sim --reward R0 R1 R2 R3 --trials 25 \
        --seeds 4 --sim-trials-factor 1.0 --workers 2 --mug-slides unlimited --cem '{"precision": "fp32"}' --out DIR

then the ensemble of the four (lorel_ensemble_sim: every start planned with the mean of the four rewards'
probabilities) on the first 13 trials a task and seed (312 start states; the time left allowed no more), and the
paper's method: the four rewards with a 6,000-episode dynamics model retrained with the committed dyn6k_s0 command
(`lorel dynamics train --snapshot SNAP6K --steps 4200 --eval-every 200 --ckpt-every 200 --max-minutes 70
--threads 1 --seed 0`, bf16 here), beside Pixel with the same model, on the 600:

    lorel evaluate ... --methods random pixel_sim lorel_ensemble_sim --reward R0 R1 R2 R3 --trials 13 ... --out DIR
    lorel evaluate --experiment main --methods random lorel pixel --reward R0 R1 R2 R3 --dynamics DYN \
        --trials 25 --seeds 4 --workers 2 --mug-slides unlimited --cem '{"precision": "fp32"}' --out DIR2

trials_r6k_sim4.jsonl holds the new true-simulator rows (Random, lorel_sim and pixel_sim at seeds 2 and 3;
lorel_ensemble_sim at every seed), trials_r6k4_dyn.jsonl the learned-dynamics runs' 2,400 (the second adding the
four rewards' ensemble through that model, `--methods random pixel lorel_ensemble`, 600 starts). Run from the
repository root; it prints compare_r6k_sim4.txt and draws r6k_sim4_trainings.png:

    python results/small/variants/unlimited/compare_r6k_sim4.py
"""

import re
import sys
from pathlib import Path

import numpy as np
from scipy import stats

sys.path[:0] = [".", "results/small/variants", "results/small/variants/unlimited"]
from pairing import diff, pct, per_task, rows, task_lines  # noqa: E402

HERE = Path("results/small/variants/unlimited")
OLD, NEW = HERE / "trials_r6k_sim.jsonl", HERE / "trials_r6k_sim4.jsonl"
DYN = HERE / "trials_r6k4_dyn.jsonl"
SEEDS, TRIALS = 4, 25


def both(method):
    """One method's rows from the committed two-seed file and the new one (a start state in both: refused)."""
    a, b = rows(OLD, method), rows(NEW, method)
    assert not set(a) & set(b), method
    return {**a, **b}


lorel, pixel, random = both("lorel_sim"), both("pixel_sim"), both("random")
keys = sorted(k for k in lorel if k[2] < TRIALS)
assert len(keys) == 6 * SEEDS * TRIALS and {k[1] for k in keys} == set(range(SEEDS))
assert all(set(keys) <= set(x) for x in (pixel, random))
ens = rows(NEW, "lorel_ensemble_sim")
ekeys = sorted(ens)  # the ensemble ran the first 13 of those trials a task and seed (312 start states)
assert set(ekeys) <= set(keys) and len(ekeys) == 6 * SEEDS * 13
# the same four rewards planned with a retrained 6,000-episode dynamics model (the paper's method), and Pixel
dyn_lorel, dyn_pixel = rows(DYN, "lorel"), rows(DYN, "pixel")
assert sorted(dyn_lorel) == sorted(dyn_pixel) == keys and rows(DYN, "random") == {k: random[k] for k in keys}
steps = (HERE / "steps.txt").read_text()


def held_out(s):
    """Reward training s's held-out test figures, as steps.txt records them."""
    m = re.search(rf"reward6k_bf16_s{s} .*?(acc [\d.]+ %, balanced [\d.]+ %, AUC [\d.]+)", steps)
    return m.group(1)


def over_trainings(x, y, ks):
    """Trainings as the unit: x - y on each evaluation seed's starts (seed s: reward training s), their mean and
    a t interval over the trainings."""
    d = np.array([100 * np.mean([x[k] - y[k] for k in ks if k[1] == s]) for s in range(SEEDS)])
    half = stats.t.ppf(0.975, SEEDS - 1) * d.std(ddof=1) / np.sqrt(SEEDS)
    return (f"{d.mean():+.1f} [{d.mean() - half:+.1f}, {d.mean() + half:+.1f}] (t interval over the {SEEDS} "
            f"trainings, {SEEDS - 1} df; theirs " + ", ".join(f"{v:+.1f}" for v in d) + f"; s.d. {d.std(ddof=1):.1f})")


print(f"== {len(keys)} start states: {TRIALS} trials a task and evaluation seed, {SEEDS} seeds; evaluation seed s")
print("   plans lorel_sim and lorel with reward training s; per task in TASKS order")
for name, x in [("lorel_sim (the four trainings, one a seed)", lorel), ("pixel_sim", pixel),
                ("lorel, retrained dynamics (bf16, seed 0)", dyn_lorel), ("pixel, the same dynamics", dyn_pixel),
                ("random", random)]:
    print(f"{name:44s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
print()
print(f"  lorel_sim - pixel_sim: {diff(lorel, pixel, keys)}")
print(f"    trainings as the unit: {over_trainings(lorel, pixel, keys)}")
print(f"  lorel - pixel (learned dynamics): {diff(dyn_lorel, dyn_pixel, keys)}")
print(f"    trainings as the unit: {over_trainings(dyn_lorel, dyn_pixel, keys)}")
print(f"  lorel_sim - random: {diff(lorel, random, keys)}")
print(f"  lorel - random: {diff(dyn_lorel, random, keys)}")
print(f"  pixel_sim - random: {diff(pixel, random, keys)}")
print(f"  pixel - random: {diff(dyn_pixel, random, keys)}")
print(f"  the true simulator against the learned model: lorel_sim - lorel {diff(lorel, dyn_lorel, keys)}; "
      f"pixel_sim - pixel {diff(pixel, dyn_pixel, keys)}")
print("  per task, lorel_sim - pixel_sim:")
task_lines(lorel, pixel, keys, rates=True)
print("  per task, lorel - pixel:")
task_lines(dyn_lorel, dyn_pixel, keys, rates=True)
print()

print("== each reward training on its own evaluation seed's 150 start states (seeds 0 and 1: also their 300 of")
print("   compare_r6k_sim.txt)")
for s in range(SEEDS):
    ks = [k for k in keys if k[1] == s]
    print(f"  training {s} (held out: {held_out(s)}): lorel_sim {pct(lorel, ks):.1f} % ({per_task(lorel, ks)}), "
          f"pixel_sim {pct(pixel, ks):.1f} %; lorel {pct(dyn_lorel, ks):.1f} %, pixel {pct(dyn_pixel, ks):.1f} %")
    print(f"      lorel_sim - pixel_sim {diff(lorel, pixel, ks)}; lorel - pixel {diff(dyn_lorel, dyn_pixel, ks)}")
    if s < 2:
        ks50 = [k for k in lorel if k[1] == s]
        print(f"      on all {len(ks50)}: lorel_sim - pixel_sim {diff(lorel, pixel, ks50)}")
print()

print(f"== the ensemble of the four rewards on the true simulator: the first {len(ekeys) // (6 * SEEDS)} trials a task")
print(f"   and seed ({len(ekeys)} start states), every seed planned with the mean of the four")
for name, x in [("lorel_ensemble_sim", ens), ("lorel_sim (one training a seed)", lorel), ("pixel_sim", pixel),
                ("random", random)]:
    print(f"{name:44s} {pct(x, ekeys):5.1f} %  {per_task(x, ekeys)}")
print(f"  lorel_ensemble_sim - pixel_sim: {diff(ens, pixel, ekeys)}")
print(f"  lorel_ensemble_sim - lorel_sim: {diff(ens, lorel, ekeys)}")
print(f"  lorel_sim - pixel_sim on these starts: {diff(lorel, pixel, ekeys)}")
print(f"  lorel_ensemble_sim - random: {diff(ens, random, ekeys)}")
for s in range(SEEDS):
    ks = [k for k in ekeys if k[1] == s]
    print(f"  seed {s}: ensemble {pct(ens, ks):.1f} %, training {s} alone {pct(lorel, ks):.1f} %, pixel_sim "
          f"{pct(pixel, ks):.1f} %; ensemble - pixel_sim {diff(ens, pixel, ks)}")
print("  per task, lorel_ensemble_sim - pixel_sim:")
task_lines(ens, pixel, ekeys, rates=True)
print()

dyn_ens = rows(DYN, "lorel_ensemble")
assert sorted(dyn_ens) == keys
print(f"== the ensemble of the four through the same learned dynamics model, on the {len(keys)} start states")
for name, x in [("lorel_ensemble (learned dynamics)", dyn_ens), ("lorel (one training a seed)", dyn_lorel),
                ("pixel (the same dynamics)", dyn_pixel)]:
    print(f"{name:44s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
print(f"  lorel_ensemble - pixel: {diff(dyn_ens, dyn_pixel, keys)}")
print(f"  lorel_ensemble - lorel: {diff(dyn_ens, dyn_lorel, keys)}")
print(f"  lorel_ensemble - random: {diff(dyn_ens, random, keys)}")
print(f"  the true simulator against the learned model, the ensemble ({len(ekeys)} starts): lorel_ensemble_sim - "
      f"lorel_ensemble {diff(ens, dyn_ens, ekeys)}")
print("  per task, lorel_ensemble - pixel:")
task_lines(dyn_ens, dyn_pixel, keys, rates=True)


def draw(path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lorel.eval.report import paired_difference

    lines = [(f"training {s}", [k for k in keys if k[1] == s], lorel, pixel) for s in range(SEEDS)]
    lines += [("four trainings, pooled", keys, lorel, pixel), ("ensemble of the four", ekeys, ens, pixel),
              ("learned dynamics: four, pooled", keys, dyn_lorel, dyn_pixel),
              ("learned dynamics: ensemble", keys, dyn_ens, dyn_pixel)]
    fig, ax = plt.subplots(figsize=(9.5, 3.8))
    for i, (label, ks, x, y) in enumerate(lines):
        d = paired_difference([x[k] for k in ks], [y[k] for k in ks])
        ax.errorbar(d["diff"], -i, xerr=[[d["diff"] - d["ci"][0]], [d["ci"][1] - d["diff"]]], fmt="o",
                    color="C1" if "ensemble" in label else "C2" if "learned" in label else "C0", capsize=3)
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_yticks([-i for i in range(len(lines))], [f"{a} (n = {len(ks)})" for a, ks, *_ in lines])
    ax.set_xlabel("points above the goal image's cost (pixel_sim; pixel in the learned rows), "
                  "paired 95 % CI", fontsize=9)
    ax.set_title("6,000-episode rewards against the goal image, \"unlimited\" scene", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


draw(HERE / "r6k_sim4_trainings.png")
