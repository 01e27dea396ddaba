"""Measure gold-episode scoring (app.gold) with simulated crowd workers going through the real service API.

A fresh SQLite store gets simulated episodes with procedural labels; --gold of them (with a change) become
gold. A crowd study serves gold at --rate and pauses a worker whose mean agreement falls below --pause over at
least --min-gold gold labels. Three kinds of simulated worker each take up to --tasks tasks through
/api/tasks/next and /api/assignments/{id}/submit: "careful" writes a rephrasing of what happened (the
episode's procedural label, reworded), "sloppy" writes another episode's label half the time, "spammer"
writes generic text. Prints per kind: mean gold similarity, share paused, tasks done; writes summary.json
and a PNG of the similarity of each worker.

    python scripts/gold_agreement.py --episodes EPISODES --out results/gold
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

GENERIC = ["move the object", "do the task", "robot moves", "pick it up", "push the thing", "hello",
           "good job", "move the arm", "i dont know", "task done"]
SWAPS = [("move ", ["move ", "push ", "slide "]), ("turn faucet", ["turn faucet", "rotate the faucet", "turn the tap"]),
         ("open drawer", ["open drawer", "open the drawer", "pull the drawer open"]),
         ("close drawer", ["close drawer", "close the drawer", "push the drawer shut"]),
         (" mug", [" mug", " cup"])]


def rephrase(text: str, rng: np.random.Generator) -> str:
    """A careful worker's wording of the procedural label: synonyms, articles, the same meaning."""
    if text.strip() == "do nothing":
        return "the robot did nothing"
    out = text
    for src, choices in SWAPS:
        out = out.replace(src, choices[int(rng.integers(len(choices)))])
    return out.replace(" and ", ", then " if rng.random() < 0.3 else " and ")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--gold", type=int, default=20)
    p.add_argument("--rate", type=float, default=0.25)
    p.add_argument("--pause", type=float, default=0.5)
    p.add_argument("--min-gold", type=int, default=3)
    p.add_argument("--tasks", type=int, default=16)
    p.add_argument("--workers", type=int, default=8, help="of each kind")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from fastapi.testclient import TestClient
    from sqlalchemy import select

    from app.db import Store, upgrade
    from app.gold import add_gold
    from app.ingest import ingest_folder
    from app.main import create_app
    from app.models import Annotation
    from app.settings import Settings
    from app.users import add_user

    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="gold-"))
    try:
        eps_dir = work / "episodes" / "sim"
        eps_dir.mkdir(parents=True)
        for f in sorted(Path(args.episodes).glob("*.mcap")):
            (eps_dir / f.name).symlink_to(f.resolve())
        settings = Settings(data_dir=work / "data", episodes_root=work / "episodes",
                            annotations_per_episode=min(100, 3 * args.workers),  # room for every worker
                            crowd_sessions_burst=10_000)  # every simulated worker signs in from this one address
        upgrade(settings.database_url)
        store = Store(settings)
        rep = ingest_folder(store, eps_dir, dataset="sim", procedural_labels=True, progress=False)
        with store.writing() as s:
            truth = dict(s.execute(select(Annotation.episode_id, Annotation.text)
                                   .where(Annotation.source == "procedural")).all())
            moved = sorted(e for e, t in truth.items() if t != "do nothing")
            gold = sorted(int(e) for e in rng.choice(moved, size=min(args.gold, len(moved)), replace=False))
            add_gold(s, gold, created_by="script")
            _, admin_token = add_user(s, "admin", "admin")
        admin = {"Authorization": f"Bearer {admin_token}"}
        texts = sorted(set(truth.values()))
        results = []
        with TestClient(create_app(settings, store)) as c:
            st = c.post("/api/admin/studies", headers=admin, json={"name": "sim", "dataset_id": rep.dataset_id,
                                                                   "episodes_per_worker": args.tasks}).json()
            c.patch(f"/api/admin/studies/{st['study']['id']}/checks", headers=admin,
                    json={"gold_rate": args.rate, "gold_pause_below": args.pause, "gold_min_labels": args.min_gold})
            for kind in ("careful", "sloppy", "spammer"):
                for w in range(args.workers):
                    wid = f"{kind}{w}"
                    tok = {"Authorization": "Bearer " + c.post("/api/crowd/session", json={
                        "study": st["key"], "worker_id": wid}).json()["token"]}
                    done, paused = 0, False
                    for _ in range(args.tasks):
                        r = c.post("/api/tasks/next", headers=tok)
                        if r.status_code == 403:
                            paused = True
                            break
                        task = r.json()["task"]
                        if task is None:
                            break
                        real = truth[task["episode"]["id"]]
                        if kind == "careful" or (kind == "sloppy" and rng.random() < 0.5):
                            said = rephrase(real, rng)
                        elif kind == "sloppy":
                            said = rephrase(str(rng.choice([t for t in texts if t != real])), rng)
                        else:
                            said = str(rng.choice(GENERIC))
                        body = {"instruction": "", "did_nothing": True} if said == "the robot did nothing" \
                            else {"instruction": said}
                        assert c.post(f"/api/assignments/{task['assignment_id']}/submit", headers=tok,
                                      json=body).status_code == 201
                        done += 1
                    results.append({"worker": wid, "kind": kind, "tasks_done": done, "paused": paused})
            rows = {r["annotator"].split(":", 1)[-1]: r for r in
                    c.get("/api/admin/gold/annotators", headers=admin,
                          params={"study_id": st["study"]["id"]}).json()}
        store.dispose()
        for r in results:
            g = rows.get(r["worker"])
            r["gold_labels"] = g["gold_labels"] if g else 0
            r["mean_similarity"] = g["mean_similarity"] if g else None
        by_kind = {}
        for kind in ("careful", "sloppy", "spammer"):
            rs = [r for r in results if r["kind"] == kind]
            sims = [r["mean_similarity"] for r in rs if r["mean_similarity"] is not None]
            by_kind[kind] = {"workers": len(rs), "paused": sum(r["paused"] for r in rs),
                             "mean_similarity": round(float(np.mean(sims)), 4) if sims else None,
                             "min_similarity": round(float(np.min(sims)), 4) if sims else None,
                             "max_similarity": round(float(np.max(sims)), 4) if sims else None,
                             "mean_tasks_done": round(float(np.mean([r["tasks_done"] for r in rs])), 2),
                             "mean_gold_labels": round(float(np.mean([r["gold_labels"] for r in rs])), 2)}
        summary = {"episodes": rep.added, "gold": len(gold), "rate": args.rate, "pause_below": args.pause,
                   "min_gold": args.min_gold, "tasks": args.tasks, "by_kind": by_kind, "workers": results}
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        for k, kind in enumerate(by_kind):
            ys = [r["mean_similarity"] for r in results if r["kind"] == kind and r["mean_similarity"] is not None]
            ax.scatter(np.full(len(ys), k) + rng.uniform(-0.15, 0.15, len(ys)), ys, label=kind)
        ax.axhline(args.pause, color="grey", lw=0.8, ls="--", label=f"pause below {args.pause}")
        ax.set_xticks(range(len(by_kind)), list(by_kind))
        ax.set_ylabel("mean gold similarity")
        ax.set_title(f"gold agreement per simulated worker (rate {args.rate})")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "gold_agreement.png", dpi=120)
        print(json.dumps(by_kind, indent=2))
        return 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    raise SystemExit(main())
