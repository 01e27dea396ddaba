"""The "unlimited" scene at 6,000 episodes with half of them started at the evaluation's start states: a second
dynamics draw, and why open drawer fell.

compare_eval_starts_6k.py planned through one dynamics model of the es50 6,000 (seed 0) with two rewards: LOReL
50.2 %, level with Pixel, and both methods far below the protocol's first draw on open drawer. Two questions it
left: is that one draw, and is the open-drawer loss the dynamics model's or a reward's? Here:

- the same dynamics command with `--seed 1` (trained alone, one thread, at 51cc71a, whose dynamics code is the
  seed-0 model's), planned on the same 600 start states with the same two rewards, the plans at b87abe2, the
  commit the seed-0 draw's plans ran at (the text encoder's change after it moves the instruction embeddings in
  their last bits), so the draw is the only difference:

      lorel dynamics train --snapshot SNAP --out DYN1 --steps 4200 --eval-every 200 --ckpt-every 200 \\
          --max-minutes 70 --threads 1 --seed 1
      lorel evaluate --experiment main --methods random pixel --dynamics DYN1 --trials 50 --seeds 2 \\
          --workers 2 --mug-slides unlimited   # then lorel and lorel_ensemble with --reward R_0 R_1

- `lorel reward report --checkpoint R_S --out REPORT --fresh-episodes 600 --fresh-seed 70000` for both rewards at
  0f4dc6c (eval_starts_6k/report_s*/: report.json, rankings.csv, the open-drawer grid), their ranking across
  episodes;
- the ranking diagnostic on 24 evaluation start states a task (the main table's seed-0 starts), 200 random
  candidates each, scored on the true and on the predicted final frames by both rewards of this folder, the
  es50 2,000-episode reward (eval_starts/, R_es50) and the protocol's 2,000-episode one retrained (R0), and by
  Pixel's cost:

      MUJOCO_GL=egl python scripts/ranking_diagnostic.py --checkpoint R_0 --label es6k-s0 \\
          --checkpoint R_1 --label es6k-s1 --checkpoint R_ES50 --label es2k-s0 --checkpoint R0 --label base2k-s0 \\
          --pixel --dynamics DYN --starts 24 --candidates 200 --workers 1 --mug-slides unlimited --out OUT
      python results/small/variants/unlimited/compare_eval_starts_6k_draws.py --from OUT/ranking.json --model dyn0

  (`--model dyn1` for the same through DYN1), which writes eval_starts_6k/ranking_per_start_MODEL.csv;
- the same diagnostic with the two rewards of this folder alone, true frames only, at the commit whose ranking.json
  holds each candidate's task progress (the signed distance the task's value moved):

      MUJOCO_GL=egl python scripts/ranking_diagnostic.py --checkpoint R_0 --label es6k-s0 \\
          --checkpoint R_1 --label es6k-s1 --starts 24 --candidates 200 --workers 2 --mug-slides unlimited --out OUT
      python results/small/variants/unlimited/compare_eval_starts_6k_draws.py --from OUT/ranking.json --model progress

  which writes eval_starts_6k/ranking_progress_per_start.csv.

Run from the repository root without arguments; it prints compare_eval_starts_6k_draws.txt:

    python results/small/variants/unlimited/compare_eval_starts_6k_draws.py
"""

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [".", "results/small/variants", "scripts"]
from pairing import diff, load_elite_csv, pct, per_task, rows, start_bootstrap, t_line, task_lines  # noqa: E402
from pairing import write_csv, write_elite_csv  # noqa: E402

from lorel.envs import TASKS  # noqa: E402

HERE = Path("results/small/variants/unlimited")
DIR = HERE / "eval_starts_6k"
METHODS = ("lorel", "lorel_ensemble", "pixel")
FILES = {"lorel": "trials_lorel", "lorel_ensemble": "trials_ensemble", "pixel": "trials_pixel"}
REWARDS = ("es6k-s0", "es6k-s1", "es2k-s0", "base2k-s0")
SCORERS = REWARDS + ("pixel",)
MODELS = ("dyn0", "dyn1", "progress")


