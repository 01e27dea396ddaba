"""The "unlimited" scene: a dynamics model trained on episodes half of which start at the evaluation's start
states (`lorel collect --eval-starts 0.5`), against the same command's model on the protocol's collection.

eval_start_psnr.txt found every model trained on the protocol's collection losing 0.4-2.0 dB from collection resets
to the evaluation's start states, whose context frames (the hand at a task's start, the task's object moved) no
training sequence begins with. This tests whether that loss is the unseen context or the harder scenes, and what
planning gains if it is the first. Both models: 2,000 episodes of the "unlimited" scene, seeds 0-1999, the
2,000-episode model's command (the `small` preset, 4,200 steps, seed 0; fp32, one thread, a 2-core AMD EPYC):

    lorel collect --episodes 2000 --workers 2 --seed 0 --mug-slides unlimited --out EPS   # es50: --eval-starts 0.5
    lorel snapshot --episodes EPS --out SNAP
    lorel dynamics train --snapshot SNAP --out DYN --steps 4200 --eval-every 200 --ckpt-every 200 \\
        --max-minutes 70 --threads 1 --seed 0

The protocol's model ("base") is the dynamics model the unlimited/ folder's trials.jsonl planned with, trained
again: the same snapshot content hash (1e7f6c61...) and the same metrics.csv as metrics_dyn4200.csv, step for step
(checked below), so its committed Random, Pixel and LOReL rows are this model's. In es50 an episode draws from a
third child of its seed's SeedSequence whether it starts at a task's evaluation start (981 of 2,000 did not; those
are the base collection's episodes of the same seeds, frame for frame) and which task (158-182 each).

eval_starts/ holds both models' summary.json, metrics.csv and learning curve, `lorel dynamics report --checkpoint DYN
--snapshot FRESH --episodes 240` of each on 240 fresh episodes all started at evaluation starts (`lorel collect
--episodes 240 --seed 50000 --eval-starts 1.0 --mug-slides unlimited`; fresh_es_*.json, strip_fresh_es_*.png),
eval_start_psnr.txt (eval_start_psnr.py with
`--starts 24 --sequences 4` on both: the same starts and action sequences as the earlier run), and
trials_es50.jsonl: planning through es50 on the 600 start states of trials.jsonl (`lorel evaluate --experiment main
--methods random pixel --dynamics DYN --trials 50 --seeds 2 --workers 2 --mug-slides unlimited`, Random's rows
reused; then `--methods random lorel --reward R0 --seeds 1`, LOReL's 300 trials of evaluation seed 0). R0 is the
first of trials.jsonl's two rewards' command trained again (`lorel reward train --snapshot SNAP --steps 3800
--eval-every 200 --lr 1e-3 --max-minutes 70 --threads 1 --seed 0`; summary_reward_s0.json, metrics_reward_s0.csv),
which did not repeat that reward (test AUC 0.928 at step 3200 against 0.950 at step 3800), so trials_base_r0.jsonl
plans with it through base on the same 300 start states (`--methods random lorel pixel --reward R0 --dynamics
BASE --seeds 1`): LOReL's baseline, and Pixel planned again, which the harness ran anew because a model trained
today records config fields added since (checkpoint_hash covers config.json). Last, a reward trained by R0's
command on the es50 snapshot (R_es50; summary_reward_es50_s0.json, metrics_reward_es50_s0.csv) planned through
each model (`--methods random lorel --reward R_ES50 --dynamics DYN --seeds 1`; trials_r50_es50.jsonl,
trials_r50_base.jsonl): the same 300 start states, reward data by model data, 2 x 2.

Run from the repository root; it prints compare_eval_starts.txt:

    python results/small/variants/unlimited/compare_eval_starts.py
"""

import csv
import json
import sys
from pathlib import Path

sys.path[:0] = [".", "results/small/variants"]
from pairing import diff, pct, per_task, rows, task_lines  # noqa: E402

from lorel.envs import TASKS  # noqa: E402

HERE = Path("results/small/variants/unlimited")
DIR = HERE / "eval_starts"
MUG = [t for t in TASKS if "mug" in t]


def metrics(path):
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "elapsed_s"} for r in csv.DictReader(f)]


