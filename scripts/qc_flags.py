"""Measure the label-consistency flag (app.qc) on simulated labels with known corruptions.

A fresh SQLite store gets the episodes of --episodes (simulated, with procedural labels). Every episode whose
procedural label is not "do nothing" gets one "human" label: the procedural label itself, except for a
share --corrupt of them, half swapped with another episode's (different) label and half replaced by generic
text. `app.qc.score_labels` scores them with the reward checkpoint; the flag is then compared with the truth
at several thresholds. Prints precision and recall, writes summary.json and a PNG of both against the
threshold. Use episodes the checkpoint did not train on (e.g. its test split, or another collection seed).

    python scripts/qc_flags.py --episodes EPISODES --checkpoint RUN --out results/qc
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

GENERIC = ["move the object", "do the task", "move something", "robot moves", "pick it up", "push the thing",
           "touch the table", "move the arm"]


def corrupt_labels(truth: dict[int, str], share: float, seed: int) -> tuple[dict[int, str], dict[int, str]]:
    """episode -> label text, and episode -> "swapped" / "generic" for the corrupted ones."""
    rng = np.random.default_rng(seed)
    eps = sorted(truth)
    n_bad = int(round(share * len(eps)))
    bad = [int(e) for e in rng.choice(eps, size=n_bad, replace=False)]
    kinds = {e: ("swapped" if i % 2 == 0 else "generic") for i, e in enumerate(bad)}
    labels = dict(truth)
    for e, kind in kinds.items():
        if kind == "generic":
            labels[e] = GENERIC[int(rng.integers(len(GENERIC)))]
        else:
            donors = [d for d in eps if truth[d] != truth[e]]
            labels[e] = truth[int(rng.choice(donors))]
    return labels, kinds


def precision_recall(flagged: np.ndarray, bad: np.ndarray) -> tuple[float, float]:
    tp = int((flagged & bad).sum())
    prec = tp / max(int(flagged.sum()), 1)
    rec = tp / max(int(bad.sum()), 1)
    return prec, rec


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", required=True, help="folder of simulated .mcap episodes the reward did not train on")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--corrupt", type=float, default=0.2, help="share of labels corrupted")
    p.add_argument("--others", type=int, default=8)
    p.add_argument("--threshold", type=float, default=0.5, help="the stated threshold")
    p.add_argument("--margin", type=float, default=0.3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--limit", type=int, default=0, help="use only the first N episodes (0: all)")
    args = p.parse_args(argv)

    from sqlalchemy import select

    from app.db import Store, upgrade
    from app.ingest import ingest_folder
    from app.models import Annotation, Annotator, LabelScore
    from app.qc import flag_reasons, score_labels
    from app.settings import Settings

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="qc-flags-"))
    try:
        eps_dir = work / "episodes" / "sim"
        eps_dir.mkdir(parents=True)
        files = sorted(Path(args.episodes).glob("*.mcap"))
        if args.limit:
            files = files[:args.limit]
        if not files:
            print(f"{args.episodes}: no .mcap files", file=sys.stderr)
            return 2
        for f in files:
            (eps_dir / f.name).symlink_to(f.resolve())
        settings = Settings(data_dir=work / "data", episodes_root=work / "episodes")
        upgrade(settings.database_url)
        store = Store(settings)
        rep = ingest_folder(store, eps_dir, dataset="sim", procedural_labels=True, progress=False)
        with store.reading() as s:
            truth = {e: t for e, t in s.execute(select(Annotation.episode_id, Annotation.text)
                                                .where(Annotation.source == "procedural"))
                     if t.strip() != "do nothing"}
        labels, kinds = corrupt_labels(truth, args.corrupt, args.seed)
        with store.writing() as s:
            workers = [Annotator(name=f"sim-worker-{i}") for i in range(5)]
            s.add_all(workers)
            s.flush()
            ann_of = {}
            for k, e in enumerate(sorted(labels)):
                a = Annotation(episode_id=e, annotator_id=workers[k % 5].id, text=labels[e], source="human")
                s.add(a)
                s.flush()
                ann_of[a.id] = e
        score = score_labels(store, args.checkpoint, dataset="sim", others=args.others, seed=args.seed)
        with store.reading() as s:
            rows = s.execute(select(LabelScore.annotation_id, LabelScore.own_score, LabelScore.other_max)).all()
        store.dispose()
        bad = np.array([ann_of[a] in kinds for a, _, _ in rows])
        kind = np.array([kinds.get(ann_of[a], "clean") for a, _, _ in rows])
        own = np.array([o for _, o, _ in rows])
        other = np.array([m for _, _, m in rows])

        def measure(t: float, m: float) -> dict:
            flagged = np.array([bool(flag_reasons(o, x, t, m)) for o, x in zip(own, other)])
            prec, rec = precision_recall(flagged, bad)
            per_kind = {k: round(float(flagged[kind == k].mean()), 4) for k in ("swapped", "generic", "clean")
                        if (kind == k).any()}
            return {"threshold": t, "margin": m, "flagged": int(flagged.sum()), "precision": round(prec, 4),
                    "recall": round(rec, 4), "flag_rate_by_kind": per_kind}

        grid = [measure(round(t, 2), args.margin) for t in np.arange(0.05, 0.96, 0.05)]
        own_only = [measure(round(t, 2), 1.0) for t in np.arange(0.05, 0.96, 0.05)]
        stated = measure(args.threshold, args.margin)
        from sklearn.metrics import roc_auc_score

        summary = {"checkpoint": str(args.checkpoint), "model": score.model, "episodes": rep.added,
                   "labels": int(len(rows)), "corrupted": int(bad.sum()), "corrupt_share": args.corrupt,
                   "kinds": {k: int((kind == k).sum()) for k in ("swapped", "generic", "clean")},
                   "others": args.others, "stated": stated,
                   "auc_own_score": round(float(roc_auc_score(bad, -own)), 4),
                   "auc_gap": round(float(roc_auc_score(bad, other - own)), 4),
                   "grid_margin": grid, "grid_own_only": own_only}
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        ts = [g["threshold"] for g in grid]
        ax.plot(ts, [g["precision"] for g in grid], label=f"precision (margin {args.margin})")
        ax.plot(ts, [g["recall"] for g in grid], label=f"recall (margin {args.margin})")
        ax.plot(ts, [g["precision"] for g in own_only], "--", label="precision (own score only)")
        ax.plot(ts, [g["recall"] for g in own_only], "--", label="recall (own score only)")
        ax.axvline(args.threshold, color="grey", lw=0.8)
        ax.set_xlabel("own-score threshold")
        ax.set_ylim(0, 1.02)
        ax.set_title(f"label flag, {int(bad.sum())} of {len(rows)} labels corrupted")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "flag_precision_recall.png", dpi=120)
        print(json.dumps({k: summary[k] for k in ("model", "labels", "corrupted", "kinds", "stated", "auc_own_score",
                                                   "auc_gap")}, indent=2))
        for g in grid:
            print(f"threshold {g['threshold']:.2f} margin {g['margin']:.2f}: flagged {g['flagged']:4d} "
                  f"precision {g['precision']:.3f} recall {g['recall']:.3f}")
        return 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main())
