"""Load on the annotation service: N concurrent annotators doing next-task / fetch video / submit.

Runs the real service (`lorel serve`, a separate process, loopback only) on PostgreSQL and on SQLite,
each for a bounded time, and prints requests/s and p50/p99 latency per endpoint, PostgreSQL / SQLite
ratios, and an integrity check of the store afterwards (no episode over its label target, no annotator
twice on an episode, every acknowledged label stored).

    .venv/bin/python benchmarks/load_service.py --annotators 50 --seconds 20
    .venv/bin/python benchmarks/load_service.py --backend sqlite --seconds 10
    .venv/bin/python benchmarks/load_service.py --capacity 100,300,1000 --think 10 --seconds 30
    .venv/bin/python benchmarks/load_service.py --capacity 150,300,600 --seconds 20 --baseline main  # vs main

Capacity mode: annotators who think (10 s a label by default) rather than hammer: how many one instance
serves with p99 under 100 ms for next, frames and submit, and the server's CPU per label (the service
process and, on PostgreSQL, the database's backends and writers), from /proc. The load generator runs on the
same machine, so its own CPU per label is printed too: each simulated annotator holds one keep-alive connection
(benchmarks/http_client.py, as a browser tab does); `--client httpx` brings back the first client (one shared
httpx pool, about four times the generator's CPU a label), to compare in one run.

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


def prepare(url: str, data_dir: Path, episodes: Path, datasets: int, annotators: int,
            revision: str = "head") -> list[str]:
    from sqlalchemy import insert, select

    from app.db import Store, upgrade
    from app.ingest import ingest_folder
    from app.models import Dataset, Episode
    from app.settings import Settings
    from app.users import add_user

    upgrade(url, revision)
    store = Store(Settings(database_url=url, data_dir=data_dir, episodes_root=episodes))  # the cache is the root
    try:
        first = ingest_folder(store, episodes, dataset="bench000", progress=False)
        # More work than the annotators can finish: copies of the first dataset's rows (the same files), made in
        # SQL because ingesting the folder again would only hash the same files again.
        cols = [c for c in Episode.__table__.columns if c.name not in ("id", "dataset_id")]
        with store.writing() as s:
            for k in range(1, datasets):
                ds = Dataset(name=f"bench{k:03d}", description="")
                s.add(ds)
                s.flush()
                rows = select(ds.id, *cols).where(Episode.dataset_id == first.dataset_id)
                s.execute(insert(Episode).from_select(["dataset_id", *[c.name for c in cols]], rows))
        with store.writing() as s:
            return [add_user(s, f"bench{i:04d}")[1] for i in range(annotators)]
    finally:
        store.dispose()


def integrity(url: str, acked: set[int]) -> dict:
    from sqlalchemy import func, select

    from app.db import make_engine
    from app.models import Annotation, Episode

    # Labels hold slots unless an exclusion freed theirs (migration 0003; before it, every human label did).
    holds_slot = (Annotation.slot_freed.is_(False),) if hasattr(Annotation, "slot_freed") else ()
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
                .where(Annotation.episode_id == Episode.id, Annotation.source == "human",
                       *holds_slot).scalar_subquery())).scalar()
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


# --- capacity: annotators who think ----------------------------------------------------------------------------

def cpu_seconds(pids: list[int]) -> dict[int, float]:
    """utime + stime of each of these processes that still runs (seconds)."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        out[pid] = (int(fields[11]) + int(fields[12])) / tick
    return out


class CpuMeter:
    """CPU used by a changing set of processes (database backends come and go with pooled connections):
    sampled every `every` s, each process counted from its first to its last sample."""

    def __init__(self, pids, every: float = 0.25):
        self.pids, self.every = pids, every
        self.first: dict[int, float] = {}
        self.last: dict[int, float] = {}

    def sample(self) -> None:
        for pid, cpu in cpu_seconds(self.pids()).items():
            self.first.setdefault(pid, cpu)
            self.last[pid] = cpu

    async def run(self, until: float) -> None:
        self.sample()
        while time.perf_counter() < until:
            await asyncio.sleep(self.every)
            self.sample()

    def used(self) -> float:
        return sum(self.last[p] - self.first[p] for p in self.last)


def process_tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except FileNotFoundError:
            pass
    return out


