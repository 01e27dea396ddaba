"""The "unlimited" scene: three changes to the kind of dynamics model, each against the deterministic model of
compare_dyn_more.txt (dyndata12k) trained on the same 12,000 episodes with every other setting of its command
kept, and the same four 6,000-episode rewards (R0-R3) ranking and planning through them.

compare_dyn_more.txt left the model's kind as what was left: trained by MSE it predicts the pixel mean of the
futures it cannot tell apart, and its strip smears the arm and mugs by step 10 of 20. Two changes, one run each:

- stochastic (dynstoch12k): the same network with a latent code z per sequence (SV2P's kind), read by the
  recurrent cell at every step; at training z comes from a posterior that sees the context and the last frame,
  with 1e-4 x KL(q || N(0, I)) added to the MSE (ramped over the first quarter of the steps); at planning each
  candidate's z is one draw from the prior, or the mean score over several (docs/protocol.md, "Dynamics model"):

      lorel dynamics train --snapshot SNAP12K --preset stochastic --steps 8000 --eval-every 400 \\
          --ckpt-every 400 --max-minutes 75 --threads 2 --seed 0 --out DYN

  A second run at kl_weight 1e-5 was started and stopped after a few hundred steps for the run below (the
  strips showed the blur where the future is no draw at all: the arm, which the actions move).
- action sums (dynsums12k): the deterministic network whose recurrent cell reads the running sum of the actions
  beside each action's embedding (the hand's displacement until a bound or a contact stops it), the same
  command with `--preset sums`.
- hand walk (dynwalk12k, 2026-12-25 later): the deterministic network whose cell reads the hand target's clipped
  walk beside each action (what the simulator does with an action: the target moves by 0.2 m x the action's
  first three entries, clipped to the workspace box), its start estimated from the context frame by a head
  trained toward the hand's measured start; the same command with `--preset walk`. Planned twice: from the
  image's estimate of the start (`--cem '{"hand_from": "image"}'`, what the code did when it was planned;
  trials_r6k4_dynwalk12k_image.jsonl), and from the simulator's measured hand, which the planner now takes from
  the observation (trials_r6k4_dynwalk12k.jsonl); the ranking diagnostic likewise (`--hand-from image`, then the
  default). Why both: the collection reset starts the hand at two places only, and the estimate does not
  carry to the evaluation's task starts (walk_start_error.py prints it: walk_start_error.txt); how each model
  predicts from those starts against from collection resets: eval_start_psnr.py, eval_start_psnr.txt.

dyn_kinds/ holds each one's summary.json, metrics.csv and learning curve, and `lorel dynamics report --checkpoint
DYN --snapshot FRESH --episodes 600` on the 600 fresh episodes of compare_dyn_more.txt (fresh_*.json; for the
stochastic model the PSNR is of one prior draw per episode, the posterior mean's beside it; strip_*_fresh.png).
Measured the ways compare_dyn_more.txt measured dyndata12k, paired with it on the same items:

- the ranking diagnostic on the same 144 start states and 200 candidates each (`scripts/ranking_diagnostic.py
  --checkpoint R0 ... --checkpoint R3 --pixel --dynamics DYN --starts 24 --candidates 200 --workers 2
  --mug-slides unlimited`), reduced with `--from OUT/ranking.json --model NAME` to
  dyn_kinds/ranking_per_start_NAME.csv (through the stochastic model also with `--latent-samples 4`, the mean
  score of four draws: dynstoch12k_k4);
- planning through the action-sums and hand-walk models, on the same 600 start states (`lorel evaluate
  --experiment main --methods random lorel pixel lorel_ensemble --reward R0 R1 R2 R3 --dynamics DYN --trials 25
  --seeds 4 --workers 2 --mug-slides unlimited --cem '{"precision": "fp32"}'`, Random's rows reused):
  trials_r6k4_NAME.jsonl (LOReL, Pixel and ensemble rows), main_r6k4_NAME.md and its plot.

Run from the repository root; it prints compare_dyn_kinds.txt:

    python results/small/variants/unlimited/compare_dyn_kinds.py
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [".", "results/small/variants", "scripts"]
import ranking_diagnostic as rd  # noqa: E402
from pairing import diff, load_elite_csv, pct, per_task, rows, t_line, task_lines, write_elite_csv  # noqa: E402

from lorel.envs import TASKS  # noqa: E402

HERE = Path("results/small/variants/unlimited")
KINDS, MORE = HERE / "dyn_kinds", HERE / "dyn_more"
REWARDS = [f"R{s}" for s in range(4)]
SCORERS = REWARDS + ["pixel"]
MODELS = [("dynstoch12k", "stochastic"), ("dynsums12k", "action sums"), ("dynwalk12k", "hand walk")]
# the ranking diagnostic's runs: (name, the model, what)
RANKINGS = [("dynstoch12k", "dynstoch12k", "stochastic, one draw of z"),
            ("dynstoch12k_k4", "dynstoch12k", "stochastic, the mean score of four draws of z"),
            ("dynsums12k", "dynsums12k", "action sums"),
            ("dynwalk12k_image", "dynwalk12k", "hand walk, its start estimated from the image"),
            ("dynwalk12k", "dynwalk12k", "hand walk, its start the measured hand")]
# the planning runs: (name of the trials file, what); the hand walk planned twice, from the image's estimate of
# the hand's start (`--cem '{"hand_from": "image"}'`, what the code did before the observation's hand existed) and
# from the measured hand
PLANNED = [("dynsums12k", "action sums"), ("dynwalk12k_image", "hand walk, its start estimated from the image"),
           ("dynwalk12k", "hand walk, its start the measured hand")]
BASE = "dyndata12k"  # the deterministic model, 12,000 episodes, 8,000 steps


def models() -> None:
    print("== the models (12,000 episodes, 8,000 steps, seed 0; best/ on validation MSE for the deterministic ones,")
    print("   on the validation loss MSE + 1e-4 x KL with z at the posterior mean for the stochastic one)")
    for name, what in [(BASE, "deterministic")] + MODELS:
        f = (MORE if name == BASE else KINDS) / f"{name}_summary.json"
        if not f.exists():
            continue
        s = json.loads(f.read_text())
        v, t = s["best"]["val"], s["test"]
        extra = (f" (one prior draw; posterior mean {v['post_mse']:.5f}, KL {v['kl']:.2f} nats)" if "kl" in v else "")
        extra += f" (hand start {v['hand_pct']:.1f} % of the box's side, RMS)" if "hand_pct" in v else ""
        print(f"   {name:12s} {what:13s} best/ at step {s['best']['step']:5d}: validation MSE {v['mse']:.5f}{extra}; "
              f"test PSNR {t['psnr']:.2f} dB; {s['elapsed_s'] / 60:.0f} min")
    print("   on the 600 fresh episodes none of them trained on (mean over the 20 horizons / at the last one):")
    for name, _ in [(BASE, "")] + MODELS:
        f = (MORE if name == BASE else KINDS) / f"fresh_{name}.json"
        if not f.exists():
            continue
        r = json.loads(f.read_text())
        line = (f"   {name:12s} PSNR {r['psnr_mean']:.2f} / {r['per_horizon'][-1]['psnr']:.2f} dB, SSIM "
                f"{r['ssim_mean']:.3f} / {r['per_horizon'][-1]['ssim']:.3f}")
        if "latent" in r:
            lat = r["latent"]
            line += (f" (one prior draw); posterior mean {lat['posterior_mean_psnr_mean']:.2f} / "
                     f"{lat['posterior_mean_psnr'][-1]:.2f} dB, KL {lat['kl_mean']:.2f} nats")
        if "hand_walk" in r:
            line += (", hand start estimated within " + " / ".join(f"{x:.1f}" for x in r["hand_walk"]["start_rms_cm"])
                     + " cm (x / y / z RMS)")
        print(line)
    print()


def ranking() -> None:
    base, rate = load_elite_csv(MORE / "ranking_per_start.csv", SCORERS)
    starts = sorted(rate)
    print(f"== ranking diagnostic: elite share (success share of the {rd.elite_count(200, 0.1)} top-scored of 200 "
          f"random candidates), {len(starts)} start states, base rate {100 * np.mean(list(rate.values())):.1f} %; "
          f"through {BASE}:")
    for lab in SCORERS:
        print(f"   {lab:6s} true frames {np.mean([base[(lab, *k, 'true')] for k in starts]):5.1f} %, predicted "
              f"{np.mean([base[(lab, *k, 'pred')] for k in starts]):5.1f} %")
    for name, _, what in RANKINGS:
        f = KINDS / f"ranking_per_start_{name}.csv"
        if not f.exists():
            print(f"(no {f}: that ranking diagnostic has not been reduced)\n")
            continue
        new, rate_new = load_elite_csv(f, SCORERS)
        assert rate == rate_new, "the two runs did not roll the same candidates"
        for lab in SCORERS:  # true frames: the same candidates and scorer, so the same elite share
            assert all(abs(base[(lab, *k, "true")] - new[(lab, *k, "true")]) < 1e-6 for k in starts), lab
        print(f"-- through {name} ({what}); predicted-frame elite share, and minus {BASE}'s (paired by start)")
        for lab in SCORERS:
            pn = [new[(lab, *k, "pred")] for k in starts]
            po = [base[(lab, *k, "pred")] for k in starts]
            print(f"   {lab:6s} {np.mean(pn):5.1f} %   {t_line(np.subtract(pn, po))}")
        d = [np.mean([new[(r, *k, "pred")] - base[(r, *k, "pred")] for r in REWARDS]) for k in starts]
        print(f"  the four rewards' mean, minus {BASE}'s: {t_line(d)}")
        gap = [np.mean([new[(r, *k, "pred")] - new[(r, *k, "true")] for r in REWARDS]) for k in starts]
        lead = [np.mean([new[(r, *k, "pred")] for r in REWARDS]) - new[("pixel", *k, "pred")] for k in starts]
        print(f"  what its frames cost the four rewards' mean against true frames {t_line(gap)};")
        print(f"    the four rewards' mean - pixel on its frames {t_line(lead)}")
        print(f"  by task, the four rewards' mean elite share: true / {BASE} / this; pixel: {BASE} / this")
        for task in TASKS:
            ks = [k for k in starts if k[0] == task]
            r = [np.mean([m[(x, *k, kind)] for x in REWARDS for k in ks]) for m, kind in
                 ((base, "true"), (base, "pred"), (new, "pred"))]
            p = [np.mean([m[("pixel", *k, "pred")] for k in ks]) for m in (base, new)]
            print(f"    {task:22s} {r[0]:5.1f} / {r[1]:5.1f} / {r[2]:5.1f} %    {p[0]:5.1f} / {p[1]:5.1f} %")
    print()


def planning() -> None:
    det_f = HERE / "trials_r6k4_dyndata12k.jsonl"
    lorel_d, pixel_d, ens_d = (rows(det_f, m) for m in ("lorel", "pixel", "lorel_ensemble"))
    random = rows(HERE / "trials_r6k4_dyn.jsonl", "random")
    keys = sorted(lorel_d)
    print("(not planned through dynstoch12k: the rewards ranked lower on its frames than on dyndata12k's)")
    for name, what in PLANNED:
        planned = HERE / f"trials_r6k4_{name}.jsonl"
        if not planned.exists():
            print(f"(no {planned}: not planned through {name})")
            continue
        lorel_s, pixel_s, ens_s = (rows(planned, m) for m in ("lorel", "pixel", "lorel_ensemble"))
        assert len(keys) == 600 and all(sorted(x) == keys for x in (pixel_d, ens_d, random, lorel_s, pixel_s))
        print(f"== planning through {name} ({what}), {len(keys)} start states (25 a task and evaluation seed, "
              "4 seeds; seed s plans with reward R s); per task in TASKS order")
        table = [(f"lorel, {name}", lorel_s), (f"lorel, {BASE}", lorel_d), (f"pixel, {name}", pixel_s),
                 (f"pixel, {BASE}", pixel_d), ("random", random)]
        have_ens = sorted(ens_s) == keys
        if have_ens:
            table[2:2] = [(f"ensemble, {name}", ens_s), (f"ensemble, {BASE}", ens_d)]
        for label, x in table:
            print(f"{label:28s} {pct(x, keys):5.1f} %  {per_task(x, keys)}")
        print(f"  lorel, {name} - {BASE}: {diff(lorel_s, lorel_d, keys)}")
        print(f"  pixel, {name} - {BASE}: {diff(pixel_s, pixel_d, keys)}")
        print(f"  lorel - pixel, {name}: {diff(lorel_s, pixel_s, keys)}")
        print(f"  lorel - pixel, {BASE}: {diff(lorel_d, pixel_d, keys)}")
        print(f"  lorel, {name} - random: {diff(lorel_s, random, keys)}")
        if have_ens:
            print(f"  ensemble, {name} - {BASE}: {diff(ens_s, ens_d, keys)}")
            print(f"  ensemble - pixel, {name}: {diff(ens_s, pixel_s, keys)}")
            print(f"  ensemble, {name} - random: {diff(ens_s, random, keys)}")
        print(f"  per task, lorel through {name} - through {BASE}:")
        task_lines(lorel_s, lorel_d, keys, rates=True)
        print(f"  per task, lorel - pixel, both through {name}:")
        task_lines(lorel_s, pixel_s, keys, rates=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--from", dest="src", help="reduce this ranking.json to dyn_kinds/ranking_per_start_NAME.csv")
    ap.add_argument("--model", choices=[n for n, _, _ in RANKINGS], help="NAME: the diagnostic run it holds")
    a = ap.parse_args()
    if a.src:
        if not a.model:
            ap.error("--from needs --model")
        write_elite_csv(Path(a.src), KINDS / f"ranking_per_start_{a.model}.csv")
    else:
        models()
        ranking()
        planning()
