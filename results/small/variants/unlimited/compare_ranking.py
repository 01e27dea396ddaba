"""Within-start ranking on "unlimited": the rewards and the Pixel goal-image cost, on true and on predicted frames.

scripts/ranking_diagnostic.py rolled 200 uniform random action sequences from each of 24 evaluation start states
a task (144 starts) in the true simulator and scored every candidate's final frame with each of the four rewards
(2,000 and 6,000 episodes, training seeds 0 and 1) and with Pixel's cost (minus the MSE to the trial's goal
image), both on the simulator's frame and on the frame the 6,000-episode dynamics model (seed 0) predicts for the
same actions:

    MUJOCO_GL=egl .venv/bin/python scripts/ranking_diagnostic.py --checkpoint R2K_0 --label 2k-s0 \\
        --checkpoint R2K_1 --label 2k-s1 --checkpoint R6K_0 --label 6k-s0 --checkpoint R6K_1 --label 6k-s1 \\
        --pixel --dynamics DYN6K_0 --starts 24 --candidates 200 --workers 1 --mug-slides unlimited --out OUT

Its ranking.json holds every score (6 MB); `--from OUT/ranking.json` reduces it to one line a start state and
scorer (ranking_per_start.csv, committed). Without it the script prints compare_ranking.txt from that file:

    .venv/bin/python results/small/variants/unlimited/compare_ranking.py

Per start: top-1 (the best-scored candidate succeeds; paired across scorers on the same candidates, so Newcombe
intervals and McNemar p as in the tables) and the within-start rank AUC (a t interval over the start states).
"""

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats

sys.path[:0] = [".", "results/small/variants"]
from pairing import diff  # noqa: E402

from lorel.envs import TASKS  # noqa: E402
from lorel.reward.train import roc_auc  # noqa: E402

HERE = Path("results/small/variants/unlimited")
CSV = HERE / "ranking_per_start.csv"


def reduce(path: Path) -> None:
    res = json.loads(path.read_text())
    out = []
    for r in res["rows"]:
        y = np.asarray(r["success"], bool)
        for frames, field in (("true", "scores"), ("predicted", "pred_scores")):
            for lab, s in zip(res["labels"], r[field]):
                s = np.asarray(s)
                a = roc_auc(s, y)
                out.append({"task": r["task"], "start": r["start"], "frames": frames, "scorer": lab,
                            "base": f"{y.mean():.3f}", "top1": int(y[int(np.argmax(s))]),
                            "auc": "" if np.isnan(a) else f"{a:.4f}"})
    tmp = CSV.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(out[0]))
        w.writeheader()
        w.writerows(out)
    tmp.replace(CSV)
    print(f"{CSV}: {len(out)} rows")


def mean_ci(v):
    v = np.asarray(v, float)
    h = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))
    return f"{v.mean():+.3f} [{v.mean() - h:+.3f}, {v.mean() + h:+.3f}] (n = {len(v)})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--from", dest="src", type=Path, help="a ranking.json to reduce into ranking_per_start.csv")
    args = ap.parse_args()
    if args.src:
        reduce(args.src)
        return
    rows = list(csv.DictReader(CSV.open()))
    by = {}
    for r in rows:
        by[(r["frames"], r["scorer"], r["task"], int(r["start"]))] = r
    scorers = list(dict.fromkeys(r["scorer"] for r in rows))
    starts = sorted({(r["task"], int(r["start"])) for r in rows}, key=lambda k: (list(TASKS).index(k[0]), k[1]))
    both = [k for k in starts if by[("true", scorers[0]) + k]["auc"]]  # starts with both outcomes

    def top(frames, lab, keys=starts):
        return {k: bool(int(by[(frames, lab) + k]["top1"])) for k in keys}

    def aucs(frames, lab, keys=both):
        return np.array([float(by[(frames, lab) + k]["auc"]) for k in keys])

    base = np.mean([float(by[("true", scorers[0]) + k]["base"]) for k in starts])
    print(f"== {len(starts)} start states ({len(both)} with both outcomes), 200 candidates each; "
          f"{100 * base:.1f} % of candidates succeed")
    print(f"{'scorer':8s} {'frames':9s}  top-1    AUC    per task top-1 (TASKS order)")
    for frames in ("true", "predicted"):
        for lab in scorers:
            t = top(frames, lab)
            per = " / ".join(f"{100 * np.mean([t[k] for k in starts if k[0] == task]):.0f}" for task in TASKS)
            print(f"{lab:8s} {frames:9s} {100 * np.mean(list(t.values())):5.1f} %  {aucs(frames, lab).mean():.3f}  "
                  f"{per}")
    print()
    rewards = [s for s in scorers if s != "pixel"]
    for frames in ("true", "predicted"):
        print(f"-- {frames} frames: each reward - pixel (top-1 in points; AUC)")
        for lab in rewards:
            print(f"  {lab}: top-1 {diff(top(frames, lab), top(frames, 'pixel'), starts)}; "
                  f"AUC {mean_ci(aucs(frames, lab) - aucs(frames, 'pixel'))}")
    print("-- predicted - true frames, per scorer (what the dynamics model's frames cost each ranking)")
    for lab in scorers:
        print(f"  {lab}: top-1 {diff(top('predicted', lab), top('true', lab), starts)}; "
              f"AUC {mean_ci(aucs('predicted', lab) - aucs('true', lab))}")
    pairs = [("6k-s0", "2k-s0"), ("6k-s1", "2k-s1")]
    if all(a in scorers and b in scorers for a, b in pairs):
        print("-- rewards of 6,000 episodes - rewards of 2,000 (same training seed)")
        for frames in ("true", "predicted"):
            for a, b in pairs:
                print(f"  {frames:9s} {a} - {b}: top-1 {diff(top(frames, a), top(frames, b), starts)}; "
                      f"AUC {mean_ci(aucs(frames, a) - aucs(frames, b))}")


if __name__ == "__main__":
    main()