def postgres_pids(database: str) -> list[int]:
    """This database's backends, and the server's WAL writer, checkpointer and background writer (shared with
    other databases on the server, so their CPU is an upper bound of ours)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if cmd.startswith("postgres:") and (f" {database} " in cmd or any(
                k in cmd for k in ("walwriter", "checkpointer", "background writer"))):
            out.append(int(d.name))
    return out


async def thinker(client, token: str, think: float, start: float, until: float, t_measure: float, lat: dict,
                  codes: Counter, acked: set, rng, errors: tuple) -> None:
    """One annotator: next episode, its frames, `think` seconds watching and typing, submit; again.
    `errors`: the client's transport exceptions (counted, then the annotator waits 1 s and goes on)."""
    h = {"Authorization": f"Bearer {token}"}
    await asyncio.sleep(max(0.0, start - time.perf_counter()))
    n = 0

    async def timed(name, coro):
        t0 = time.perf_counter()
        r = await coro
        if t0 >= t_measure:
            lat[name].append(time.perf_counter() - t0)
            codes[(name, r.status_code)] += 1
        return r

    while time.perf_counter() < until:
        try:
            r = await timed("next", client.post("/api/tasks/next", headers=h))
            task = r.json().get("task") if r.status_code == 200 else None
            if task is None:
                await asyncio.sleep(think)
                continue
            await timed("frames", client.get(task["episode"]["frames_url"], headers=h))
            await asyncio.sleep(think * rng.uniform(0.5, 1.5))
            n += 1
            r = await timed("submit", client.post(f"/api/assignments/{task['assignment_id']}/submit", headers=h,
                                                  json={"instruction": f"label {n} by {token[-6:]}"}))
            if r.status_code in (200, 201):
                acked.add(r.json()["annotation"]["id"])
        except errors as exc:
            codes[("transport", type(exc).__name__)] += 1
            await asyncio.sleep(1)


async def capacity_step(base: str, tokens: list[str], think: float, seconds: float, cpu_pids, acked: set,
                        client_kind: str = "raw") -> dict:
    """len(tokens) annotators, started evenly over one think time; measured after that ramp, for `seconds`.

    client_kind "raw": each annotator its own keep-alive connection (benchmarks/http_client.py); "httpx": one
    shared httpx.AsyncClient pool (the first client: 5.6 ms of the generator's CPU a label against 1.4, 30
    annotators on SQLite)."""
    import contextlib
    import random

    import httpx

    from benchmarks.http_client import Connection, HTTPError

    lat: dict[str, list[float]] = defaultdict(list)
    codes: Counter = Counter()
    rng = random.Random(len(tokens))
    async with contextlib.AsyncExitStack() as stack:
        if client_kind == "httpx":
            limits = httpx.Limits(max_connections=len(tokens), max_keepalive_connections=len(tokens))
            shared = await stack.enter_async_context(httpx.AsyncClient(base_url=base, limits=limits, timeout=60))
            clients, errors = [shared] * len(tokens), (httpx.HTTPError,)
        else:
            host, port = base.removeprefix("http://").rsplit(":", 1)
            clients, errors = [Connection(host, int(port)) for _ in tokens], (HTTPError,)
            for c in clients:
                stack.push_async_callback(c.close)
        t0 = time.perf_counter()
        t_measure, until = t0 + think, t0 + think + seconds
        starts = [t0 + think * i / len(tokens) for i in range(len(tokens))]
        tasks = [asyncio.create_task(thinker(c, t, think, st, until, t_measure, lat, codes, acked, rng, errors))
                 for c, t, st in zip(clients, tokens, starts)]
        await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
        meter, service = CpuMeter(cpu_pids), CpuMeter(lambda: cpu_pids(service=True))
        load0 = os.getloadavg()[0]
        gen0 = time.process_time()  # the load generator's own CPU (this process): not the server's
        labels0 = sum(n for (e, c), n in codes.items() if e == "submit" and c in (200, 201))
        await asyncio.gather(meter.run(until), service.run(until))
        labels = sum(n for (e, c), n in codes.items() if e == "submit" and c in (200, 201)) - labels0
        gen_cpu = time.process_time() - gen0
        await asyncio.gather(*tasks)
    return {"annotators": len(tokens), "lat": lat, "codes": codes, "seconds": seconds, "labels": labels,
            "cpu_s": meter.used(), "service_cpu_s": service.used(), "generator_cpu_s": gen_cpu,
            "load": (load0 + os.getloadavg()[0]) / 2}


