"""The "unlimited" scene at 6,000 episodes: half of them started at the evaluation's start states
(`lorel collect --eval-starts 0.5`), against the protocol's 6,000, each with one dynamics model and two rewards
of the same commands.

compare_eval_starts.py measured the change at 2,000 episodes with one reward on 300 trials: it closed the
dynamics model's loss at the evaluation's starts and lifted both Pixel and LOReL. This repeats it at the size of
the "unlimited" rows that met the +20 and 50 % goals (compare_r6k.py), with the paper's unit: two reward
trainings (seeds 0 and 1, evaluation seed s plans with reward s) and the 600 start states of trials.jsonl, so
every trial pairs with the committed rows of the protocol's 6,000 (trials_r6k.jsonl: its dynamics model of
seed 0, the same command; trials_r6k_dyn6k_s1/_s2: the other two draws of it). The es50 6,000 are the es50 2,000
(seeds 0-1999, resumed) and seeds 2000-5999 under the same share, as the protocol's 6,000 hold its 2,000:

    lorel collect --episodes 6000 --workers 2 --seed 0 --mug-slides unlimited --eval-starts 0.5 --out EPS
    lorel snapshot --episodes EPS --out SNAP
    lorel dynamics train --snapshot SNAP --out DYN --steps 4200 --eval-every 200 --ckpt-every 200 \\
        --max-minutes 70 --threads 1 --seed 0
    lorel reward train --snapshot SNAP --out R_S --steps 3800 --eval-every 200 --lr 1e-3 --max-minutes 70 \\
        --threads 1 --seed S                                                              # S = 0, 1
    lorel evaluate --experiment main --methods random pixel --dynamics DYN --trials 50 --seeds 2 --workers 2 \\
        --mug-slides unlimited                                # then --methods random lorel --reward R_0 R_1,
                                                              # and --methods random lorel_ensemble --reward R_0 R_1

(the three trainings side by side, one thread each, fp32 on a 2-core AMD EPYC; each evaluation's folder seeded
with trials.jsonl's Random rows only). eval_starts_6k/ holds the snapshot manifest, each training's summary.json,
metrics.csv and learning curve, the trials, and eval_start_psnr.txt (eval_start_psnr.py --starts 24 --sequences 4
on this model and the es50 2,000-episode one).

Run from the repository root; it prints compare_eval_starts_6k.txt:

    python results/small/variants/unlimited/compare_eval_starts_6k.py
"""

import csv
import json
import sys
from pathlib import Path

sys.path[:0] = [".", "results/small/variants"]
from pairing import diff, pct, per_task, rows, start_bootstrap, task_lines  # noqa: E402

from lorel.envs import TASKS  # noqa: E402

HERE = Path("results/small/variants/unlimited")
DIR = HERE / "eval_starts_6k"
MUG = [t for t in TASKS if "mug" in t]
GROUPS = (("drawer and faucet tasks", [t for t in TASKS if t not in MUG]), ("mug tasks", MUG))


def best_val_psnr(path):
    with open(path) as f:
        vals = [float(r["val_psnr"]) for r in csv.DictReader(f) if r.get("val_psnr")]
    return max(vals)


def trainings() -> None:
    m = json.loads((DIR / "snapshot.json").read_text())
    print(f"== snapshot {m['content_hash'][:8]}...: {m['counts']['episodes']} episodes, starts {m['starts']}")
    s = json.loads((DIR / "summary_dyn.json").read_text())
    print(f"   dynamics: best/ at step {s['best']['step']}, validation {s['best']['val']['psnr']:.2f} dB, test "
          f"{s['test']['psnr']:.2f} dB (copy {s['test']['copy_psnr']:.2f}), {s['elapsed_s'] / 60:.0f} min; the "
          f"protocol's 6,000 (dyn6k_s0): best validation {best_val_psnr(HERE / 'metrics_dyn6k.csv'):.2f} dB, "
          "test 21.93 dB (steps.txt); each on its own held-out episodes, half of es50's at evaluation starts")
    for seed in (0, 1):
        r = json.loads((DIR / f"summary_reward_s{seed}.json").read_text())
        print(f"   reward seed {seed}: best/ at step {r['best']['step']}, test AUC {r['test']['auc']:.3f}, balanced "
              f"{100 * r['test']['bal_acc']:.1f} %, {r['elapsed_s'] / 60:.0f} min (the protocol's 6,000: seed 0 "
              f"0.967, seed 1 0.968, steps.txt)")
    print("   eval_start_psnr.py on the evaluation's own start states (24 a task) and 48 collection resets:")
    for line in (DIR / "eval_start_psnr.txt").read_text().splitlines()[1:]:
        print("   " + line)
    print()


