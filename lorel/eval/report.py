"""Tables and plots of evaluation trials, with the paper's numbers beside ours."""

from __future__ import annotations

import collections
import json
import math
from pathlib import Path

import numpy as np

from ..core.atomic import atomic_write_text
from ..envs import TASKS

TASK_ORDER = list(TASKS)
TASK_SHORT = {"close_drawer": "close drawer", "open_drawer": "open drawer", "turn_faucet_left": "faucet left",
              "turn_faucet_right": "faucet right", "move_black_mug_right": "black mug right",
              "move_white_mug_down": "white mug down"}

# The paper's reported results (percent). Per-task rows as read off the paper's figure by a later paper.
PAPER_AVERAGE = {"lorel": 56, "lcbc": 29, "lcrl": 13, "random": 20}
PAPER_PER_TASK = {
    "random": [52, 14, 24, 15, 12, 5],
    "lcbc": [50, 0, 12, 31, 73, 6],
    "lcrl": [58, 8, 13, 0, 0, 0],
}
PAPER_GENERALISATION = {  # category -> (LOReL, LOReL without pretrained LM)
    "original": (56, 40), "unseen_verb": (51, 33), "unseen_noun": (51, 39),
    # the paper's row here is its human-written rephrasings; ours were written by the project
    "unseen_verb_noun": (47, 17), "project_written": (46, 21),
}
PAPER_ABLATIONS = {"lorel": 56, "lorel_no_diff_instr_negatives": 27, "lorel_no_flipped_negatives": 55}


def success_table(rows: list[dict], group: str = "method") -> dict:
    """{group value: {"per_task": {task: (mean, sem)}, "average": (mean, sem), "n": trials}}.

    Mean and standard error are over seeds: each seed's rate is one sample.
    """
    by = collections.defaultdict(lambda: collections.defaultdict(lambda: collections.defaultdict(list)))
    for r in rows:
        by[r[group]][r["task"]][r["seed"]].append(bool(r["success"]))
    out = {}
    for g, tasks in by.items():
        per_task, seed_avgs = {}, collections.defaultdict(list)
        n = 0
        for task, seeds in tasks.items():
            rates = [np.mean(v) for v in seeds.values()]
            n += sum(len(v) for v in seeds.values())
            sem = _sem(rates)
            per_task[task] = (100 * float(np.mean(rates)), None if sem is None else 100 * sem)
            for s, v in seeds.items():
                seed_avgs[s].append(np.mean(v))
        avgs = [np.mean(v) for v in seed_avgs.values()]
        sem = _sem(avgs)
        out[g] = {"per_task": per_task, "average": (100 * float(np.mean(avgs)), None if sem is None else 100 * sem),
                  "n": n}
    return out


# -- paired comparisons ---------------------------------------------------------------------------------
# Every method sees the same start states (runner.trial_rng(task, seed, trial)), so two methods' trials
# pair by (task, seed, trial) and their difference is judged on the discordant pairs.
Z95 = 1.959963984540054


def pair_key(row: dict) -> tuple:
    return (row["task"], row["seed"], row["trial"])


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (float(centre - half), float(centre + half))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: the discordant pairs b (only the first method succeeded) and c
    (only the second) against Binomial(b + c, 1/2)."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return float(min(1.0, 2 * tail))


def paired_difference(x: list[bool], y: list[bool]) -> dict:
    """Success rate of x minus that of y over paired trials, with Newcombe's score interval for paired
    proportions (his method 10, 1998) and the exact McNemar p-value; in percentage points."""
    if len(x) != len(y):
        raise ValueError(f"paired samples differ in length ({len(x)} vs {len(y)})")
    n = len(x)
    a = sum(1 for u, v in zip(x, y) if u and v)
    b = sum(1 for u, v in zip(x, y) if u and not v)
    c = sum(1 for u, v in zip(x, y) if v and not u)
    d = n - a - b - c
    if n == 0:
        return {"n": 0, "diff": None, "ci": (None, None), "p": None, "b": 0, "c": 0}
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson(a + b, n)
    l2, u2 = wilson(a + c, n)
    den = (a + b) * (c + d) * (a + c) * (b + d)
    cross = a * d - b * c
    # Newcombe's correlation term: a positive product difference is shrunk by n/2 (and floored at 0)
    cross = cross - n / 2 if cross > n / 2 else (cross if cross < 0 else 0.0)
    phi = cross / math.sqrt(den) if den > 0 else 0.0
    delta = p1 - p2
    lo = delta - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    hi = delta + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return {"n": n, "diff": 100 * delta, "ci": (100 * max(-1.0, lo), 100 * min(1.0, hi)),
            "p": mcnemar_exact(b, c), "b": b, "c": c}


def compare(rows: list[dict], reference: list[dict], key=pair_key) -> dict:
    """paired_difference of ``rows`` against ``reference`` over the trials both have (matched by ``key``)."""
    ref = {key(r): bool(r["success"]) for r in reference}
    pairs = [(bool(r["success"]), ref[key(r)]) for r in rows if key(r) in ref]
    return paired_difference([u for u, _ in pairs], [v for _, v in pairs])


def comparisons(rows: list[dict], references: dict[str, list[dict]], group: str = "method") -> dict:
    """{group value: {reference name: paired_difference}}; a group is not compared with itself."""
    by = collections.defaultdict(list)
    for r in rows:
        by[r[group]].append(r)
    out = {}
    for g, rs in by.items():
        out[g] = {name: compare(rs, ref) for name, ref in references.items()
                  if ref and not (group == "method" and g == name)}
    return out