def run_capacity(name: str, url: str, args, episodes: Path, work: Path, database: str | None,
                 source: Path | None = None) -> list[dict]:
    levels = sorted(args.capacity)
    data_dir, tokens = setup_backend(name, url, args, episodes, work, max(levels), source)
    port = free_port()
    proc = start_server(url, data_dir, port, args.workers, args.profile and f"{args.profile}-{name}.txt", source)
    base = f"http://127.0.0.1:{port}"

    def pids(service: bool = False):
        return process_tree(proc.pid) + (postgres_pids(database) if database and not service else [])

    steps, acked = [], set()
    used = 0
    try:
        for n in levels:
            # Each level brings annotators who have not labelled yet, so no one runs out of episodes to label.
            group = tokens[used:used + n] if used + n <= len(tokens) else tokens[:n]
            used += n
            r = asyncio.run(capacity_step(base, group, args.think, args.seconds, pids, acked, args.client))
            p99 = {ep: pct(r["lat"][ep], .99) for ep in ENDPOINTS}
            per_label = 1000 * r["cpu_s"] / max(1, r["labels"])
            svc_label = 1000 * r["service_cpu_s"] / max(1, r["labels"])
            gen_label = 1000 * r["generator_cpu_s"] / max(1, r["labels"])
            print(f"[{name}] {n:>5} annotators: {r['labels']:>5} labels in {r['seconds']:.0f}s, p99 ms "
                  + " ".join(f"{ep} {p99[ep]:.0f}" for ep in ENDPOINTS)
                  + f", server CPU {per_label:.1f} ms/label (service {svc_label:.1f}; load generator {gen_label:.1f}),"
                  f" load avg {r['load']:.1f}", flush=True)
            steps.append({**r, "p99": p99, "cpu_ms_per_label": per_label, "service_ms_per_label": svc_label,
                          "generator_ms_per_label": gen_label})
    finally:
        stop_server(proc)
    check = integrity(url, acked)
    for st in steps:
        st["check"] = check
    return steps


GOAL_ANNOTATORS, GOAL_CPU_MS = 1000, 10.0  # issue 12: on PostgreSQL; CPU per label on either store


def report_capacity(results: dict[str, list[dict]], args) -> None:
    print(f"\ncapacity: annotators with {args.think:.0f} s think time a label, {args.seconds:.0f} s measured per "
          f"level after a {args.think:.0f} s ramp, {args.workers} service worker(s), loopback, "
          f"{os.cpu_count()} CPU cores, {args.client} client; goal p99 < {args.p99_ms:.0f} ms for next, frames "
          f"and submit\n")
    print(f"{'backend':<18}{'annot.':>7}{'labels/s':>9}{'next p99':>9}{'frames':>8}{'submit':>8}"
          f"{'CPU ms/label':>13}{'service':>8}{'generator':>10}{'load avg':>9}  errors")
    summary = {}
    for name, steps in results.items():
        best = 0
        for st in steps:
            ok = all(st["p99"][ep] < args.p99_ms for ep in ENDPOINTS)
            errs = {f"{e}:{c}": n for (e, c), n in st["codes"].items() if c not in (200, 201)}
            if ok and not errs:
                best = max(best, st["annotators"])
            print(f"{name:<18}{st['annotators']:>7}{st['labels'] / st['seconds']:>9.1f}"
                  f"{st['p99']['next']:>9.1f}{st['p99']['frames']:>8.1f}{st['p99']['submit']:>8.1f}"
                  f"{st['cpu_ms_per_label']:>13.1f}{st['service_ms_per_label']:>8.1f}"
                  f"{st['generator_ms_per_label']:>10.1f}{st['load']:>9.1f}  {errs or '-'}")
        cpu = [st["cpu_ms_per_label"] for st in steps if st["labels"]]
        summary[name] = (best, max(cpu) if cpu else float("nan"), min(cpu) if cpu else float("nan"))
        print(f"{name:<18}served with p99 < {args.p99_ms:.0f} ms: {best} simultaneous annotators (highest level "
              f"tried that met it); integrity {steps[-1]['check'] if steps else '-'}")
        if cpu:
            print(f"{'':<18}server CPU per label (service" + (" + PostgreSQL" if name.startswith("postgresql") else "")
                  + f"): {min(cpu):.1f}-{max(cpu):.1f} ms")
    print("\ngoals (issue 12); CPU per label judged by the worst level:")
    for name, (best, worst, _) in summary.items():
        if name.startswith("postgresql"):
            print(f"  {name:<18} >= {GOAL_ANNOTATORS} annotators at p99 < {args.p99_ms:.0f} ms: "
                  f"{'PASS' if best >= GOAL_ANNOTATORS else 'MISS'} ({best})")
        print(f"  {name:<18} <= {GOAL_CPU_MS:.0f} ms server CPU per label: "
              f"{'PASS' if worst <= GOAL_CPU_MS else 'MISS'} ({worst:.1f} ms)")
    for name in [n for n in summary if "@" in n]:
        now = name.split("@")[0]
        if now in summary:
            (b0, w0, m0), (b1, w1, m1) = summary[name], summary[now]
            print(f"  {now}: this tree vs {name}: CPU per label x{w1 / w0:.2f} (worst level), x{m1 / m0:.2f} (best); "
                  f"annotators served {b0} -> {b1}")