def trainings() -> None:
    for name, f in (("seed 0", "summary_dyn.json"), ("seed 1", "summary_dyn_s1.json")):
        s = json.loads((DIR / f).read_text())
        print(f"== dynamics {name}: best/ at step {s['best']['step']}, validation {s['best']['val']['psnr']:.2f} dB, "
              f"test {s['test']['psnr']:.2f} dB (copy {s['test']['copy_psnr']:.2f}), {s['elapsed_s'] / 60:.0f} min, "
              f"{s['arithmetic']['threads']} thread(s)")
    print()


def draws():
    es = [{m: rows(DIR / f"{FILES[m]}{sfx}.jsonl", m) for m in METHODS} for sfx in ("", "_dyn_s1")]
    prot = [{"lorel": rows(HERE / f"trials_r6k{sfx}.jsonl", "lorel"),
             "pixel": rows(HERE / f"trials_r6k{sfx}.jsonl", "pixel"),
             "lorel_ensemble": rows(HERE / f"trials_ensemble_r6k{sfx}.jsonl", "lorel_ensemble")}
            for sfx in ("", "_dyn6k_s1", "_dyn6k_s2")]
    random = rows(HERE / "trials_r6k.jsonl", "random")
    keys = sorted(random)
    for d in es + prot:
        for m in METHODS:
            missing = [k for k in keys if k not in d[m]]
            assert not missing, f"{m}: {len(missing)} of the {len(keys)} start states not planned"
    return es, prot, random, keys


def planning() -> None:
    es, prot, random, keys = draws()
    print(f"== planning, {len(keys)} start states (50 a task and evaluation seed, 2 seeds; LOReL: evaluation seed s "
          f"with reward s); per task {' / '.join(TASKS)}")
    for m in METHODS:
        for i, d in enumerate(es):
            print(f"{m:15s} es50 draw {i}      {pct(d[m], keys):5.1f} % ({per_task(d[m], keys)})")
        for i, d in enumerate(prot):
            print(f"{m:15s} protocol draw {i}  {pct(d[m], keys):5.1f} % ({per_task(d[m], keys)})")
    print(f"{'random':15s}                {pct(random, keys):5.1f} % ({per_task(random, keys)})")
    print()
    print("== each es50 draw (McNemar pairs over the 600 start states)")
    for i, d in enumerate(es):
        for a, b in (("lorel", "random"), ("lorel", "pixel"), ("lorel_ensemble", "random"),
                     ("lorel_ensemble", "pixel"), ("pixel", "random")):
            y = random if b == "random" else d[b]
            print(f"  draw {i}: {a} - {b}: {diff(d[a], y, keys)}")
    for m in METHODS:
        print(f"  {m}, draw 1 - draw 0: {diff(es[1][m], es[0][m], keys)}")
    for s in (0, 1):
        ks = [k for k in keys if k[1] == s]
        print(f"  lorel with reward seed {s} (evaluation seed {s}'s {len(ks)} starts): draw 0 "
              f"{pct(es[0]['lorel'], ks):.1f} %, draw 1 {pct(es[1]['lorel'], ks):.1f} %: "
              f"{diff(es[1]['lorel'], es[0]['lorel'], ks)}")
    print("  per task, draw 1 - draw 0:")
    for m in ("lorel", "pixel"):
        print(f"   {m}:")
        task_lines(es[1][m], es[0][m], keys, rates=True)
    print()
    print("== over the draws (each start state's mean over the draws; bootstrap over start states)")
    for a, b in (("lorel", "pixel"), ("lorel_ensemble", "pixel")):
        print(f"  es50, both draws: {a} - {b}: {start_bootstrap([d[a] for d in es], [d[b] for d in es], keys)}; "
              f"protocol, three draws: {start_bootstrap([d[a] for d in prot], [d[b] for d in prot], keys)}")
    for m in ("lorel", "lorel_ensemble"):
        print(f"  es50, both draws: {m} - random: {start_bootstrap([d[m] for d in es], [random], keys)}")
    for m in METHODS:
        e = np.mean([pct(d[m], keys) for d in es])
        p = np.mean([pct(d[m], keys) for d in prot])
        print(f"  {m:15s} es50 {e:5.1f} % (two draws) against the protocol's {p:5.1f} % (three): "
              f"{start_bootstrap([d[m] for d in es], [d[m] for d in prot], keys)}")
    od = [k for k in keys if k[0] == "open_drawer"]
    print("  open drawer alone, es50's two draws against the protocol's three:")
    for m in METHODS:
        print(f"    {m:15s} {np.mean([pct(d[m], od) for d in es]):5.1f} against "
              f"{np.mean([pct(d[m], od) for d in prot]):5.1f} %: "
              f"{start_bootstrap([d[m] for d in es], [d[m] for d in prot], od)}")
    print("  open drawer, LOReL by reward seed (50 start states each), through each draw:")
    for s in (0, 1):
        ks = [k for k in od if k[1] == s]
        print(f"    reward seed {s}: es50 " + " / ".join(f"{pct(d['lorel'], ks):.0f}" for d in es) + " %; protocol "
              + " / ".join(f"{pct(d['lorel'], ks):.0f}" for d in prot) + " %")
    print()


