"""The metrics log (metrics.csv) and the learning-curve plot (learning_curve.png) of every training run."""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path
from typing import Sequence

from .atomic import atomic_write_text, save_figure

METRICS, CURVE = "metrics.csv", "learning_curve.png"


class MetricsLog:
    """Rows of one run with a fixed column list, rewritten atomically at each append (the file is small).

    ``load(step)`` keeps the rows up to a checkpoint's step, so a resumed run's log reads like an
    uninterrupted run's.
    """

    def __init__(self, path: str | os.PathLike, fields: Sequence[str]):
        self.path, self.fields = Path(path), list(fields)
        self.rows: list[dict] = []

    def load(self, upto_step: int) -> None:
        if not self.path.is_file():
            self.rows = []
            return
        with open(self.path, newline="") as f:
            self.rows = [r for r in csv.DictReader(f) if int(r["step"]) <= upto_step]
        self._write()

    def append(self, row: dict) -> None:
        self.rows.append({k: row.get(k, "") for k in self.fields})
        self._write()

    def _write(self) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, self.fields, extrasaction="ignore")
        w.writeheader()
        w.writerows({k: r.get(k, "") for k in self.fields} for r in self.rows)
        atomic_write_text(self.path, buf.getvalue())

    def column(self, name: str) -> list[tuple[int, float]]:
        out = []
        for r in self.rows:
            v = r.get(name)
            if v not in (None, ""):
                x = float(v)
                if math.isfinite(x):
                    out.append((int(r["step"]), x))
        return out


def plot_learning_curve(log: MetricsLog, path: str | os.PathLike, title: str,
                        panels: Sequence[tuple[str, Sequence[str]]], *, hlines: dict[str, float] | None = None,
                        hline_panel: int = -1, best_step: int | None = None, log_y: Sequence[int] = ()) -> None:
    """One panel per (y label, columns); validation columns with markers, the best checkpoint as a dotted line,
    reference levels as dashed lines on panel ``hline_panel``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not log.rows:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.6), squeeze=False)
    for i, (ax, (ylabel, cols)) in enumerate(zip(axes[0], panels)):
        for c in cols:
            pts = log.column(c)
            if pts:
                ax.plot(*zip(*pts), "o-" if c.startswith(("val", "test")) else "-", ms=3, lw=1, label=c)
        if best_step:
            ax.axvline(best_step, color="gray", ls=":", lw=1, label=f"best (step {best_step})")
        if i in log_y:
            ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    for (name, y), ls in zip((hlines or {}).items(), ("--", ":", "-.")):
        axes[0][hline_panel].axhline(y, ls=ls, c="gray", lw=1, label=f"{name} ({y:.4g})")
    for ax in axes[0]:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