def baseline_tree(ref: str, work: Path) -> Path:
    """The repository at `ref` (a commit, branch or tag), unpacked under work: the service as it was there."""
    out = work / "baseline-src"
    out.mkdir()
    archive = subprocess.run(["git", "-C", str(REPO), "archive", ref], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out


def prepare_with(source: Path, url: str, data_dir: Path, episodes: Path, datasets: int, annotators: int) -> list[str]:
    """prepare() with the baseline's own code (its models and migrations, which may lack this tree's columns), in
    a process of its own."""
    import json

    code = (f"import importlib.util, json, sys\n"
            f"spec = importlib.util.spec_from_file_location('load_service', {str(Path(__file__).resolve())!r})\n"
            f"m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)\n"
            f"sys.path.insert(0, {str(source)!r})  # after the module's own path entry: the baseline's app wins\n"
            f"print(json.dumps(m.prepare({url!r}, m.Path({str(data_dir)!r}), m.Path({str(episodes)!r}), {datasets}, "
            f"{annotators}, m.source_head(m.Path({str(source)!r})))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(source))
    if out.returncode != 0:
        raise RuntimeError(f"preparing the baseline's store failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def source_head(source: Path) -> str:
    """The schema revision the code in `source` needs (the baseline's server refuses any other)."""
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    cfg = Config()
    cfg.set_main_option("script_location", str(source / "migrations"))
    return ScriptDirectory.from_config(cfg).get_current_head()


def start_server(url: str, data_dir: Path, port: int, workers: int, profile: str | None = None,
                 source: Path | None = None) -> subprocess.Popen:
    import httpx

    env = {**os.environ, "LOREL_DATABASE_URL": url, "LOREL_DATA_DIR": str(data_dir), "OMP_NUM_THREADS": "1"}
    if source is not None:  # the baseline's packages come first on the path (same venv, same entry points)
        env["PYTHONPATH"] = os.pathsep.join([str(source), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    # --profile: the service runs under py-spy, sampling whichever thread holds the GIL (Python CPU time, not waits)
    spy = ([str(Path(sys.executable).with_name("py-spy")), "record", "--format", "raw", "--rate", "250",
            "--subprocesses", "--nonblocking", "--gil", "-o", profile, "--"] if profile else [])
    proc = subprocess.Popen([*spy, str(Path(sys.executable).with_name("lorel")), "serve", "--no-upgrade", "--host",
                             "127.0.0.1", "--port", str(port), "--workers", str(workers), "--log-level", "warning"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=bool(profile))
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
    if os.getpgid(proc.pid) == proc.pid:  # py-spy and the service in a group of their own (--profile): Ctrl-C both
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGINT)
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _as_server_admin(server_url: str, sql: str) -> None:
    """Run one statement outside a transaction (CREATE / DROP DATABASE) on the server of ``server_url``."""
    from sqlalchemy import create_engine, text

    admin = create_engine(server_url, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.execute(text(sql))
    finally:
        admin.dispose()


def create_database(server_url: str, prefix: str = "lorel_bench") -> tuple[str, str]:
    """A new, empty database on the server of `server_url` (whose user may CREATE DATABASE): (name, its URL)."""
    from sqlalchemy.engine import make_url

    name = f"{prefix}_{secrets.token_hex(3)}"
    _as_server_admin(server_url, f'CREATE DATABASE "{name}"')
    return name, make_url(server_url).set(database=name).render_as_string(hide_password=False)


def drop_database(server_url: str, name: str) -> None:
    _as_server_admin(server_url, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))] * 1000


def setup_backend(name: str, url: str, args, episodes: Path, work: Path, annotators: int,
                  source: Path | None = None) -> tuple[Path, list[str]]:
    data_dir = work / f"data-{name}"
    data_dir.mkdir()
    # The frame-sheet cache is shared so each backend's ingest decodes the episode files once.
    cache = work / "shared-cache"
    cache.mkdir(exist_ok=True)
    (data_dir / "cache").symlink_to(cache)
    t0 = time.perf_counter()
    if source is None:
        tokens = prepare(url, data_dir, episodes, args.datasets, annotators)
    else:
        tokens = prepare_with(source, url, data_dir, episodes, args.datasets, annotators)
    print(f"[{name}] prepared {args.datasets} datasets x {len(list(episodes.glob('*.mcap')))} episodes, "
          f"{len(tokens)} annotators in {time.perf_counter() - t0:.1f}s", flush=True)
    return data_dir, tokens


def run_backend(name: str, url: str, args, episodes: Path, work: Path, source: Path | None = None) -> dict:
    data_dir, tokens = setup_backend(name, url, args, episodes, work, args.annotators, source)
    port = free_port()
    proc = start_server(url, data_dir, port, args.workers, source=source)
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
    p.add_argument("--capacity", type=lambda v: [int(x) for x in v.split(",")], default=None, metavar="N1,N2,...",
                   help="capacity mode: these numbers of annotators who think --think s a label, one level after "
                        "another; reports p99 per endpoint and server CPU per label")
    p.add_argument("--think", type=float, default=10.0, help="capacity mode: seconds from frames to submit")
    p.add_argument("--p99-ms", type=float, default=100.0)
    p.add_argument("--client", choices=["raw", "httpx"], default="raw",
                   help="capacity mode: the annotators' HTTP client: raw (one keep-alive connection each, "
                        "benchmarks/http_client.py) or httpx (one shared pool, the first client)")
    p.add_argument("--profile", metavar="PREFIX", help="capacity mode: run the service under py-spy and write its "
                                                        "collapsed stacks to PREFIX-<backend>.txt (CPU figures "
                                                        "then include the profiler's cost)")
    p.add_argument("--baseline", metavar="REF", help="run each backend first with the service at this git commit "
                                                     "(e.g. main), then with the working tree's, and compare")
    args = p.parse_args()
    if args.profile and not Path(sys.executable).with_name("py-spy").exists():
        p.error("--profile needs py-spy in this environment: .venv/bin/python -m pip install py-spy")
    if args.capacity:
        need = sum(args.capacity) * (args.seconds + args.think) / args.think * 1.2 / 2  # labels / 2 per episode
        args.datasets = max(args.datasets, int(need / args.episodes) + 1)

    os.environ.setdefault("MUJOCO_GL", "egl")
    from lorel.data.collect import CollectConfig, collect

    episodes = Path(args.episode_cache)
    collect(CollectConfig(out=str(episodes), episodes=args.episodes, seed=90_000, workers=2), progress=False)
    results = {}
    with tempfile.TemporaryDirectory(prefix="lorel-load-") as tmp:
        work = Path(tmp)
        # --baseline: the same run, first with the service as it was at that commit, then with this one.
        variants = [(None, "")]
        if args.baseline:
            variants.insert(0, (baseline_tree(args.baseline, work), f"@{args.baseline}"))
        for source, tag in variants:
            if args.backend in ("both", "postgresql"):
                try:
                    name, pg = create_database(args.postgres_url)
                except Exception as exc:  # noqa: BLE001
                    print(f"PostgreSQL unavailable ({type(exc).__name__}: {str(exc).splitlines()[0]}); skipping it")
                else:
                    try:
                        key = "postgresql" + tag
                        results[key] = (run_capacity(key, pg, args, episodes, work, name, source)
                                        if args.capacity else run_backend(key, pg, args, episodes, work, source))
                    finally:
                        drop_database(args.postgres_url, name)
            if args.backend in ("both", "sqlite"):
                key = "sqlite" + tag
                lite = f"sqlite:///{work / f'lorel{tag}.db'}"
                results[key] = (run_capacity(key, lite, args, episodes, work, None, source) if args.capacity
                                else run_backend(key, lite, args, episodes, work, source))
    if args.capacity:
        report_capacity(results, args)
        checks = {n: steps[-1]["check"] for n, steps in results.items() if steps}
    else:
        report(results, args)
        checks = {n: r["check"] for n, r in results.items()}
    bad = [n for n, c in checks.items()
           if c["max_per_episode"] > 2 or c["duplicate_pairs"] or c["acked_missing"] or c["counter_drift"]]
    if bad:
        print(f"INTEGRITY FAILURE on {bad}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
