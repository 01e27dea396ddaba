"""One method's trials from several evaluation folders, side by side, paired against a reference.

For variants of one method (a reward trained longer, on more data, with another sampler) evaluated with
the same `lorel evaluate` trial settings: every folder's trials start from the same states (task, seed,
trial), so each variant pairs with the reference trial by trial (lorel.eval.report.compare: Newcombe 95 %
interval, exact McNemar p). Prints a markdown table, per task and on average.

    python scripts/compare_trials.py --method lorel --reference rerun=$R/eval \
        --variant longer=$R/longer/eval --variant data6k=$R/data6k/eval --against random
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lorel.envs.tasks import TASKS  # noqa: E402
from lorel.eval.report import compare  # noqa: E402


def _named(spec: str) -> tuple[str, Path]:
    name, sep, path = spec.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"{spec!r}: expected NAME=FOLDER")
    return name, Path(path)


def load(folder: Path, method: str, experiment: str) -> list[dict]:
    path = folder / "trials.jsonl" if folder.is_dir() else folder
    if not path.is_file():
        raise SystemExit(f"compare_trials: {path}: no trials.jsonl there")
    rows = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            try:
                r = json.loads(line)
            except json.JSONDecodeError as exc:
                raise SystemExit(f"compare_trials: {path}:{n}: not JSON ({exc})") from exc
            if r.get("method") == method and r.get("experiment") == experiment:
                rows.append(r)
    if not rows:
        raise SystemExit(f"compare_trials: {path}: no {experiment!r} trials of method {method!r}")
    return rows


def _rate(rows) -> float:
    return 100.0 * sum(bool(r["success"]) for r in rows) / len(rows)


def _cmp(rows, ref) -> str:
    c = compare(rows, ref)
    if not c["n"]:
        return "no paired trials"
    return f"{c['diff']:+.0f} [{c['ci'][0]:+.0f}, {c['ci'][1]:+.0f}] p={c['p']:.2g} (n={c['n']})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--method", default="lorel")
    p.add_argument("--experiment", default="main")
    p.add_argument("--reference", type=_named, required=True, metavar="NAME=FOLDER")
    p.add_argument("--variant", type=_named, action="append", default=[], metavar="NAME=FOLDER")
    p.add_argument("--against", help="also pair every row with this method of the reference folder (e.g. random)")
    a = p.parse_args(argv)
    ref_name, ref_dir = a.reference
    ref = load(ref_dir, a.method, a.experiment)
    other = load(ref_dir, a.against, a.experiment) if a.against else None
    runs = [(ref_name, ref)] + [(n, load(d, a.method, a.experiment)) for n, d in a.variant]
    seen = {r["task"] for r in ref}
    tasks = [t for t in TASKS if t in seen] + sorted(seen - set(TASKS))  # the paper's order
    head = ["run", *tasks, "average", "trials", f"Δ vs {ref_name}"] + ([f"Δ vs {a.against}"] if other else [])
    print("| " + " | ".join(head) + " |")
    print("|" + " --- |" * len(head))
    for name, rows in runs:
        cells = [name] + [f"{_rate([r for r in rows if r['task'] == t]):.0f}" if any(r["task"] == t for r in rows)
                          else "–" for t in tasks]
        cells += [f"**{_rate(rows):.0f}**", str(len(rows)), "–" if rows is ref else _cmp(rows, ref)]
        if other:
            cells.append(_cmp(rows, other))
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
