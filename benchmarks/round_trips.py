"""What one statement and one transaction cost on the annotators' hot path, apart from what the statements do.

The hot routes run their transactions as app.db.Store.run_write does: an AsyncSession over asyncpg, the route's
sync body in SQLAlchemy's greenlet. This times transactions of 1 to N trivial statements (SELECT 1) on a fresh
PostgreSQL database, counting this process's CPU (the service's side) and the database backend's (from /proc),
and fits CPU = per transaction + k x per statement. A label on PostgreSQL is two such transactions (next task,
submit) and a one-statement read (frame sheet), 11 statements with BEGIN and COMMIT (tests/service/
test_capacity.py): the fit says what a round trip fewer is worth, to compare with benchmarks/load_service.py
--capacity's CPU a label.

    .venv/bin/python benchmarks/round_trips.py
    .venv/bin/python benchmarks/round_trips.py --transactions 4000 --max-statements 6
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks import load_service as L  # noqa: E402


def _pg_cpu(database: str) -> float:
    return sum(L.cpu_seconds(L.postgres_pids(database)).values())


async def measure(url: str, database: str, transactions: int, max_statements: int, rounds: int) -> dict[int, list]:
    from sqlalchemy import literal, select
    from sqlalchemy.ext.asyncio import AsyncSession, create_async_engine

    from app.db import _generic_plans, async_url

    hot = async_url(url)
    engine = create_async_engine(hot, pool_size=1, max_overflow=0, connect_args=_generic_plans(hot))
    stmt = select(literal(1))

    def body(s, k):
        conn = s.connection()
        for _ in range(k):
            conn.execute(stmt).scalar()

    async def transaction(k):
        async with AsyncSession(engine) as s, s.begin():
            await s.run_sync(body, k)

    out: dict[int, list] = {k: [] for k in range(1, max_statements + 1)}
    try:
        for k in out:  # warm: statements prepared, the connection open
            await transaction(k)
        for _ in range(rounds):  # levels alternate, so the machine's drift spreads over all of them
            for k in out:
                pg0, svc0 = _pg_cpu(database), time.process_time()
                for _ in range(transactions):
                    await transaction(k)
                out[k].append((1000 * (time.process_time() - svc0) / transactions,
                               1000 * (_pg_cpu(database) - pg0) / transactions))
    finally:
        await engine.dispose()
    return out


def fit(xs: list[int], ys: list[float]) -> tuple[float, float]:
    """Least squares y = a + b x: (a, b)."""
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    return my - b * mx, b


def on_fresh_database(postgres_url: str, prefix: str, measure, *args):
    """``measure(url, database, *args)`` (a coroutine function) under uvloop, as the service runs, on a PostgreSQL
    database made for it and dropped after."""
    import asyncio

    import uvloop

    database, url = L.create_database(postgres_url, prefix=prefix)
    try:
        runner = uvloop.run if hasattr(uvloop, "run") else asyncio.run
        return runner(measure(url, database, *args))
    finally:
        L.drop_database(postgres_url, database)


def medians(res: dict) -> dict:
    """{level: [(service, database) per round]} -> {level: (median service, median database)}."""
    return {k: (statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs))
            for k, runs in res.items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--transactions", type=int, default=2000, help="transactions timed per level and round")
    p.add_argument("--max-statements", type=int, default=5, help="levels: 1 .. this many statements a transaction")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--postgres-url", default=L.DEFAULT_PG)
    args = p.parse_args()
    if args.max_statements < 2:
        p.error("--max-statements must be at least 2 (the fit needs two levels)")
    res = on_fresh_database(args.postgres_url, "lorel_rt", measure, args.transactions, args.max_statements,
                            args.rounds)
    print(f"AsyncSession over asyncpg (app.db's hot routes), SELECT 1 statements, {args.transactions} transactions "
          f"a level, {args.rounds} rounds; CPU a transaction (ms), median over rounds")
    print(f"{'statements':>11}{'service':>10}{'database':>10}{'total':>9}")
    med = medians(res)
    for k, (svc, pg) in med.items():
        print(f"{k:>11}{svc:>10.3f}{pg:>10.3f}{svc + pg:>9.3f}")
    ks = list(med)
    for name, i in (("service", 0), ("database", 1)):
        a, b = fit(ks, [med[k][i] for k in ks])
        print(f"{name:>9}: {a:.3f} ms a transaction (BEGIN, COMMIT, session) + "
              f"{b:.3f} ms a statement")
    a_s, b_s = fit(ks, [med[k][0] for k in ks])
    a_p, b_p = fit(ks, [med[k][1] for k in ks])
    print(f"   a label's shape (2 transactions of 3 statements, 1 autocommit read): about "
          f"{2 * (a_s + a_p) + 6 * (b_s + b_p) + (b_s + b_p):.2f} ms of it is this overhead")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