def ranking() -> None:
    f0 = DIR / "ranking_per_start_dyn0.csv"
    base, rate = load_elite_csv(f0, SCORERS)
    starts = sorted(rate)
    print(f"== ranking diagnostic: elite share (success share of the 20 top-scored of 200 random candidates), "
          f"{len(starts)} start states, base rate {100 * np.mean(list(rate.values())):.1f} %; through draw 0")
    print("   per task: the candidates' base rate, then each scorer's elite share on true / predicted frames")
    print(f"   {'task':22s} base  " + "  ".join(f"{s:>13s}" for s in SCORERS))
    for task in list(TASKS) + ["mean"]:
        ks = starts if task == "mean" else [k for k in starts if k[0] == task]
        cells = [" / ".join(f"{np.mean([base[(s, *k, kind)] for k in ks]):5.1f}" for kind in ("true", "pred"))
                 for s in SCORERS]
        print(f"   {task:22s} {100 * np.mean([rate[k] for k in ks]):4.1f}   " + "  ".join(f"{c:>13s}" for c in cells))
    od = [k for k in starts if k[0] == "open_drawer"]
    print(f"-- open drawer ({len(od)} start states; t intervals over them, in points of elite share)")
    for a, b in (("es6k-s0", "es6k-s1"), ("es6k-s0", "es2k-s0"), ("es6k-s1", "es2k-s0")):
        print(f"   true frames, {a} - {b}: {t_line([base[(a, *k, 'true')] - base[(b, *k, 'true')] for k in od])}")
    for s in SCORERS:
        print(f"   {s:10s} predicted - true frames: "
              f"{t_line([base[(s, *k, 'pred')] - base[(s, *k, 'true')] for k in od])}")
    ref = {}
    with open(HERE / "ranking_elite_per_start.csv") as f:  # compare_elite.py: the same candidates, true frames
        for r in csv.DictReader(f):
            if r["scorer"] != "pixel" and (r["task"], int(r["start"])) in rate:
                assert abs(float(r["base"]) - rate[(r["task"], int(r["start"]))]) < 1e-9, "other candidates"
                ref[(r["scorer"], r["task"], int(r["start"]))] = 100 * float(r["elite"])
    print("-- true-frame elite share of six reward trainings on these candidates: the protocol's 6,000-episode reward")
    print("   retrained twice (compare_elite.py: 6k-s0, 6k-s1), this folder's two, and the 2,000-episode ones")
    labels = [("protocol 6k-s0", "6k-s0", ref), ("protocol 6k-s1", "6k-s1", ref)] + [(s, s, base) for s in REWARDS]
    short = ("close dr.", "open dr.", "faucet L", "faucet R", "black R", "white D", "mean")
    print(f"   {'reward':15s} " + " ".join(f"{t:>9s}" for t in short))
    for name, lab, src in labels:
        per = [np.mean([src[(lab, *k) if src is ref else (lab, *k, "true")] for k in starts if k[0] == t])
               for t in TASKS]
        print(f"   {name:15s} " + " ".join(f"{x:9.1f}" for x in per + [np.mean(per)]))
    f1 = DIR / "ranking_per_start_dyn1.csv"
    if not f1.exists():
        print(f"(no {f1}: the ranking diagnostic through draw 1 was not run)")
        print()
        return
    new, rate1 = load_elite_csv(f1, SCORERS)
    assert rate == rate1, "the two runs did not roll the same candidates"
    print("-- through draw 1: predicted-frame elite share, and minus draw 0's (paired by start; all tasks, then open "
          "drawer)")
    for s in SCORERS:
        print(f"   {s:10s} {np.mean([new[(s, *k, 'pred')] for k in starts]):5.1f} %  "
              f"{t_line([new[(s, *k, 'pred')] - base[(s, *k, 'pred')] for k in starts])};  open drawer "
              f"{np.mean([new[(s, *k, 'pred')] for k in od]):5.1f} %  "
              f"{t_line([new[(s, *k, 'pred')] - base[(s, *k, 'pred')] for k in od])}")
    print()


