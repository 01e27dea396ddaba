"""The "unlimited" scene: the 6,000-episode reward recipe trained toward the dynamics model's predicted frames,
against the same recipe on real frames only, on held-out pairs, in the six rankings, among random candidates and
in planning through that model.

compare_r6k_sim4.txt found the four trainings of the recipe 10 points better planned on true frames than through
the retrained dynamics model (dyn6k_bf16_s0), and the ranking diagnostic found them ranking its predicted frames
worse than true ones. Here the same four trainings (seeds 0-3, the same command) were repeated with half of their
training pairs' last frames replaced by that model's prediction of them (docs/protocol.md, "Training toward
predicted frames"), best/ picked on validation balanced accuracy on predicted frames:

    lorel reward train --snapshot SNAP6K --steps 3800 --eval-every 200 --lr 1e-3 --max-minutes 70 --threads 1 \\
        --seed S --predicted-frames DYN --predicted-share 0.5 --select pred_bal_acc --out RUN

and measured four ways, each paired with the real-frame rewards (R0-R3) on the same items:

- held-out test pairs and the six rankings of the 600 test episodes, real and predicted last frames
  (`lorel reward report --checkpoint RUN --out OUT --fresh-episodes 0 --predicted-frames DYN`;
  predicted/report_*.json are its printed JSON);
- the ranking diagnostic, 200 random candidates from each of 24 start states a task, all eight rewards and Pixel
  (`scripts/ranking_diagnostic.py --checkpoint R0 ... --checkpoint P3 --pixel --dynamics DYN --starts 24
  --candidates 200 --workers 2 --mug-slides unlimited`); `--from OUT/ranking.json` reduces its output to
  predicted/ranking_per_start.csv (committed);
- planning through DYN, the 600 start states of compare_r6k_sim4.txt (`lorel evaluate --experiment main
  --methods random lorel pixel --reward P0 P1 P2 P3 --dynamics DYN --trials 25 --seeds 4 --workers 2
  --mug-slides unlimited --cem '{"precision": "fp32"}'`, Random and Pixel rows reused from trials_r6k4_dyn.jsonl);
  trials_pred4.jsonl holds the new LOReL rows; then the four P's ensemble (`--methods random pixel lorel_ensemble`,
  its rows in trials_pred4.jsonl too) and the ensemble of all eight (`--reward R0 R1 R2 R3 P0 P1 P2 P3`, the same
  methods, in another folder: trials_pred_ens8.jsonl).

Run from the repository root; it prints compare_pred.txt:

    python results/small/variants/unlimited/compare_pred.py
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [".", "results/small/variants", "scripts"]
import ranking_diagnostic as rd  # noqa: E402
from pairing import (diff, pct, per_task, reduce_or_report, rows, t_line, t_mean_interval, task_lines,  # noqa: E402
                     write_elite_csv)

from lorel.envs import TASKS  # noqa: E402

HERE = Path("results/small/variants/unlimited")
PRED = HERE / "predicted"
CSV = PRED / "ranking_per_start.csv"
OLD, NEW = [f"R{s}" for s in range(4)], [f"P{s}" for s in range(4)]


def reduce(path: Path) -> None:
    write_elite_csv(path, CSV)


def held_out() -> None:
    reps = {lab: json.loads((PRED / f"report_{lab}.json").read_text()) for lab in OLD + NEW}
    print("== held-out test pairs (every label row of the 600 test episodes: positive, flipped, different-")
    print("   instruction negative) and the six tasks' rankings of those episodes (AUC against the simulator's")
    print("   success check), on real last frames and on the dynamics model's predicted ones")
    print("   reward   balanced real / pred   AUC real / pred   positives' acc real / pred   task AUC real / pred")
    fig = {}
    for lab, r in reps.items():
        h, p = r["held_out"], r["predicted_frames"]["held_out"]
        tr = np.mean([v["auc_vs_success"] for v in r["rankings"].values()])
        tp = np.mean([v["auc_vs_success"] for v in r["predicted_frames"]["rankings"].values()])
        fig[lab] = (h["bal_acc"], p["bal_acc"], tr, tp)
        print(f"   {lab}       {100 * h['bal_acc']:5.1f} / {100 * p['bal_acc']:5.1f} %     {h['roc_auc']:.3f} / "
              f"{p['roc_auc']:.3f}     {100 * h['acc_positive']:5.1f} / {100 * p['acc_positive']:5.1f} %"
              f"                {tr:.3f} / {tp:.3f}")
    for i, name in enumerate(("balanced accuracy, real (points)", "balanced accuracy, predicted (points)",
                              "task AUC, real", "task AUC, predicted")):
        d = [fig[n][i] - fig[o][i] for n, o in zip(NEW, OLD)]
        fmt = "{:+.1f}" if "points" in name else "{:+.3f}"
        scale = 100 if "points" in name else 1
        print(f"  P - R by seed, {name}: " + ", ".join(fmt.format(scale * x) for x in d)
              + "; mean " + fmt.format(scale * np.mean(d)))
    print("  per task, AUC on predicted frames, the four R's mean against the four P's:")
    for t in reps["R0"]["rankings"]:
        r = np.mean([reps[x]["predicted_frames"]["rankings"][t]["auc_vs_success"] for x in OLD])
        p = np.mean([reps[x]["predicted_frames"]["rankings"][t]["auc_vs_success"] for x in NEW])
        rr = np.mean([reps[x]["rankings"][t]["auc_vs_success"] for x in OLD])
        print(f"    {t:22s} R {r:.3f} (real frames {rr:.3f}), P {p:.3f}")
    print()


def ranking() -> None:
    with open(CSV) as f:
        table = list(csv.DictReader(f))
    e = {(r["scorer"], r["task"], int(r["start"]), kind): 100 * float(r[f"elite_{kind}"])
         for r in table for kind in ("true", "pred")}
    base = {(r["task"], int(r["start"])): 100 * float(r["base"]) for r in table}
    starts = sorted(base)
    print(f"== ranking diagnostic: elite share (success share of the {rd.elite_count(200, 0.1)} top-scored of 200 "
          f"random candidates), {len(starts)} start states, base rate {np.mean(list(base.values())):.1f} %")
    print("   scorer   true frames   predicted   predicted - true (paired by start)")
    for lab in OLD + NEW + ["pixel"]:
        t = [e[(lab, *k, "true")] for k in starts]
        p = [e[(lab, *k, "pred")] for k in starts]
        print(f"   {lab:6s}   {np.mean(t):5.1f} %      {np.mean(p):5.1f} %    {t_line(np.subtract(p, t))}")
    for kind in ("pred", "true"):
        d = [np.mean([e[(n, *k, kind)] - e[(o, *k, kind)] for n, o in zip(NEW, OLD)]) for k in starts]
        print(f"  the four P's mean - the four R's, on {kind} frames, paired by start: {t_line(d)}")
    gap_old = [np.mean([e[(o, *k, "pred")] - e[(o, *k, "true")] for o in OLD]) for k in starts]
    gap_new = [np.mean([e[(n, *k, "pred")] - e[(n, *k, "true")] for n in NEW]) for k in starts]
    print(f"  what predicted frames cost: the R's {t_line(gap_old)}, the P's {t_line(gap_new)}")
    print("  by task, predicted frames, R's / P's / pixel elite share:")
    for task in TASKS:
        ks = [k for k in starts if k[0] == task]
        r = np.mean([e[(o, *k, "pred")] for o in OLD for k in ks])
        p = np.mean([e[(n, *k, "pred")] for n in NEW for k in ks])
        x = np.mean([e[("pixel", *k, "pred")] for k in ks])
        rt = np.mean([e[(o, *k, "true")] for o in OLD for k in ks])
        print(f"    {task:22s} {r:5.1f} / {p:5.1f} / {x:5.1f} %   (the R's on true frames {rt:5.1f} %)")
    print()


def planning() -> None:
    dyn = HERE / "trials_r6k4_dyn.jsonl"
    old, pixel, random = rows(dyn, "lorel"), rows(dyn, "pixel"), rows(dyn, "random")
    new = rows(HERE / "trials_pred4.jsonl", "lorel")
    keys = sorted(old)
    assert sorted(new) == keys and len(keys) == 600
    print(f"== planning through the same dynamics model, {len(keys)} start states (25 a task and evaluation seed, 4")
    print("   seeds; seed s plans with training s of each recipe); per task in TASKS order")
    for name, x in [("lorel, trained toward predicted frames (P)", new), ("lorel, real frames only (R)", old),
                    ("pixel", pixel), ("random", random)]:
        print(f"{name:44s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
    print(f"  P - R: {diff(new, old, keys)}")
    d = np.array([100 * np.mean([new[k] - old[k] for k in keys if k[1] == s]) for s in range(4)])
    m, lo, hi = t_mean_interval(d)
    print(f"    trainings as the unit: {m:+.1f} [{lo:+.1f}, {hi:+.1f}] (t over 4 "
          "pairs of trainings, 3 df; theirs " + ", ".join(f"{x:+.1f}" for x in d) + ")")
    print(f"  P - pixel: {diff(new, pixel, keys)}")
    print(f"  P - random: {diff(new, random, keys)}")
    print("  per task, P - R:")
    task_lines(new, old, keys, rates=True)
    print()

    ens_old, ens_new = rows(dyn, "lorel_ensemble"), rows(HERE / "trials_pred4.jsonl", "lorel_ensemble")
    assert sorted(ens_old) == sorted(ens_new) == keys
    print("== the four rewards' ensemble (every seed planned with the mean of the four's probabilities), through the")
    print(f"   same model, {len(keys)} start states")
    for name, x in [("ensemble of the four P", ens_new), ("ensemble of the four R", ens_old)]:
        print(f"{name:44s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
    print(f"  ensemble P - ensemble R: {diff(ens_new, ens_old, keys)}")
    print(f"  ensemble P - pixel: {diff(ens_new, pixel, keys)}")
    print(f"  ensemble P - the single P's: {diff(ens_new, new, keys)}")
    print(f"  ensemble P - random: {diff(ens_new, random, keys)}")
    print("  per task, ensemble P - pixel:")
    task_lines(ens_new, pixel, keys, rates=True)
    eight = HERE / "trials_pred_ens8.jsonl"
    if eight.exists():
        ens8 = rows(eight, "lorel_ensemble")
        assert sorted(ens8) == keys
        print()
        print(f"== the ensemble of all eight (R0-R3 and P0-P3), through the same model, {len(keys)} start states")
        print(f"{'ensemble of the eight':44s} {pct(ens8, keys):5.1f} %  {per_task(ens8, keys)}")
        print(f"  ensemble of eight - pixel: {diff(ens8, pixel, keys)}")
        print(f"  ensemble of eight - ensemble R: {diff(ens8, ens_old, keys)}")
        print(f"  ensemble of eight - ensemble P: {diff(ens8, ens_new, keys)}")
        print(f"  ensemble of eight - random: {diff(ens8, random, keys)}")
        print("  per task, ensemble of eight - pixel:")
        task_lines(ens8, pixel, keys, rates=True)


if __name__ == "__main__":
    reduce_or_report(__doc__, "predicted/" + CSV.name, reduce, held_out, ranking, planning)
