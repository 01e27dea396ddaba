"""What a power-loss-safe label costs on SQLite: synchronous=FULL against NORMAL, through the real queue.

Each label is what the annotator flow commits: one transaction that leases an episode (next_task) and
one that stores the label (submit). In WAL mode NORMAL syncs the log only at checkpoints (a process
kill loses nothing, a power cut can lose the last commits); FULL syncs it at every commit. The two
settings run on copies of the same store in alternating blocks, so load from other processes hits
both alike. Run it on the disk the service uses (--dir).

    python benchmarks/sqlite_durability.py --labels 300 --rounds 3 --dir /path/on/the/service/disk
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def prepare(path: Path, episodes: int) -> None:
    from app.db import Store, upgrade
    from app.models import Dataset, Episode
    from app.settings import Settings

    upgrade(f"sqlite:///{path}")
    store = Store(Settings(database_url=f"sqlite:///{path}", data_dir=path.parent / "data"))
    try:
        with store.writing() as s:
            ds = Dataset(name="bench")
            s.add(ds)
            s.flush()
            s.add_all([Episode(dataset_id=ds.id, key=f"ep_{i:06d}", path=f"/nowhere/{i}.mcap", cameras=["front"],
                               num_frames=21, num_steps=20, fps=8.0, frame_height=64, frame_width=64, meta={},
                               content_hash=hashlib.sha256(f"b{i}".encode()).hexdigest()) for i in range(episodes)])
    finally:
        store.dispose()


def block(store, names: list[str], labels: int) -> float:
    """Seconds per label (lease + submit, two commits) for `labels` labels spread over the annotators."""
    from app import queue
    from app.users import add_user

    with store.writing() as s:
        users = [add_user(s, n)[0] for n in names]
    t0 = time.perf_counter()
    for i in range(labels):
        me = users[i % len(users)]
        with store.writing() as s:
            task = queue.next_task(s, me, target=2, lease_seconds=300)
            aid = task.assignment.id
        with store.writing() as s:
            queue.submit(s, me, aid, f"open the drawer {i}", target=2, max_chars=1000)
    return (time.perf_counter() - t0) / labels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--labels", type=int, default=300, help="labels per setting per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--dir", help="folder for the database files (default: a temporary folder)")
    args = ap.parse_args()
    from app.db import Store
    from app.settings import Settings

    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        episodes = args.labels * args.rounds  # two labels each: never runs dry
        per: dict[str, list[float]] = {"NORMAL": [], "FULL": []}
        stores = {}
        for mode in per:
            path = Path(tmp) / f"{mode.lower()}.db"
            prepare(path, episodes)
            stores[mode] = Store(Settings(database_url=f"sqlite:///{path}", data_dir=Path(tmp) / "data",
                                          sqlite_synchronous=mode))
        try:
            for r in range(args.rounds):
                for mode in (("NORMAL", "FULL") if r % 2 == 0 else ("FULL", "NORMAL")):
                    per[mode].append(block(stores[mode], [f"{mode}-{r}-{k}" for k in range(2)], args.labels))
        finally:
            for st in stores.values():
                st.dispose()
    normal, full = statistics.median(per["NORMAL"]), statistics.median(per["FULL"])
    print(f"{'synchronous':<12} {'ms/label':>9} {'labels/s':>9}   (lease + submit, median of {args.rounds} rounds "
          f"of {args.labels})")
    for mode, v in (("NORMAL", normal), ("FULL", full)):
        print(f"{mode:<12} {v * 1000:>9.2f} {1 / v:>9.0f}")
    print(f"FULL costs {(full - normal) * 1000:.2f} ms per label ({full / normal:.2f}x NORMAL)")


if __name__ == "__main__":
    main()
