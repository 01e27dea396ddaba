"""Helpers the comparison scripts under results/small/variants share: one method's trials from a trials file,
keyed by start state, and paired differences between two methods over the same keys.

The scripts run from the repository root and put both it and this folder on sys.path.
"""

from pathlib import Path

from lorel.envs import TASKS
from lorel.eval.report import pair_key, paired_difference
from lorel.eval.runner import load_done


def rows(path, method, experiment="main"):
    """(task, seed, trial) -> success of one method's trials of one experiment in a trials file; for the
    generalisation experiment the key also holds the instruction's category."""
    out = {}
    for r in load_done(Path(path)).values():
        if r["method"] == method and r.get("experiment", "main") == experiment:
            k = pair_key(r)
            out[k + (r["category"],) if experiment == "generalisation" else k] = bool(r["success"])
    return out


def diff(x, y, keys):
    """x - y in success points over the keys both ran: 95 % Newcombe interval, exact McNemar p, pairs."""
    d = paired_difference([x[k] for k in keys], [y[k] for k in keys])
    return f"{d['diff']:+.1f} [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}], p = {d['p']:.2g} (n = {d['n']})"


def pool_runs(*runs):
    """Several runs over the same keys as one: (key, run index) -> success."""
    return {(k, i): x[k] for i, x in enumerate(runs) for k in x}


def pct(x, keys):
    return 100 * sum(x[k] for k in keys) / len(keys)


def per_task(x, keys):
    """Success % per task in TASKS order, 'a / b / ...'."""
    return " / ".join(f"{pct(x, [k for k in keys if k[0] == t]):.0f}" for t in TASKS)


def task_lines(x, y, keys, rates=False):
    """Print x - y on each task's keys (with both rates first if ``rates``)."""
    for t in TASKS:
        ks = [k for k in keys if k[0] == t]
        both = f"{pct(x, ks):3.0f} against {pct(y, ks):3.0f} %: " if rates else ""
        print(f"    {t:22s} {both}{diff(x, y, ks)}")


def start_bootstrap(xs, ys, keys, reps=10_000, seed=0):
    """Runs of x and of y over the same start states (lists of rows(), one per dynamics draw, say; the two lists
    may differ in length): the mean of x's runs minus the mean of y's in points, with a 95 % percentile bootstrap
    interval that resamples start states, so the runs of one start move together (pool_runs + diff treats them as
    independent pairs, a little too narrow)."""
    import numpy as np

    d = np.array([np.mean([x[k] for x in xs]) - np.mean([y[k] for y in ys]) for k in keys], float)
    idx = np.random.default_rng(seed).integers(0, len(d), (reps, len(d)))
    lo, hi = np.percentile(d[idx].mean(1), [2.5, 97.5])
    return f"{100 * d.mean():+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] (bootstrap over {len(d)} start states)"


def t_mean_interval(d):
    """(mean, low, high): the mean of d with its 95 % t interval (d: per-unit differences, e.g. per start state)."""
    import numpy as np
    from scipy import stats

    d = np.asarray(d, float)
    half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    return d.mean(), d.mean() - half, d.mean() + half


def t_line(d):
    """'mean [low, high] (t over n)' of per-unit differences d, in d's units, with t_mean_interval's interval."""
    m, lo, hi = t_mean_interval(d)
    return f"{m:+.1f} [{lo:+.1f}, {hi:+.1f}] (t over {len(d)})"


def write_elite_csv(ranking_json, path):
    """A ranking.json of scripts/ranking_diagnostic.py run with --dynamics as one CSV line a start state and scorer:
    the candidates' base rate and the scorer's elite share on true and on predicted frames (scripts/ on sys.path)."""
    import json

    import numpy as np
    import ranking_diagnostic as rd

    res = json.loads(Path(ranking_json).read_text())

    def elite(r, key, i):
        return f"{rd.elite_share(np.asarray(r[key][i]), np.asarray(r['success'], bool)):.3f}"

    write_csv(path, [dict(task=r["task"], start=r["start"], scorer=lab, base=f"{np.mean(r['success']):.3f}",
                          elite_true=elite(r, "scores", i), elite_pred=elite(r, "pred_scores", i))
                     for r in res["rows"] for i, lab in enumerate(res["labels"])])


def load_elite_csv(path, scorers):
    """A CSV of write_elite_csv, the given scorers' rows: ((scorer, task, start, 'true' | 'pred') -> elite share in
    points, (task, start) -> the candidates' base rate)."""
    import csv

    with open(path) as f:
        table = [r for r in csv.DictReader(f) if r["scorer"] in scorers]
    return ({(r["scorer"], r["task"], int(r["start"]), kind): 100 * float(r[f"elite_{kind}"])
             for r in table for kind in ("true", "pred")},
            {(r["task"], int(r["start"])): float(r["base"]) for r in table})


def write_csv(path, table):
    """A list of dicts (all with the first one's keys) as a CSV file with a header line."""
    import csv

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    print(f"wrote {path} ({len(table)} rows)")


def reduce_or_report(doc, target, reduce, *reports):
    """The command line of a comparison that reads a reduced ranking.json: `--from RANKING_JSON` writes ``target``
    with ``reduce``, no argument prints each of ``reports`` in turn."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--from", dest="src", help=f"reduce this ranking.json to {target}")
    a = ap.parse_args()
    if a.src:
        reduce(Path(a.src))
    else:
        for report in reports:
            report()
