"""Tables and plots of evaluation trials, with the paper's numbers beside ours."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np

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


def _sem(x) -> float | None:
    """Standard error over seeds; None with one seed (no spread to report)."""
    x = np.asarray(x, float)
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else None


def _fmt(ms) -> str:
    m, s = ms
    return f"{m:.0f} ± {s:.0f}" if s is not None else f"{m:.0f}"


def markdown_main(table: dict, order: list[str]) -> str:
    tasks = TASK_ORDER
    head = "| method | " + " | ".join(TASK_SHORT[t] for t in tasks) + " | average | paper average | trials |"
    lines = [head, "|" + " --- |" * (len(tasks) + 4)]
    for m in order:
        if m not in table:
            continue
        row = table[m]
        cells = [_fmt(row["per_task"][t]) if t in row["per_task"] else "–" for t in tasks]
        paper = PAPER_AVERAGE.get(m)
        lines.append(f"| {m} | " + " | ".join(cells) + f" | **{_fmt(row['average'])}** | "
                     f"{paper if paper is not None else '–'} | {row['n']} |")
    for m, per in PAPER_PER_TASK.items():
        lines.append(f"| paper: {m} | " + " | ".join(str(v) for v in per) + f" | {PAPER_AVERAGE[m]} | | |")
    return "\n".join(lines)


def markdown_grouped(table: dict, order: list[str], paper: dict | None = None, paper_cols=("paper",)) -> str:
    lines = ["| condition | success % (mean ± s.e. over seeds) | " + " | ".join(paper_cols) + " | trials |",
             "| --- | --- |" + " --- |" * len(paper_cols) + " --- |"]
    for g in order:
        if g not in table:
            continue
        p = (paper or {}).get(g, ())
        p = p if isinstance(p, tuple) else (p,)
        cells = [str(v) for v in p] + ["–"] * (len(paper_cols) - len(p))
        lines.append(f"| {g} | {_fmt(table[g]['average'])} | " + " | ".join(cells) + f" | {table[g]['n']} |")
    return "\n".join(lines)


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
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    tmp.replace(path)
