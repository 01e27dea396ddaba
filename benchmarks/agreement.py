"""The admin's Agreement view at crowd scale: cached label embeddings against embedding every label per call.

A store gets one dataset of --labels / 2 episodes with two human labels each (texts drawn from a
grammar of crowd-like instructions, many of them distinct). Timed in one run, on one store:

  uncached   the first call: every distinct text goes through the transformer (what main did on every
             call of a fresh process; 67 s for 3,774 labels in issue 12)
  store      a fresh process (memory empty): vectors read back from the text_embeddings table
  memory     a repeated call in the same process
  +N new     N new labels since the last call: only those are encoded

    python benchmarks/agreement.py --labels 10000 --threads 1
    python benchmarks/agreement.py --labels 10000 --postgres postgresql+psycopg://lorel:lorel@127.0.0.1:5432/lorel_test
"""

from __future__ import annotations

import argparse
import hashlib
import random
import secrets
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

VERBS = ["open", "close", "push", "pull", "turn", "move", "slide", "shove", "nudge", "twist", "rotate", "grab"]
OBJECTS = ["the drawer", "the faucet", "the white mug", "the black mug", "the handle", "the cup", "the tap",
           "the dark cup", "the drawer handle"]
HOW = ["", " to the left", " to the right", " forward", " backward", " slightly", " all the way", " a little"]
ADVERBS = ["", "quickly ", "slowly ", "carefully ", "gently ", "then "]


def instruction(rng: random.Random) -> str:
    return f"{rng.choice(ADVERBS)}{rng.choice(VERBS)} {rng.choice(OBJECTS)}{rng.choice(HOW)}"


def fill(store, labels: int, seed: int) -> None:
    from app.models import Annotation, Annotator, Dataset, Episode

    rng = random.Random(seed)
    with store.writing() as s:
        ds = Dataset(name="bench")
        a, b = Annotator(name="prolific:bench-a"), Annotator(name="prolific:bench-b")
        s.add_all([ds, a, b])
        s.flush()
        for i in range(labels // 2):
            ep = Episode(dataset_id=ds.id, key=f"ep_{i:06d}", path=f"/nowhere/ep_{i:06d}.mcap", cameras=["front"],
                         num_frames=21, num_steps=20, fps=8.0, frame_height=64, frame_width=64, meta={},
                         content_hash=hashlib.sha256(f"bench-{i}".encode()).hexdigest())
            s.add(ep)
            s.flush()
            s.add_all([Annotation(episode_id=ep.id, annotator_id=a.id, text=instruction(rng), source="human"),
                       Annotation(episode_id=ep.id, annotator_id=b.id, text=instruction(rng), source="human")])


def add_labels(store, n: int, seed: int) -> None:
    from sqlalchemy import select

    from app.models import Annotation, Annotator, Episode

    rng = random.Random(seed)
    with store.writing() as s:
        c = Annotator(name=f"prolific:bench-{seed}")
        s.add(c)
        s.flush()
        for ep in s.scalars(select(Episode.id).order_by(Episode.id).limit(n)):
            s.add(Annotation(episode_id=ep, annotator_id=c.id, text=f"{instruction(rng)} #{seed}", source="human"))


def timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def cpu(fn) -> float:
    """CPU seconds of this process (wall time on a shared machine also counts other processes' turns)."""
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def run(url: str, data_dir: Path, labels: int, repeats: int) -> dict:
    from app import similarity
    from app.db import Store, upgrade
    from app.settings import Settings

    upgrade(url)
    store = Store(Settings(database_url=url, data_dir=data_dir))
    try:
        fill(store, labels, seed=0)
        call = lambda: similarity.episode_agreement(store, limit=50)  # noqa: E731
        similarity._mem.clear()
        enc = similarity.encoder()
        n0 = enc.encoded_count
        t_uncached, rows = timed(call)
        distinct = enc.encoded_count - n0
        t_store = []
        for _ in range(repeats):
            similarity._mem.clear()  # as a new worker process would start
            t_store.append(timed(call)[0])
        t_mem = [timed(call)[0] for _ in range(repeats)]
        cpu_mem = statistics.median(cpu(call) for _ in range(repeats))
        add_labels(store, 10, seed=1)
        t_new, _ = timed(call)
        assert enc.encoded_count - n0 == distinct + 10, "only the new labels may be encoded"
        return dict(labels=labels, distinct=distinct, uncached=t_uncached, store=statistics.median(t_store),
                    memory=statistics.median(t_mem), memory_cpu=cpu_mem, new10=t_new, least=rows[0]["similarity"])
    finally:
        store.dispose()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--labels", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--postgres", help="also run on a fresh database of this PostgreSQL server")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        results["sqlite"] = run(f"sqlite:///{tmp}/bench.db", Path(tmp) / "data", args.labels, args.repeats)
        if args.postgres:
            from sqlalchemy import create_engine, text
            from sqlalchemy.engine import make_url

            base = make_url(args.postgres)
            name = f"lorel_bench_{secrets.token_hex(3)}"
            admin = create_engine(base, isolation_level="AUTOCOMMIT")
            with admin.connect() as c:
                c.execute(text(f'CREATE DATABASE "{name}"'))
            try:
                from app import similarity

                similarity._mem.clear()
                results["postgresql"] = run(base.set(database=name).render_as_string(hide_password=False),
                                            Path(tmp) / "data-pg", args.labels, args.repeats)
            finally:
                with admin.connect() as c:
                    c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
                admin.dispose()
    print(f"{'store':<11} {'labels':>7} {'distinct':>8} {'uncached s':>10} {'store s':>8} {'memory s':>8} "
          f"{'memory cpu s':>12} {'+10 new s':>9} {'uncached/store':>14}")
    for backend, r in results.items():
        print(f"{backend:<11} {r['labels']:>7} {r['distinct']:>8} {r['uncached']:>10.2f} {r['store']:>8.3f} "
              f"{r['memory']:>8.3f} {r['memory_cpu']:>12.3f} {r['new10']:>9.3f} {r['uncached'] / r['store']:>13.0f}x")
    worst = max(max(r["store"], r["memory"]) for r in results.values())
    print(f"target: under 1 s at {args.labels} labels once cached: {'met' if worst < 1 else 'NOT met'} "
          f"(slowest cached call {worst:.3f} s)")


if __name__ == "__main__":
    main()