def _fmt_cmp(c: dict | None) -> str:
    if not c or not c["n"]:
        return "–"
    lo, hi = c["ci"]
    p = c["p"]
    ps = f"{p:.3f}" if p >= 0.001 else f"{p:.1e}"
    return f"{c['diff']:+.0f} [{lo:+.0f}, {hi:+.0f}] p={ps} (n={c['n']})"


def comparison_note(references, training_seeds: int = 1) -> str:
    names = " and ".join(references)
    if training_seeds > 1:
        seeds = (f"± is the standard error over seeds. LOReL's reward was trained {training_seeds} times: its seed s "
                 "plans with reward training seed s, so for lorel and lorel_sim (and lorel's rephrasings) ± spans "
                 "trainings; every other model was trained once, and its seeds are start-state streams only.")
    elif training_seeds == 1:
        seeds = "± is the standard error over evaluation seeds of one trained model, not over trainings."
    else:  # no LOReL reward in the run (Random, the oracle, pixel_sim, a policy trained once)
        seeds = ("± is the standard error over evaluation seeds, start-state streams only: no model here was "
                 "trained more than once.")
    return (f"Δ vs {names}: paired difference in success points over the trials both ran from the same start "
            f"states (task, seed, trial), 95 % Newcombe score interval, exact McNemar p; n = pairs. {seeds}")


def _sem(x) -> float | None:
    """Standard error over seeds; None with one seed (no spread to report)."""
    x = np.asarray(x, float)
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else None


def _fmt(ms) -> str:
    m, s = ms
    return f"{m:.0f} ± {s:.0f}" if s is not None else f"{m:.0f}"


def markdown_main(table: dict, order: list[str], compared: dict | None = None,
                  references: tuple[str, ...] = ("random", "lorel"), training_seeds: int = 1) -> str:
    tasks = TASK_ORDER
    compared = compared or {}
    head = ("| method | " + " | ".join(TASK_SHORT[t] for t in tasks) + " | average | paper average | trials | "
            + " | ".join(f"Δ vs {r} [95 % CI] p" for r in references) + " |")
    lines = [head, "|" + " --- |" * (len(tasks) + 4 + len(references))]
    for m in order:
        if m not in table:
            continue
        row = table[m]
        cells = [_fmt(row["per_task"][t]) if t in row["per_task"] else "–" for t in tasks]
        paper = PAPER_AVERAGE.get(m)
        vs = [_fmt_cmp(compared.get(m, {}).get(r)) for r in references]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | **{_fmt(row['average'])}** | "
                     f"{paper if paper is not None else '–'} | {row['n']} | " + " | ".join(vs) + " |")
    for m, per in PAPER_PER_TASK.items():
        lines.append(f"| paper: {m} | " + " | ".join(str(v) for v in per) + f" | {PAPER_AVERAGE[m]} | | |"
                     + " |" * len(references))
    return "\n".join(lines) + "\n\n" + comparison_note(references, training_seeds)


def markdown_grouped(table: dict, order: list[str], paper: dict | None = None, paper_cols=("paper",),
                     compared: dict | None = None, references: tuple[str, ...] = ("random", "lorel"),
                     training_seeds: int = 1) -> str:
    compared = compared or {}
    lines = ["| condition | success % (mean ± s.e. over seeds) | " + " | ".join(paper_cols)
             + " | trials | " + " | ".join(f"Δ vs {r} [95 % CI] p" for r in references) + " |",
             "| --- | --- |" + " --- |" * (len(paper_cols) + 1 + len(references))]
    for g in order:
        if g not in table:
            continue
        p = (paper or {}).get(g, ())
        p = p if isinstance(p, tuple) else (p,)
        cells = [str(v) for v in p] + ["–"] * (len(paper_cols) - len(p))
        vs = [_fmt_cmp(compared.get(g, {}).get(r)) for r in references]
        lines.append(f"| {g} | {_fmt(table[g]['average'])} | " + " | ".join(cells) + f" | {table[g]['n']} | "
                     + " | ".join(vs) + " |")
    return "\n".join(lines) + "\n\n" + comparison_note(references, training_seeds)


def bar_chart(table: dict, order: list[str], path: str | Path, title: str, paper: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [m for m in order if m in table]
    means = [table[m]["average"][0] for m in names]
    errs = [table[m]["average"][1] or 0 for m in names]
    fig, ax = plt.subplots(figsize=(max(5, 1.1 * len(names) + 2), 3.6))
    x = np.arange(len(names))
    ax.bar(x - 0.2, means, 0.4, yerr=errs, capsize=3, label="ours", color="#3b6ea8")
    if paper:
        pv = [paper.get(m) if not isinstance(paper.get(m), tuple) else paper[m][0] for m in names]
        ax.bar(x + 0.2, [v if v is not None else 0 for v in pv], 0.4, label="paper", color="#c9c9c9")
    ax.set_xticks(x, names, rotation=25, ha="right")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def per_task_chart(table: dict, order: list[str], path: str | Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [m for m in order if m in table]
    fig, ax = plt.subplots(figsize=(10, 3.8))
    w = 0.8 / max(1, len(names))
    x = np.arange(len(TASK_ORDER))
    for i, m in enumerate(names):
        vals = [table[m]["per_task"].get(t, (0, 0)) for t in TASK_ORDER]
        ax.bar(x + (i - (len(names) - 1) / 2) * w, [v[0] for v in vals], w, yerr=[v[1] or 0 for v in vals], capsize=2,
               label=m)
    ax.set_xticks(x, [TASK_SHORT[t] for t in TASK_ORDER])
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=min(4, len(names)))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_json(obj, path: str | Path) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2))
