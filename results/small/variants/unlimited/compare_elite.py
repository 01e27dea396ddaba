"""The ranking diagnostic's elite column on "unlimited", and whether it predicts planning on the same starts.

scripts/ranking_diagnostic.py rolled 200 uniform random action sequences from each of 24 evaluation start states
a task (seed-0 starts, 144 in all) in the true simulator and scored each final frame with the two retrained
6,000-episode rewards and with Pixel's goal-image cost (ranking/ranking_r6k_retrained_elite.md):

    MUJOCO_GL=egl .venv/bin/python scripts/ranking_diagnostic.py --checkpoint R6K_0 --label 6k-s0 \\
        --checkpoint R6K_1 --label 6k-s1 --pixel --starts 24 --candidates 200 --workers 1 --mug-slides unlimited \\
        --out OUT

`--from OUT/ranking.json` reduces its 2.6 MB to one line a start state and scorer (ranking_elite_per_start.csv,
committed). Without it the script prints compare_elite.txt from that file and trials_r6k_sim.jsonl:

    .venv/bin/python results/small/variants/unlimited/compare_elite.py

- per scorer, the elite share (the success share of its 20 top-scored candidates, CEM's elites) against the
  base rate, and the paired per-start difference reward - Pixel (a t interval over the 144 starts);
- against planning on the same start states: evaluation seed 0's trials 0-23 of each task start where the
  ranking's starts 0-23 do, and there lorel_sim plans with reward seed 0 and pixel_sim with the goal image, so
  each start's elite share can be set beside whether that cost's plan succeeded from it.
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats

sys.path[:0] = [".", "results/small/variants", "scripts"]
import ranking_diagnostic as rd  # noqa: E402
from pairing import diff, reduce_or_report, rows, t_mean_interval, write_csv  # noqa: E402

from lorel.envs import TASKS  # noqa: E402

HERE = Path("results/small/variants/unlimited")
CSV = HERE / "ranking_elite_per_start.csv"
ELITES = rd.elite_count(200, 0.1)  # CEM keeps 20 of the 200 candidates


def reduce(path: Path) -> None:
    res = json.loads(path.read_text())
    out = []
    for r in res["rows"]:
        y = np.asarray(r["success"], bool)
        for lab, s in zip(res["labels"], r["scores"]):
            s = np.asarray(s)
            out.append({"task": r["task"], "start": r["start"], "scorer": lab, "base": f"{y.mean():.3f}",
                        "top1": int(y[int(np.argmax(s))]),
                        "elite": f"{rd.elite_share(s, y):.3f}"})
    write_csv(CSV, out)


def t_interval(d) -> str:
    m, lo, hi = t_mean_interval(d)
    return f"{100 * m:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] points (n = {len(d)})"


def report() -> None:
    with open(CSV) as f:
        table = list(csv.DictReader(f))
    elite = {(r["scorer"], r["task"], int(r["start"])): float(r["elite"]) for r in table}
    base = {(r["task"], int(r["start"])): float(r["base"]) for r in table}
    starts = sorted(base)
    scorers = list(dict.fromkeys(r["scorer"] for r in table))
    print(f"== elite share: the success share of the {ELITES} top-scored of 200 random candidates, {len(starts)} starts")
    print(f"  base rate (any 20 of the 200) {100 * np.mean(list(base.values())):.1f} %")
    for s in scorers:
        e = [elite[(s, *k)] for k in starts]
        print(f"  {s:6s} {100 * np.mean(e):5.1f} %  (minus the base rate {t_interval([x - base[k] for x, k in zip(e, starts)])})")
        print("         by task " + " / ".join(f"{100 * np.mean([elite[(s, *k)] for k in starts if k[0] == t]):.0f}"
                                    for t in TASKS))
    for s in scorers[:-1]:
        print(f"  {s} - pixel, paired by start: {t_interval([elite[(s, *k)] - elite[('pixel', *k)] for k in starts])}")
    print()

    trials = HERE / "trials_r6k_sim.jsonl"
    plan = {"6k-s0": rows(trials, "lorel_sim"), "pixel": rows(trials, "pixel_sim")}
    keys = [(t, 0, i) for t, i in starts]  # evaluation seed 0, trial i starts where the ranking's start i does
    print("== against planning from the same start states (evaluation seed 0, trials 0-23 a task; lorel_sim plans")
    print("   with reward seed 0 there, pixel_sim with the goal image)")
    for s in ("6k-s0", "pixel"):
        ok = np.array([plan[s][k] for k in keys])
        e = np.array([elite[(s, t, i)] for t, _, i in keys])
        rho = stats.spearmanr(e, ok).statistic
        print(f"  {s:6s} plans {100 * ok.mean():.1f} % from these starts; its elite share where the plan succeeded"
              f" {100 * e[ok].mean():.1f} % ({ok.sum()}), where it failed {100 * e[~ok].mean():.1f} % ({(~ok).sum()});"
              f" Spearman {rho:+.2f}")
    print(f"  lorel_sim (reward seed 0) - pixel_sim on these starts: {diff(plan['6k-s0'], plan['pixel'], keys)}")
    gap = np.array([elite[("6k-s0", t, i)] - elite[("pixel", t, i)] for t, _, i in keys])
    print(f"  elite share, reward seed 0 - pixel, on the same starts: {t_interval(gap)}")


if __name__ == "__main__":
    reduce_or_report(__doc__, CSV.name, reduce, report)
