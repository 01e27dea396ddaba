"""What a one-statement read of the hot routes costs through SQLAlchemy's async engine and straight to asyncpg.

next, frames and submit are one read each on PostgreSQL (app.db.Store.run_read). This runs the same statement
both ways on a fresh PostgreSQL database, as run_read does: SQLAlchemy's AUTOCOMMIT connection from the async
engine with the route's sync body in its greenlet (the path before app.rawsql), and app.rawsql.run (a pooled
connection's asyncpg connection, the body in a greenlet). It counts this process's CPU (the service's side) and
the database backend's (from /proc) per read, the two paths alternating in rounds so the machine's drift falls on
both, and prints the ratio.

    .venv/bin/python benchmarks/raw_statement.py
    .venv/bin/python benchmarks/raw_statement.py --reads 5000 --rounds 5
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks import load_service as L  # noqa: E402
from benchmarks.round_trips import medians, on_fresh_database  # noqa: E402

# A statement shaped like the hot reads: bound parameters in, a row of several types out.
SQL = "SELECT CAST(:a AS integer) + 1 AS n, now() AS at, CAST(:b AS text) AS s, CAST('{\"k\": 1}' AS json) AS j"


def _pg_cpu(database: str) -> float:
    return sum(L.cpu_seconds(L.postgres_pids(database)).values())


async def measure(url: str, database: str, reads: int, rounds: int) -> dict[str, list]:
    from sqlalchemy import text
    from sqlalchemy.ext.asyncio import create_async_engine
    from sqlalchemy.util import greenlet_spawn

    from app import rawsql
    from app.db import _generic_plans, async_url

    hot = async_url(url, "asyncpg")
    engine = create_async_engine(hot, pool_size=1, max_overflow=0, connect_args=_generic_plans(hot))
    quick = engine.execution_options(isolation_level="AUTOCOMMIT")
    stmt = text(SQL)

    def body(conn):
        return conn.execute(stmt, {"a": 1, "b": "x"}).one()

    async def through_sqlalchemy():
        async with quick.connect() as conn:
            return await conn.run_sync(body)

    async def straight():
        return await greenlet_spawn(rawsql.run, engine.sync_engine, body, ())

    paths = {"sqlalchemy": through_sqlalchemy, "rawsql": straight}
    a, b = await through_sqlalchemy(), await straight()
    assert (a.n, a.s, a.j) == (b.n, b.s, b.j), (a, b)  # now() differs
    out: dict[str, list] = {k: [] for k in paths}
    try:
        for _ in range(rounds):
            for name, fn in paths.items():
                pg0, svc0 = _pg_cpu(database), time.process_time()
                for _ in range(reads):
                    await fn()
                out[name].append((1e6 * (time.process_time() - svc0) / reads,
                                  1e6 * (_pg_cpu(database) - pg0) / reads))
    finally:
        await engine.dispose()
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reads", type=int, default=3000, help="reads timed per path and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--postgres-url", default=L.DEFAULT_PG)
    args = p.parse_args()
    res = on_fresh_database(args.postgres_url, "lorel_raw", measure, args.reads, args.rounds)
    print(f"one-statement reads as app.db.Store.run_read runs them, {args.reads} a path and round, {args.rounds} "
          f"rounds alternating; CPU a read (us), median over rounds (each round's service figure in brackets)")
    print(f"{'path':>11}{'service':>10}{'database':>10}{'total':>9}")
    med = medians(res)
    for name, (svc, pg) in med.items():
        rounds_ = ", ".join(f"{r[0]:.0f}" for r in res[name])
        print(f"{name:>11}{svc:>10.0f}{pg:>10.0f}{svc + pg:>9.0f}   [{rounds_}]")
    (s0, p0), (s1, p1) = med["sqlalchemy"], med["rawsql"]
    print(f"rawsql / sqlalchemy: service x{s1 / s0:.2f}, service + database x{(s1 + p1) / (s0 + p0):.2f}; "
          f"a label (3 such reads) saves about {3 * (s0 + p0 - s1 - p1) / 1000:.2f} ms of server CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