def dynamics() -> None:
    same = metrics(DIR / "metrics_base.csv") == metrics(HERE / "metrics_dyn4200.csv")
    print(f"== base retrained: metrics.csv {'equals' if same else 'DIFFERS FROM'} metrics_dyn4200.csv "
          "(every logged step's training MSE and learning rate, every evaluation; wall time aside)")
    for name in ("base", "es50"):
        s = json.loads((DIR / f"summary_{name}.json").read_text())
        print(f"   {name:5s} best/ at step {s['best']['step']:5d}: validation {s['best']['val']['psnr']:.2f} dB, test "
              f"{s['test']['psnr']:.2f} dB (copy {s['test']['copy_psnr']:.2f}), {s['elapsed_s'] / 60:.0f} min "
              "(its own held-out episodes: es50's are half evaluation starts)")
    print("   on 240 fresh episodes that all start at an evaluation start (collected with --eval-starts 1.0, seeds")
    print("   50000-50239, tasks drawn as in es50; neither model trained on them), mean over the 20 horizons / last:")
    for name in ("base", "es50"):
        r = json.loads((DIR / f"fresh_es_{name}.json").read_text())
        last = r["per_horizon"][-1]
        print(f"   {name:5s} PSNR {r['psnr_mean']:.2f} / {last['psnr']:.2f} dB (copy {r['copy_psnr_mean']:.2f} / "
              f"{last['copy_psnr']:.2f}), SSIM {r['ssim_mean']:.3f} / {last['ssim']:.3f}")
    print("   eval_start_psnr.py on the evaluation's own start states (24 a task) and 48 collection resets:")
    for line in (DIR / "eval_start_psnr.txt").read_text().splitlines()[1:]:
        print("   " + line)
    print()


def planning() -> None:
    old, new, base_r0 = HERE / "trials.jsonl", DIR / "trials_es50.jsonl", DIR / "trials_base_r0.jsonl"
    rnd = rows(old, "random")
    px_old, px_again = rows(old, "pixel"), rows(base_r0, "pixel")
    same = [k for k in px_again if px_old.get(k) == px_again[k]]
    print(f"== Pixel through base planned again on evaluation seed 0: {len(same)} of {len(px_again)} trials end as "
          "trials.jsonl's did")
    plans = {"pixel": (px_old, rows(new, "pixel")), "lorel": (rows(base_r0, "lorel"), rows(new, "lorel"))}
    for method, (b, e) in plans.items():
        keys = sorted(set(b) & set(e) & set(rnd))
        if not keys:
            print(f"(no {method} rows in both)\n")
            continue
        print(f"== {method}{' with R0 retrained' if method == 'lorel' else ''}: {len(keys)} trials, paired on the "
              f"same start states (per task {' / '.join(TASKS)})")
        for name, x in (("base", b), ("es50", e)):
            print(f"   through {name}: {pct(x, keys):.1f} % ({per_task(x, keys)}); - Random {diff(x, rnd, keys)}")
        print(f"   es50 - base: {diff(e, b, keys)}")
        for label, ts in (("drawer and faucet tasks", [t for t in TASKS if t not in MUG]), ("mug tasks", MUG)):
            ks = [k for k in keys if k[0] in ts]
            print(f"     {label:24s} {pct(e, ks):5.1f} against {pct(b, ks):5.1f} %: {diff(e, b, ks)}")
        task_lines(e, b, keys, rates=True)
        print()
    for name, lx, px in (("base", plans["lorel"][0], px_old), ("es50", plans["lorel"][1], plans["pixel"][1])):
        keys = sorted(set(lx) & set(px))
        if keys:
            print(f"== LOReL - Pixel through {name}, {len(keys)} trials: {diff(lx, px, keys)}")
    rewards()


def rewards() -> None:
    """The reward trained on es50's episodes too: LOReL with each reward through each model, 2 x 2."""
    if not (DIR / "trials_r50_es50.jsonl").exists():
        return
    lorel = {("R0", "base"): rows(DIR / "trials_base_r0.jsonl", "lorel"),
             ("R0", "es50"): rows(DIR / "trials_es50.jsonl", "lorel"),
             ("R_es50", "base"): rows(DIR / "trials_r50_base.jsonl", "lorel"),
             ("R_es50", "es50"): rows(DIR / "trials_r50_es50.jsonl", "lorel")}
    keys = sorted(set.intersection(*(set(x) for x in lorel.values())))
    print()
    for name in ("R0", "R_es50"):
        s = json.loads((DIR / f"summary_{'reward_s0' if name == 'R0' else 'reward_es50_s0'}.json").read_text())
        print(f"== reward {name}: best/ at step {s['best']['step']}, test AUC {s['test']['auc']:.3f} on its own "
              f"held-out episodes (R_es50's are half evaluation starts)")
    print(f"== LOReL, {len(keys)} trials of evaluation seed 0, by reward x dynamics model (per task "
          f"{' / '.join(TASKS)})")
    rnd = rows(HERE / "trials.jsonl", "random")
    for (rw, dm), x in sorted(lorel.items()):
        print(f"   {rw:6s} through {dm}: {pct(x, keys):5.1f} % ({per_task(x, keys)}); - Random {diff(x, rnd, keys)}")
    for dm in ("base", "es50"):
        print(f"   R_es50 - R0 through {dm}: {diff(lorel[('R_es50', dm)], lorel[('R0', dm)], keys)}")
    both, none = lorel[("R_es50", "es50")], lorel[("R0", "base")]
    print(f"   both changed - neither: {diff(both, none, keys)}")
    px = rows(DIR / "trials_es50.jsonl", "pixel")
    print(f"   R_es50 through es50 - Pixel through es50: {diff(both, px, keys)}")


if __name__ == "__main__":
    dynamics()
    planning()
