"""The "unlimited" scene: the dynamics model trained longer, then on twice the episodes, and the same four
6,000-episode rewards (R0-R3) planned through the second, against the 4,200-step, 6,000-episode model
(dyn6k_bf16_s0) they were planned with in compare_r6k_sim4.txt and compare_pred.txt.

compare_pred.txt put the limit of planning through the learned model in its predicted frames: a reward trained
toward them ranked random candidates on them no better. That model's validation PSNR still rose at its last step,
so two changes were tried, one at a time, every other setting of the dyn6k_s0 command kept (the `small` preset,
batch 32, lr 1e-3 cosine to 1e-4, seed 0, best/ on validation MSE; two threads, alone on the machine):

- three times the steps on the same 6,000 episodes (dynsteps12k):

      lorel dynamics train --snapshot SNAP6K --steps 12000 --eval-every 400 --ckpt-every 400 --max-minutes 75 \\
          --threads 2 --seed 0 --out DYN

- twice the episodes (dyndata12k): the 6,000 and `lorel collect --episodes 6000 --workers 2 --seed 6000
  --mug-slides unlimited` into a copy of their folder, `lorel snapshot` of the 12,000, and

      lorel dynamics train --snapshot SNAP12K --steps 8000 --eval-every 400 --ckpt-every 400 --max-minutes 75 \\
          --threads 2 --seed 0 --out DYN

  Its split is a permutation of 12,000 episode indices, not of 6,000, so it trains on some of the rewards' test
  episodes: `lorel reward report --predicted-frames` would not be held out for it, and is not used here. Its own
  validation and test episodes are held out from it.

dyn_more/ holds each model's summary.json and metrics.csv, and `lorel dynamics report --checkpoint DYN --snapshot
FRESH --episodes 600` of each on the same 600 fresh episodes (`lorel collect --episodes 600 --workers 2 --seed
50000 --mug-slides unlimited`, `lorel snapshot`), which none of the three trained on (fresh_*.json; the strip of
the 12,000-episode model's predictions, strip_dyndata12k_fresh.png). The rewards are measured through the second model
the ways compare_pred.txt measured them through the old one, paired with it on the same items:

- the ranking diagnostic on the same 24 start states a task and the same 200 candidates each
  (`scripts/ranking_diagnostic.py --checkpoint R0 ... --checkpoint R3 --pixel --dynamics DYN --starts 24
  --candidates 200 --workers 2 --mug-slides unlimited`); `--from OUT/ranking.json` reduces it to
  dyn_more/ranking_per_start.csv, paired with predicted/ranking_per_start.csv;
- planning through it on compare_r6k_sim4.txt's 600 start states (`lorel evaluate --experiment main --methods
  random lorel pixel --reward R0 R1 R2 R3 --dynamics DYN --trials 25 --seeds 4 --workers 2 --mug-slides unlimited
  --cem '{"precision": "fp32"}'`, Random's rows reused), then the four's ensemble (`--methods random pixel
  lorel_ensemble`); trials_r6k4_dyndata12k.jsonl holds the LOReL, Pixel and ensemble rows.

Run from the repository root; it prints compare_dyn_more.txt:

    python results/small/variants/unlimited/compare_dyn_more.py
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [".", "results/small/variants", "scripts"]
import ranking_diagnostic as rd  # noqa: E402
from pairing import (diff, load_elite_csv, pct, per_task, reduce_or_report, rows, t_line, t_mean_interval,  # noqa: E402
                     task_lines, write_elite_csv)

from lorel.envs import TASKS  # noqa: E402

HERE = Path("results/small/variants/unlimited")
MORE, OLD_DIR = HERE / "dyn_more", HERE / "predicted"
CSV = MORE / "ranking_per_start.csv"
REWARDS = [f"R{s}" for s in range(4)]
SCORERS = REWARDS + ["pixel"]
MODELS = [("dyn6k_bf16_s0", "6,000 episodes, 4,200 steps"), ("dynsteps12k", "6,000 episodes, 12,000 steps"),
          ("dyndata12k", "12,000 episodes, 8,000 steps")]


def reduce(path: Path) -> None:
    write_elite_csv(path, CSV)


def dynamics() -> None:
    print("== the dynamics models: PSNR of every predicted frame of held-out episodes (copying the first frame as")
    print("   the prediction for comparison), best/ picked on validation MSE")
    models = [(n, w) for n, w in MODELS if (MORE / f"{n}_summary.json").exists()]
    for name, what in models:
        s = json.loads((MORE / f"{name}_summary.json").read_text())
        print(f"   {name:14s} {what:29s} best/ at step {s['best']['step']:5d}: validation "
              f"{s['best']['val']['psnr']:.2f} dB, test {s['test']['psnr']:.2f} dB (copy {s['test']['copy_psnr']:.2f})"
              f", {s['elapsed_s'] / 60:.0f} min")
    for name, _ in models:
        with open(MORE / f"metrics_{name}.csv") as f:
            table = list(csv.DictReader(f))
        ev = [r for r in table if r["val_mse"]]
        train = {}  # the mean training MSE of the logged steps since the evaluation before
        for r in table:
            if r["train_mse"]:
                train.setdefault(min(int(e["step"]) for e in ev if int(e["step"]) >= int(r["step"])), []).append(
                    float(r["train_mse"]))
        marks = [e for e in ev if int(e["step"]) % 2000 == 0 or e is ev[-1]]
        print(f"   {name}: step, validation MSE / PSNR, training MSE (mean since the evaluation before)")
        print("      " + "; ".join(f"{e['step']}: {float(e['val_mse']):.5f} / {float(e['val_psnr']):.2f} dB, "
                                   f"{np.mean(train[int(e['step'])]):.5f}" for e in marks))
    print("   on the same 600 fresh episodes none of them trained on (mean over the 20 horizons / at the last one):")
    for name, _ in models:
        f = MORE / f"fresh_{name}.json"
        if f.exists():
            r = json.loads(f.read_text())
            last = r["per_horizon"][-1]
            print(f"   {name:14s} PSNR {r['psnr_mean']:.2f} / {last['psnr']:.2f} dB (copy {r['copy_psnr_mean']:.2f} / "
                  f"{last['copy_psnr']:.2f}), SSIM {r['ssim_mean']:.3f} / {last['ssim']:.3f}")
    print()


def ranking() -> None:
    if not CSV.exists():
        print(f"(no {CSV}: the ranking diagnostic has not been reduced)\n")
        return

    old, base = load_elite_csv(OLD_DIR / "ranking_per_start.csv", SCORERS)
    new, base_new = load_elite_csv(CSV, SCORERS)
    assert base == base_new, "the two runs did not roll the same candidates"
    starts = sorted(base)
    for lab in SCORERS:  # true frames: the same candidates and the same scorer, so the same elite share
        assert all(abs(old[(lab, *k, "true")] - new[(lab, *k, "true")]) < 1e-6 for k in starts), lab
    print(f"== ranking diagnostic: elite share (success share of the {rd.elite_count(200, 0.1)} top-scored of 200 "
          f"random candidates), {len(starts)} start states, base rate {100 * np.mean(list(base.values())):.1f} %")
    print("   scorer   true frames   predicted, dyn6k_bf16_s0   predicted, dyndata12k   new - old (paired by start)")
    for lab in SCORERS:
        t = [old[(lab, *k, "true")] for k in starts]
        po = [old[(lab, *k, "pred")] for k in starts]
        pn = [new[(lab, *k, "pred")] for k in starts]
        print(f"   {lab:6s}   {np.mean(t):5.1f} %       {np.mean(po):5.1f} %                   {np.mean(pn):5.1f} %"
              f"                {t_line(np.subtract(pn, po))}")
    d = [np.mean([new[(r, *k, "pred")] - old[(r, *k, "pred")] for r in REWARDS]) for k in starts]
    print(f"  the four rewards' mean, new - old model: {t_line(d)}")
    for name, m in (("dyn6k_bf16_s0", old), ("dyndata12k", new)):
        gap = [np.mean([m[(r, *k, "pred")] - m[(r, *k, "true")] for r in REWARDS]) for k in starts]
        px = [m[("pixel", *k, "pred")] - m[("pixel", *k, "true")] for k in starts]
        lead = [np.mean([m[(r, *k, "pred")] for r in REWARDS]) - m[("pixel", *k, "pred")] for k in starts]
        print(f"  {name}: what its frames cost the four rewards' mean {t_line(gap)}, pixel {t_line(px)};")
        print(f"    the four rewards' mean - pixel on its frames {t_line(lead)}")
    print("  by task, the four rewards' mean elite share: true / old / new model; pixel: old / new")
    for task in TASKS:
        ks = [k for k in starts if k[0] == task]
        r = [np.mean([m[(x, *k, kind)] for x in REWARDS for k in ks]) for m, kind in
             ((old, "true"), (old, "pred"), (new, "pred"))]
        p = [np.mean([m[("pixel", *k, "pred")] for k in ks]) for m in (old, new)]
        print(f"    {task:22s} {r[0]:5.1f} / {r[1]:5.1f} / {r[2]:5.1f} %    {p[0]:5.1f} / {p[1]:5.1f} %")
    print()


def planning() -> None:
    old_f, new_f = HERE / "trials_r6k4_dyn.jsonl", HERE / "trials_r6k4_dyndata12k.jsonl"
    if not new_f.exists():
        print(f"(no {new_f}: not planned)")
        return
    lorel_o, pixel_o, ens_o, random = (rows(old_f, m) for m in ("lorel", "pixel", "lorel_ensemble", "random"))
    lorel_n, pixel_n, ens_n = (rows(new_f, m) for m in ("lorel", "pixel", "lorel_ensemble"))
    keys = sorted(lorel_o)
    assert len(keys) == 600 and all(sorted(x) == keys for x in (pixel_o, ens_o, random, lorel_n, pixel_n))
    sim_f = [HERE / "trials_r6k_sim.jsonl", HERE / "trials_r6k_sim4.jsonl"]
    sim = {k: v for f in sim_f for k, v in rows(f, "lorel_sim").items() if k in set(keys)}
    psim = {k: v for f in sim_f for k, v in rows(f, "pixel_sim").items() if k in set(keys)}
    print(f"== planning, {len(keys)} start states (25 a task and evaluation seed, 4 seeds; seed s plans with reward "
          "R s); per task in TASKS order")
    table = [("lorel, dyndata12k", lorel_n), ("lorel, dyn6k_bf16_s0", lorel_o),
             ("pixel, dyndata12k", pixel_n), ("pixel, dyn6k_bf16_s0", pixel_o), ("random", random)]
    if len(sim) == len(keys) and len(psim) == len(keys):
        table += [("lorel_sim (the true simulator)", sim), ("pixel_sim (the true simulator)", psim)]
    for name, x in table:
        print(f"{name:40s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
    print(f"  lorel, new - old model: {diff(lorel_n, lorel_o, keys)}")
    d = np.array([100 * np.mean([lorel_n[k] - lorel_o[k] for k in keys if k[1] == s]) for s in range(4)])
    m, lo, hi = t_mean_interval(d)
    print(f"    rewards as the unit: {m:+.1f} [{lo:+.1f}, {hi:+.1f}] (t over the 4 rewards, 3 df; theirs "
          + ", ".join(f"{x:+.1f}" for x in d) + ")")
    print(f"  pixel, new - old model: {diff(pixel_n, pixel_o, keys)}")
    print(f"  lorel - pixel, dyndata12k: {diff(lorel_n, pixel_n, keys)}")
    print(f"  lorel - pixel, dyn6k_bf16_s0: {diff(lorel_o, pixel_o, keys)}")
    print(f"  lorel, dyndata12k - random: {diff(lorel_n, random, keys)}")
    if len(sim) == len(keys):
        print(f"  lorel, dyndata12k - lorel_sim: {diff(lorel_n, sim, keys)}")
    if len(psim) == len(keys):
        print(f"  pixel, dyndata12k - pixel_sim: {diff(pixel_n, psim, keys)}")
        print(f"  pixel, dyn6k_bf16_s0 - pixel_sim: {diff(pixel_o, psim, keys)}")
    print("  per task, lorel through the new model - through the old one:")
    task_lines(lorel_n, lorel_o, keys, rates=True)
    print("  per task, lorel - pixel, both through the new model:")
    task_lines(lorel_n, pixel_n, keys, rates=True)
    if sorted(ens_n) != keys:
        print(f"\n(the ensemble through the new model: {len(ens_n)} of {len(keys)} start states ran)")
        return
    print()
    print(f"== the four rewards' ensemble (every seed planned with the mean of the four's probabilities), "
          f"{len(keys)} start states")
    for name, x in [("ensemble, dyndata12k", ens_n), ("ensemble, dyn6k_bf16_s0", ens_o)]:
        print(f"{name:40s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
    print(f"  ensemble, new - old model: {diff(ens_n, ens_o, keys)}")
    print(f"  ensemble - pixel, dyndata12k: {diff(ens_n, pixel_n, keys)}")
    print(f"  ensemble - the single rewards, dyndata12k: {diff(ens_n, lorel_n, keys)}")
    print(f"  ensemble, dyndata12k - random: {diff(ens_n, random, keys)}")
    print("  per task, ensemble - pixel, dyndata12k:")
    task_lines(ens_n, pixel_n, keys, rates=True)


if __name__ == "__main__":
    reduce_or_report(__doc__, "dyn_more/" + CSV.name, reduce, dynamics, ranking, planning)