UNTOUCHED = 0.002  # |progress| below this (m or rad): the candidate left the task's value where it was
QUANTITIES = ("base", "progress", "wrong", "elite", "elite_progress", "elite_wrong", "elite_untouched", "spearman")


def write_progress_csv(ranking_json: Path, path: Path) -> None:
    """A true-frames ranking.json with each candidate's task progress as one CSV line a start state and scorer: the
    candidates' base rate and mean progress, and the scorer's elites' success share, mean progress and share that
    left the value untouched, with the within-start Spearman correlation of score and progress."""
    from scipy import stats

    import ranking_diagnostic as rd

    res = json.loads(ranking_json.read_text())
    table = []
    for r in res["rows"]:
        y, prog = np.asarray(r["success"], bool), np.asarray(r["progress"], float)
        for lab, sc in zip(res["labels"], r["scores"]):
            sc = np.asarray(sc)
            top = np.argsort(-sc, kind="stable")[:rd.elite_count(len(sc), 0.1)]
            table.append(dict(task=r["task"], start=r["start"], scorer=lab, base=f"{y.mean():.3f}",
                              progress=f"{prog.mean():.5f}", elite=f"{y[top].mean():.3f}",
                              elite_progress=f"{prog[top].mean():.5f}",
                              elite_untouched=f"{(np.abs(prog[top]) < UNTOUCHED).mean():.3f}",
                              elite_wrong=f"{(prog[top] <= -UNTOUCHED).mean():.3f}",
                              wrong=f"{(prog <= -UNTOUCHED).mean():.3f}",
                              spearman=f"{stats.spearmanr(sc, prog)[0]:.4f}"))
    write_csv(path, table)


def progress() -> None:
    """What each reward's elites do to the task's value, from each start (true frames)."""
    with open(DIR / "ranking_progress_per_start.csv") as f:
        t = list(csv.DictReader(f))
    v = {(r["scorer"], r["task"], int(r["start"]), k): float(r[k]) for r in t
         for k in QUANTITIES}
    starts = sorted({(r["task"], int(r["start"])) for r in t})
    labs = ("es6k-s0", "es6k-s1")
    print(f"== what the elites do (true frames; the same 200 candidates a start as above, {len(starts)} starts):")
    print("   candidates: success share / mean progress (cm or degrees) / share moved the wrong way; per reward, its")
    print(f"   elites': success share / mean progress / share moved the wrong way (progress <= -{UNTOUCHED}) / share")
    print("   left untouched; and the within-start Spearman of score and progress")
    print(f"   {'task':22s} {'candidates':>24s}   " + "   ".join(f"{x:>40s}" for x in labs))
    for task in TASKS:
        ks = [k for k in starts if k[0] == task]
        unit = 180 / np.pi if "faucet" in task else 100
        m = {q: {lab: np.mean([v[(lab, *k, q)] for k in ks]) for lab in labs} for q in QUANTITIES}
        cand = (f"{100 * m['base'][labs[0]]:4.1f} / {unit * m['progress'][labs[0]]:+6.2f} / "
                f"{100 * m['wrong'][labs[0]]:4.1f} %")
        cells = [f"{100 * m['elite'][x]:4.1f} / {unit * m['elite_progress'][x]:+6.2f} / "
                 f"{100 * m['elite_wrong'][x]:4.1f} / {100 * m['elite_untouched'][x]:4.1f} % / {m['spearman'][x]:+.2f}"
                 for x in labs]
        print(f"   {task:22s} {cand:>24s}   " + "   ".join(f"{c:>40s}" for c in cells))
    print("   elites moved the wrong way, minus the candidates' share (points; t over each task's starts):")
    for task in ("close_drawer", "open_drawer", "turn_faucet_left", "turn_faucet_right"):
        ks = [k for k in starts if k[0] == task]
        print(f"     {task:20s} " + ";  ".join(
            f"{x} {t_line([100 * (v[(x, *k, 'elite_wrong')] - v[(x, *k, 'wrong')]) for k in ks])}" for x in labs))
    od = [k for k in starts if k[0] == "open_drawer"]
    for q, unit, what in (("elite_progress", 100, "elites' mean opening, cm"),
                          ("elite_wrong", 100, "elites closing the drawer, points"),
                          ("elite_untouched", 100, "elites leaving the drawer untouched, points"),
                          ("spearman", 1, "Spearman of score and opening")):
        d = [unit * (v[("es6k-s0", *k, q)] - v[("es6k-s1", *k, q)]) for k in od]
        print(f"   open drawer, seed 0 - seed 1, {what}: {t_line(d)}")
    print()


