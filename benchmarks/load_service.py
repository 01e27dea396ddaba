"""Load on the annotation service: N concurrent annotators doing next-task / fetch video / submit.

Runs the real service (`lorel serve`, a separate process, loopback only) on PostgreSQL and on SQLite,
each for a bounded time, and prints requests/s and p50/p99 latency per endpoint, PostgreSQL / SQLite
ratios, and an integrity check of the store afterwards (no episode over its label target, no annotator
twice on an episode, every acknowledged label stored).

    .venv/bin/python benchmarks/load_service.py --annotators 50 --seconds 20
    .venv/bin/python benchmarks/load_service.py --backend sqlite --seconds 10

Episodes: a few simulated episodes (collected once into --episode-cache) are ingested into several
datasets, so there is more work than the annotators can finish in the time given.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
DEFAULT_PG = "postgresql+psycopg://lorel:lorel@127.0.0.1:5432/lorel_test"
ENDPOINTS = ("next", "frames", "submit")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prepare(url: str, data_dir: Path, episodes: Path, datasets: int, annotators: int) -> list[str]:
    from app.db import Store, upgrade
    from app.ingest import ingest_folder
    from app.settings import Settings
    from app.users import add_user

    upgrade(url)
    store = Store(Settings(database_url=url, data_dir=data_dir, episodes_root=episodes))  # the cache is the root
    try:
        for k in range(datasets):
            ingest_folder(store, episodes, dataset=f"bench{k:03d}", progress=False)
        with store.writing() as s:
            return [add_user(s, f"bench{i:03d}")[1] for i in range(annotators)]
    finally:
        store.dispose()


def integrity(url: str, acked: set[int]) -> dict:
    from sqlalchemy import func, select

    from app.db import make_engine
    from app.models import Annotation, Episode

    eng = make_engine(url)
    try:
        with eng.connect() as c:
            per_ep = dict(c.execute(select(Annotation.episode_id, func.count()).group_by(Annotation.episode_id)).all())
            pairs = c.execute(select(func.count()).select_from(
                select(Annotation.episode_id, Annotation.annotator_id).group_by(Annotation.episode_id,
                                                                                 Annotation.annotator_id)
                .having(func.count() > 1).subquery())).scalar()
            ids = set(c.execute(select(Annotation.id)).scalars())
            drift = c.execute(select(func.count()).select_from(Episode).where(
                Episode.human_labels != select(func.count(Annotation.id))
                .where(Annotation.episode_id == Episode.id).scalar_subquery())).scalar()
    finally:
        eng.dispose()
    return {"labels": len(ids), "max_per_episode": max(per_ep.values(), default=0), "duplicate_pairs": pairs,
            "acked_missing": len(acked - ids), "counter_drift": drift}


async def annotator(client, token: str, deadline: float, lat: dict, codes: Counter, acked: set, lock):
    import httpx

    h = {"Authorization": f"Bearer {token}"}
    n = 0
    while time.perf_counter() < deadline:
        try:
            t0 = time.perf_counter()
            r = await client.post("/api/tasks/next", headers=h)
            lat["next"].append(time.perf_counter() - t0)
            codes[("next", r.status_code)] += 1
            task = r.json().get("task") if r.status_code == 200 else None
            if task is None:
                await asyncio.sleep(0.2)
                continue
            t0 = time.perf_counter()
            r = await client.get(task["episode"]["frames_url"], headers=h)
            lat["frames"].append(time.perf_counter() - t0)
            codes[("frames", r.status_code)] += 1
            n += 1
            t0 = time.perf_counter()
            r = await client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h,
                                  json={"instruction": f"label {n} by {token[-6:]}"})
            lat["submit"].append(time.perf_counter() - t0)
            codes[("submit", r.status_code)] += 1
            if r.status_code in (200, 201):
                async with lock:
                    acked.add(r.json()["annotation"]["id"])
        except httpx.HTTPError as exc:
            codes[("transport", type(exc).__name__)] += 1


async def static_baseline(base: str, clients: int, seconds: float) -> tuple[list[float], float]:
    """The same number of clients fetching a small static file: the server + client ceiling right now."""
    import httpx

    lat: list[float] = []
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=60) as client:
        deadline = time.perf_counter() + seconds

        async def one():
            while time.perf_counter() < deadline:
                t0 = time.perf_counter()
                await client.get("/static/favicon.svg")
                lat.append(time.perf_counter() - t0)

        t0 = time.perf_counter()
        await asyncio.gather(*(one() for _ in range(clients)))
        return lat, time.perf_counter() - t0


async def drive(base: str, tokens: list[str], seconds: float) -> tuple[dict, Counter, set, float]:
    import httpx

    lat: dict[str, list[float]] = defaultdict(list)
    codes: Counter = Counter()
    acked: set[int] = set()
    lock = asyncio.Lock()
    limits = httpx.Limits(max_connections=len(tokens), max_keepalive_connections=len(tokens))
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=60) as client:
        t0 = time.perf_counter()
        deadline = t0 + seconds
        await asyncio.gather(*(annotator(client, t, deadline, lat, codes, acked, lock) for t in tokens))
        elapsed = time.perf_counter() - t0
    return lat, codes, acked, elapsed


def start_server(url: str, data_dir: Path, port: int, workers: int) -> subprocess.Popen:
    import httpx

    env = {**os.environ, "LOREL_DATABASE_URL": url, "LOREL_DATA_DIR": str(data_dir), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([str(Path(sys.executable).with_name("lorel")), "serve", "--no-upgrade", "--host",
                             "127.0.0.1", "--port", str(port), "--workers", str(workers), "--log-level", "warning"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    for _ in range(600):
        if proc.poll() is not None:
            raise RuntimeError(f"service exited: {proc.stderr.read()[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/annotate", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("service did not come up")


def stop_server(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))] * 1000


def run_backend(name: str, url: str, args, episodes: Path, work: Path) -> dict:
    data_dir = work / f"data-{name}"
    data_dir.mkdir()
    # The frame-sheet cache is shared so each backend's ingest decodes the episode files once.
    cache = work / "shared-cache"
    cache.mkdir(exist_ok=True)
    (data_dir / "cache").symlink_to(cache)
    t0 = time.perf_counter()
    tokens = prepare(url, data_dir, episodes, args.datasets, args.annotators)
    print(f"[{name}] prepared {args.datasets} datasets x {len(list(episodes.glob('*.mcap')))} episodes, "
          f"{len(tokens)} annotators in {time.perf_counter() - t0:.1f}s", flush=True)
    port = free_port()
    proc = start_server(url, data_dir, port, args.workers)
    base = f"http://127.0.0.1:{port}"
    try:
        static, static_elapsed = asyncio.run(static_baseline(base, args.annotators, min(5.0, args.seconds)))
        load = os.getloadavg()[0]
        lat, codes, acked, elapsed = asyncio.run(drive(base, tokens, args.seconds))
    finally:
        stop_server(proc)
    check = integrity(url, acked)
    return {"lat": lat, "codes": codes, "elapsed": elapsed, "check": check, "static": static,
            "static_rps": len(static) / static_elapsed, "load": load}


def report(results: dict[str, dict], args) -> None:
    print(f"\n{args.annotators} concurrent annotators, {args.seconds:.0f} s per backend, "
          f"{args.workers} service worker(s), loopback; {os.cpu_count()} CPU cores on this machine\n")
    print(f"{'backend':<11}{'endpoint':<9}{'requests':>9}{'req/s':>9}{'p50 ms':>9}{'p99 ms':>9}  status codes")
    for name, r in results.items():
        for ep in ENDPOINTS:
            xs = r["lat"][ep]
            codes = ", ".join(f"{c}x{n}" for (e, c), n in sorted(r["codes"].items(), key=str) if e == ep)
            print(f"{name:<11}{ep:<9}{len(xs):>9}{len(xs) / r['elapsed']:>9.1f}{pct(xs, .5):>9.1f}{pct(xs, .99):>9.1f}"
                  f"  {codes}")
        total = sum(len(r["lat"][ep]) for ep in ENDPOINTS)
        other = {k: v for k, v in r["codes"].items() if k[0] == "transport"}
        print(f"{name:<11}{'all':<9}{total:>9}{total / r['elapsed']:>9.1f}"
              f"{'':>18}  labels/s {len(r['lat']['submit']) / r['elapsed']:.1f}"
              + (f"; transport errors {dict(other)}" if other else ""))
        st = r["static"]
        print(f"{name:<11}{'static':<9}{len(st):>9}{r['static_rps']:>9.1f}{pct(st, .5):>9.1f}{pct(st, .99):>9.1f}"
              f"  baseline: a static file, same clients, just before (1-min load average {r['load']:.1f})")
        print(f"{'':<11}API requests/s = {total / r['elapsed'] / r['static_rps']:.2f} x the static baseline")
        print(f"{'':<11}integrity: {r['check']}")
    if len(results) == 2:
        (a, ra), (b, rb) = results.items()
        print(f"\nratio {a} / {b} (requests/s; p50 latency):")
        for ep in ENDPOINTS:
            qa, qb = len(ra["lat"][ep]) / ra["elapsed"], len(rb["lat"][ep]) / rb["elapsed"]
            pa, pb = statistics.median(ra["lat"][ep] or [0]), statistics.median(rb["lat"][ep] or [1])
            print(f"  {ep:<8} throughput x{qa / max(qb, 1e-9):.2f}   p50 x{pa / max(pb, 1e-9):.2f}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--annotators", type=int, default=50)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--backend", choices=["both", "postgresql", "sqlite"], default="both")
    p.add_argument("--postgres-url", default=os.environ.get("LOREL_TEST_POSTGRES_URL", DEFAULT_PG),
                   help="a server where this user may CREATE DATABASE; a fresh database is made and dropped")
    p.add_argument("--episodes", type=int, default=24, help="simulated episodes to collect (cached)")
    p.add_argument("--datasets", type=int, default=60, help="copies of the episodes, so work does not run out")
    p.add_argument("--workers", type=int, default=1, help="service worker processes")
    p.add_argument("--episode-cache", default=str(REPO / "data" / "bench-episodes"))
    args = p.parse_args()

    os.environ.setdefault("MUJOCO_GL", "egl")
    from lorel.data.collect import CollectConfig, collect

    episodes = Path(args.episode_cache)
    collect(CollectConfig(out=str(episodes), episodes=args.episodes, seed=90_000, workers=2), progress=False)
    results = {}
    with tempfile.TemporaryDirectory(prefix="lorel-load-") as tmp:
        work = Path(tmp)
        if args.backend in ("both", "postgresql"):
            from sqlalchemy import create_engine, text
            from sqlalchemy.engine import make_url

            base = make_url(args.postgres_url)
            name = f"lorel_bench_{secrets.token_hex(3)}"
            admin = create_engine(base, isolation_level="AUTOCOMMIT")
            try:
                with admin.connect() as c:
                    c.execute(text(f'CREATE DATABASE "{name}"'))
            except Exception as exc:  # noqa: BLE001
                print(f"PostgreSQL unavailable ({type(exc).__name__}: {str(exc).splitlines()[0]}); skipping it")
            else:
                try:
                    results["postgresql"] = run_backend(
                        "postgresql", base.set(database=name).render_as_string(hide_password=False), args, episodes,
                        work)
                finally:
                    with admin.connect() as c:
                        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            admin.dispose()
        if args.backend in ("both", "sqlite"):
            results["sqlite"] = run_backend("sqlite", f"sqlite:///{work / 'lorel.db'}", args, episodes, work)
    report(results, args)
    bad = [n for n, r in results.items()
           if r["check"]["max_per_episode"] > 2 or r["check"]["duplicate_pairs"] or r["check"]["acked_missing"]
           or r["check"]["counter_drift"]]
    if bad:
        print(f"INTEGRITY FAILURE on {bad}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
