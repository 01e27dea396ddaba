"""Server CPU per label at saturation, this tree against a git commit, in alternating rounds.

`load_service.py --capacity` measures what annotators who think see (p99 at a level of simultaneous annotators),
but on a shared machine one run of it moves by 10-20 % with the machine's own speed. This one asks a narrower
question with less noise: C annotators label back to back (next task, frame sheet, submit, again), so the
service runs flat out; it counts the service's CPU and its database backends' CPU (from /proc) per label, and
prints labels/s. The baseline's service (the commit REF, unpacked from git) and this tree's alternate, A B B A
..., each on a fresh database, so a drift of the machine's speed shows as spread rather than as a difference.

    .venv/bin/python benchmarks/label_cpu.py --baseline main --rounds 4
    .venv/bin/python benchmarks/label_cpu.py --baseline 4b34b82 --backend sqlite
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks import load_service as L  # noqa: E402
from benchmarks.http_client import Connection  # noqa: E402


async def label_back_to_back(port: int, tokens: list[str], labels_each: int) -> None:
    conns = [Connection("127.0.0.1", port) for _ in tokens]

    async def one(conn, token):
        h = {"Authorization": f"Bearer {token}"}
        for i in range(labels_each):
            task = (await conn.post("/api/tasks/next", headers=h)).json()["task"]
            if task is None:
                raise RuntimeError("the annotators ran out of episodes: raise --datasets")
            await conn.get(task["episode"]["frames_url"], headers=h)
            r = await conn.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h,
                                json={"instruction": f"label {i} by {token[-6:]}"})
            if r.status_code != 201:
                raise RuntimeError(f"submit answered {r.status_code}: {r.content[:200]!r}")

    try:
        await asyncio.gather(*(one(c, t) for c, t in zip(conns, tokens)))
    finally:
        for c in conns:
            await c.close()


def one_round(args, source: Path | None, work: Path, episodes: Path) -> dict:
    if args.backend == "sqlite":
        database, url = None, f"sqlite:///{work}/{uuid.uuid4().hex[:8]}.db"
    else:
        database, url = L.create_database(args.postgres_url, prefix="lorel_cpu")
    data = work / uuid.uuid4().hex[:8]
    data.mkdir()
    try:
        data_dir, tokens = L.setup_backend("cpu", url, args, episodes, data, args.annotators, source)
        port = L.free_port()
        proc = L.start_server(url, data_dir, port, 1, None, source)
        try:
            asyncio.run(label_back_to_back(port, tokens, 5))  # warm: statements prepared, sheets in memory
            service = lambda: L.process_tree(proc.pid)  # noqa: E731
            everything = lambda: service() + (L.postgres_pids(database) if database else [])  # noqa: E731
            all0, svc0, t0 = L.cpu_seconds(everything()), L.cpu_seconds(service()), time.perf_counter()
            each = args.labels // args.annotators
            asyncio.run(label_back_to_back(port, tokens, each))
            all1, svc1, elapsed = L.cpu_seconds(everything()), L.cpu_seconds(service()), time.perf_counter() - t0
        finally:
            L.stop_server(proc)
    finally:
        if database is not None:
            L.drop_database(args.postgres_url, database)
    n = each * len(tokens)
    used = lambda a, b: sum(b[p] - a[p] for p in b if p in a)  # noqa: E731
    return {"ms_per_label": 1000 * used(all0, all1) / n, "service_ms": 1000 * used(svc0, svc1) / n,
            "labels_per_s": n / elapsed}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, help="git commit, branch or tag to compare with")
    p.add_argument("--rounds", type=int, default=4, help="rounds; each runs both services once")
    p.add_argument("--labels", type=int, default=1200, help="labels measured per run")
    p.add_argument("--annotators", type=int, default=16, help="annotators labelling at once")
    p.add_argument("--backend", choices=("postgresql", "sqlite"), default="postgresql")
    p.add_argument("--postgres-url", default=L.DEFAULT_PG)
    p.add_argument("--datasets", type=int, default=120, help="copies of the episodes, so work does not run out")
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--episode-cache", default=str(REPO / "data" / "bench-episodes"))
    args = p.parse_args()
    if args.labels < args.annotators:
        p.error("--labels must be at least --annotators")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from lorel.data.collect import CollectConfig, collect

    episodes = Path(args.episode_cache)  # collected once, as load_service.py does (resumable: kept ones stay)
    collect(CollectConfig(out=str(episodes), episodes=args.episodes, seed=90_000, workers=2), progress=False)
    with tempfile.TemporaryDirectory(prefix="lorel-label-cpu-") as tmp:
        work = Path(tmp)
        base = L.baseline_tree(args.baseline, work)
        runs: dict[str, list[dict]] = {"baseline": [], "tree": []}
        for r in range(args.rounds):
            order = [("baseline", base), ("tree", None)]
            for name, source in (order if r % 2 == 0 else order[::-1]):
                out = one_round(args, source, work, episodes)
                runs[name].append(out)
                print(f"round {r} {name:<8} {out['ms_per_label']:6.2f} ms/label (service {out['service_ms']:.2f}), "
                      f"{out['labels_per_s']:.0f} labels/s", flush=True)
    print(f"\n{args.backend}, {args.annotators} annotators back to back, {args.labels} labels a run, "
          f"{args.rounds} rounds; tree vs {args.baseline}")
    for name in runs:
        ms = [x["ms_per_label"] for x in runs[name]]
        print(f"  {name:<8} CPU per label median {statistics.median(ms):.2f} ms (range {min(ms):.2f}-{max(ms):.2f}), "
              f"service {statistics.median(x['service_ms'] for x in runs[name]):.2f} ms, "
              f"labels/s median {statistics.median(x['labels_per_s'] for x in runs[name]):.0f}")
    ratios = [t["ms_per_label"] / b["ms_per_label"] for b, t in zip(runs["baseline"], runs["tree"])]
    print(f"  tree / baseline CPU per label by round: {' '.join(f'{x:.2f}' for x in ratios)}; "
          f"median x{statistics.median(ratios):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