def across_episodes() -> None:
    """The same two rewards ranked across episodes, as the held-out figures and the rephrasing AUCs measure them."""
    from lorel.reward.train import roc_auc

    scores = []
    for s in (0, 1):
        with open(DIR / f"report_s{s}" / "rankings.csv") as f:
            scores.append({(r["instruction"], int(r["episode"])): (float(r["score"]), r["task_success"] == "1")
                           for r in csv.DictReader(f)})
    fresh = [json.loads((DIR / f"report_s{s}" / "report.json").read_text())["fresh"] for s in (0, 1)]
    assert scores[0].keys() == scores[1].keys()
    print("== across episodes (lorel reward report, the two rewards of this folder): AUC of each task's instruction")
    print("   against the simulator's success on the snapshot's held-out episodes (rankings.csv; paired bootstrap")
    print(f"   over episodes, 2,000 draws) and on {fresh[0]['episodes']} fresh random episodes (seeds "
          f"{fresh[0]['seeds'][0]}-{fresh[0]['seeds'][1]}, report.json)")
    rng = np.random.default_rng(0)
    for task in TASKS:
        ins = task.replace("_", " ")
        eps = sorted(e for i, e in scores[0] if i == ins)
        y = np.array([scores[0][(ins, e)][1] for e in eps])
        assert all(scores[1][(ins, e)][1] == y[j] for j, e in enumerate(eps)), "other labels of success"
        a, b = (np.array([sc[(ins, e)][0] for e in eps]) for sc in scores)
        boot = []
        while len(boot) < 2000:
            i = rng.integers(0, len(eps), len(eps))
            if 0 < y[i].sum() < len(i):
                boot.append(roc_auc(a[i], y[i]) - roc_auc(b[i], y[i]))
        lo, hi = np.percentile(boot, [2.5, 97.5])
        fr = [fresh[s]["tasks"][ins]["auc"] for s in (0, 1)]
        print(f"   {task:22s} held-out ({len(eps)} episodes, {y.sum()} successes) seed 0 {roc_auc(a, y):.3f}, seed 1 "
              f"{roc_auc(b, y):.3f}: {roc_auc(a, y) - roc_auc(b, y):+.3f} [{lo:+.3f}, {hi:+.3f}];  fresh {fr[0]:.3f} "
              f"against {fr[1]:.3f}")
    print()


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--from", dest="src", help="reduce this ranking.json to eval_starts_6k/ranking_per_start_MODEL.csv")
    ap.add_argument("--model", choices=MODELS, help="MODEL: the dynamics draw the diagnostic ran through")
    a = ap.parse_args()
    if a.src:
        if not a.model:
            ap.error("--from needs --model")
        if a.model == "progress":
            write_progress_csv(Path(a.src), DIR / "ranking_progress_per_start.csv")
        else:
            write_elite_csv(Path(a.src), DIR / f"ranking_per_start_{a.model}.csv")
    else:
        trainings()
        planning()
        ranking()
        progress()
        across_episodes()