def planning() -> None:
    base = {m: rows(HERE / "trials_r6k.jsonl", m) for m in ("random", "pixel", "lorel")}
    base["lorel_ensemble"] = rows(HERE / "trials_ensemble_r6k.jsonl", "lorel_ensemble")
    es = {"random": base["random"], "pixel": rows(DIR / "trials_pixel.jsonl", "pixel"),
          "lorel": rows(DIR / "trials_lorel.jsonl", "lorel"),
          "lorel_ensemble": rows(DIR / "trials_ensemble.jsonl", "lorel_ensemble")}
    keys = sorted(base["random"])
    for name, f in (("pixel", "trials_pixel.jsonl"), ("lorel", "trials_lorel.jsonl"),
                    ("lorel_ensemble", "trials_ensemble.jsonl")):
        assert rows(DIR / f, "random") == base["random"], f"{f}: Random's rows are not trials.jsonl's"
        missing = [k for k in keys if k not in es[name]]
        assert not missing, f"{f}: {len(missing)} of the {len(keys)} start states not planned"
    print(f"== planning, {len(keys)} start states (50 a task and evaluation seed, 2 seeds; LOReL: evaluation seed s "
          f"with reward s); per task {' / '.join(TASKS)}")
    for m in ("lorel", "lorel_ensemble", "pixel", "random"):
        print(f"{m:15s} es50 {pct(es[m], keys):5.1f} % ({per_task(es[m], keys)});  protocol "
              f"{pct(base[m], keys):5.1f} % ({per_task(base[m], keys)})")
    for a, b in (("lorel", "random"), ("lorel", "pixel"), ("lorel_ensemble", "random"), ("lorel_ensemble", "pixel"),
                 ("pixel", "random")):
        print(f"  {a} - {b}: es50 {diff(es[a], es[b], keys)};  protocol {diff(base[a], base[b], keys)}")
    for a, b in (("lorel", "pixel"), ("lorel", "random")):
        print(f"  per task, es50, {a} - {b}:")
        task_lines(es[a], es[b], keys, rates=True)
    print()
    print("== es50 - protocol, per method (the same commands, the same start states)")
    for m in ("lorel", "lorel_ensemble", "pixel"):
        print(f"{m}: {diff(es[m], base[m], keys)}")
        for label, ts in GROUPS:
            ks = [k for k in keys if k[0] in ts]
            print(f"    {label:24s} {pct(es[m], ks):5.1f} against {pct(base[m], ks):5.1f} %: "
                  f"{diff(es[m], base[m], ks)}")
        task_lines(es[m], base[m], keys, rates=True)
    print()
    print("== against all three of the protocol's 6,000-episode dynamics draws (the same rewards of trials_r6k;")
    print("   each start state's mean over the draws; bootstrap over start states)")
    draws = [base] + [{m: rows(HERE / f"trials_r6k_dyn6k_s{d}.jsonl", m) for m in ("pixel", "lorel")}
                      for d in (1, 2)]
    for m in ("lorel", "pixel"):
        mean = 100 * sum(pct(d[m], keys) for d in draws) / (100 * len(draws))
        print(f"{m:6s} protocol's three draws {mean:.1f} %; es50 - their mean: "
              f"{start_bootstrap([es[m]] * len(draws), [d[m] for d in draws], keys)}")
    print()
    print("== es50 at 2,000 episodes, for the scale (compare_eval_starts.py; its LOReL is one reward on evaluation")
    print("   seed 0's 300 start states)")
    small = {"pixel": rows(HERE / "eval_starts" / "trials_es50.jsonl", "pixel"),
             "lorel": rows(HERE / "eval_starts" / "trials_r50_es50.jsonl", "lorel")}
    for m, x in small.items():
        ks = [k for k in keys if k in x]
        print(f"{m:6s} 6,000 {pct(es[m], ks):5.1f} % against 2,000 {pct(x, ks):5.1f} % on {len(ks)}: "
              f"{diff(es[m], x, ks)}")


if __name__ == "__main__":
    trainings()
    planning()
