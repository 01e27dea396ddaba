"""The store on both backends: migrations, ingest, and the assignment queue (including 50 concurrent annotators)."""

from __future__ import annotations

import datetime as dt
import random
import shutil
import threading
import time
from collections import Counter

import pytest
from sqlalchemy import func, select

from app import queue
from app.models import Annotation, Annotator, Episode
from app.users import add_user

from .conftest import seed


def _user(store, name):
    with store.read() as s:
        return s.scalar(select(Annotator).where(Annotator.name == name))


# --- migrations ----------------------------------------------------------------------------------------------

def test_migrations_round_trip_and_match_models(db_url, tmp_path):
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from app.db import SchemaError, check_schema, downgrade, head_revision, make_engine, upgrade
    from app.main import create_app
    from app.models import Base

    from .conftest import make_settings

    engine = make_engine(db_url)
    try:
        with engine.connect() as c:
            assert compare_metadata(MigrationContext.configure(c, opts={"compare_type": True}), Base.metadata) == []
        downgrade(db_url, "base")
        with pytest.raises(SchemaError, match="lorel db upgrade"):
            check_schema(engine)
        with pytest.raises(SchemaError, match="no lorel schema"):
            create_app(make_settings(db_url, tmp_path))
        assert upgrade(db_url) == head_revision()
        check_schema(engine)
    finally:
        engine.dispose()


def test_old_revision_is_refused(sqlite_url, tmp_path):
    from sqlalchemy import text

    from app.db import SchemaError, make_engine
    from app.main import create_app

    from .conftest import make_settings

    eng = make_engine(sqlite_url)
    with eng.begin() as c:
        c.execute(text("UPDATE alembic_version SET version_num = '0000old'"))
    eng.dispose()
    with pytest.raises(SchemaError, match="revision 0000old, this code needs"):
        create_app(make_settings(sqlite_url, tmp_path))


def test_planner_role_is_stored_and_enforced_by_the_schema(store):
    """The planner role (robot clients) exists in the schema; an unknown role is refused by code and database."""
    from sqlalchemy.exc import IntegrityError

    from app.models import Annotator
    from app.users import UserError

    with store.writing() as s:
        robot, token = add_user(s, "robot-1", "planner")
        assert robot.role == "planner" and token
    with pytest.raises(UserError, match="unknown role 'pilot'"):
        with store.writing() as s:
            add_user(s, "robot-2", "pilot")
    with pytest.raises(IntegrityError):
        with store.writing() as s:
            s.add(Annotator(name="robot-3", role="pilot"))
            s.flush()


# --- ingest --------------------------------------------------------------------------------------------------

def test_ingest_is_idempotent_reports_bad_files_and_loads_procedural_labels(store, small_episode_dir, tmp_path):
    from app.ingest import ingest_folder
    from app.media import cache_path

    folder = tmp_path / "eps"
    shutil.copytree(small_episode_dir, folder)
    good = sorted(folder.glob("*.mcap"))
    data = good[0].read_bytes()
    (folder / "truncated.mcap").write_bytes(data[: len(data) // 2])
    (folder / "garbage.mcap").write_bytes(b"not an mcap file at all")

    rep = ingest_folder(store, folder, dataset="d", progress=False)
    assert (rep.added, rep.already_present) == (len(good), 0)
    assert len(rep.problems) == 2 and all(str(folder) in p for p in rep.problems)
    assert any("truncated.mcap" in p for p in rep.problems) and any("garbage.mcap" in p for p in rep.problems)

    rep2 = ingest_folder(store, folder, dataset="d", progress=False)
    assert (rep2.added, rep2.already_present, rep2.procedural_labels_added) == (0, len(good), 0)
    with store.read() as s:
        eps = s.scalars(select(Episode).order_by(Episode.key)).all()
        assert len(eps) == len(good)
        assert s.scalar(select(func.count(Annotation.id))) == 0
    e = eps[0]
    assert (e.key, e.cameras, e.num_frames, e.num_steps) == (good[0].stem, ["lorel_front"], 21, 20)
    assert (e.frame_width, e.frame_height, e.source) == (64, 64, "sim")
    assert cache_path(store.settings.cache_dir, e.content_hash).is_file()

    # Procedural labels are annotations by the 'procedural' annotator; loading them twice adds nothing.
    rep3 = ingest_folder(store, folder, dataset="d", procedural_labels=True, progress=False)
    assert rep3.procedural_labels_added == len(good)
    assert ingest_folder(store, folder, dataset="d", procedural_labels=True, progress=False).procedural_labels_added == 0
    with store.read() as s:
        rows = s.execute(select(Annotation, Annotator.name, Episode.meta).join(Annotator).join(Episode)).all()
        assert len(rows) == len(good)
        for a, name, meta in rows:
            assert (name, a.source) == ("procedural", "procedural")
            assert a.text == meta["procedural_label"] and a.did_nothing == (a.text == "do nothing")
        assert s.scalar(select(func.sum(Episode.human_labels))) == 0  # procedural labels take no crowd slots

    # The same files in a second dataset: new episodes, same content (the catalogue row is reused, not re-read).
    rep_copy = ingest_folder(store, folder, dataset="copy", progress=False)
    assert rep_copy.added == len(good)
    with store.read() as s:
        by_ds = {}
        for ep in s.scalars(select(Episode)):
            by_ds.setdefault(ep.dataset_id, {})[ep.key] = (ep.content_hash, ep.num_frames, ep.cameras, ep.meta)
    assert len(by_ds) == 2 and by_ds[rep.dataset_id] == by_ds[rep_copy.dataset_id]

    # A changed file under a known name is reported, not silently replaced.
    shutil.copy(good[1], good[0])
    rep4 = ingest_folder(store, folder, dataset="d", progress=False)
    assert any(good[0].name in p and "differs" in p for p in rep4.problems)


# --- queue ---------------------------------------------------------------------------------------------------

def test_queue_fills_every_episode_with_distinct_annotators(seeded):
    store = seeded.store
    users = [_user(store, f"annotator{i}") for i in range(3)]
    got = Counter()
    progress = True
    while progress:
        progress = False
        for u in users:
            with store.writing() as s:
                t = queue.next_task(s, u, target=2, lease_seconds=60)
                if t is None:
                    continue
                again = queue.next_task(s, u, target=2, lease_seconds=60)
                assert again.resumed and again.assignment.id == t.assignment.id  # a reload keeps the same lease
                queue.submit(s, u, t.assignment.id, f"label by {u.name}", target=2, max_chars=1000)
                got[(t.episode.id, u.id)] += 1
                progress = True
    with store.read() as s:
        eps = s.scalars(select(Episode)).all()
        per_ep = Counter(a.episode_id for a in s.scalars(select(Annotation)))
    assert all(per_ep[e.id] == 2 == e.human_labels for e in eps)
    assert max(got.values()) == 1 and len(got) == 2 * len(eps)


def test_lease_expiry_returns_the_episode_and_late_submits(seeded):
    store = seeded.store
    a, b, c = (_user(store, f"annotator{i}") for i in range(3))
    t0 = dt.datetime(2030, 1, 1, tzinfo=dt.timezone.utc)
    lease = 60
    with store.writing() as s:
        ta = queue.next_task(s, a, target=1, lease_seconds=lease, now=t0)
    with store.writing() as s:  # the episode is full while a's lease lives
        tb = queue.next_task(s, b, target=1, lease_seconds=lease, now=t0 + dt.timedelta(seconds=10))
    assert tb.episode.id != ta.episode.id
    later = t0 + dt.timedelta(seconds=lease + 1)
    with store.writing() as s:  # a's lease expired: the episode is back in the pool
        tc = queue.next_task(s, c, target=1, lease_seconds=lease, now=later)
    assert tc.episode.id == ta.episode.id
    with store.writing() as s, pytest.raises(queue.Conflict, match="expired"):
        queue.submit(s, a, ta.assignment.id, "too late", target=1, max_chars=100, now=later)
    with store.writing() as s:
        queue.submit(s, c, tc.assignment.id, "in time", target=1, max_chars=100, now=later)
    # b's lease expired too, but nobody took its episode: a late submit still counts.
    with store.writing() as s:
        ann, created = queue.submit(s, b, tb.assignment.id, "late but welcome", target=1, max_chars=100,
                                    now=t0 + dt.timedelta(seconds=5 * lease))
    assert created
    with store.read() as s:
        texts = sorted(s.scalars(select(Annotation.text)))
    assert texts == ["in time", "late but welcome"]


def test_submit_rules(seeded):
    store = seeded.store
    a, b = _user(store, "annotator0"), _user(store, "annotator1")
    with store.writing() as s:
        t = queue.next_task(s, a, target=2, lease_seconds=60)
    for text, flags, msg in [("", {}, "write what the robot did"), ("   ", {}, "write what the robot did"),
                             ("x" * 1001, {}, "at most 1000"), ("ok", {"did_nothing": True, "cant_tell": True}, "not both"),
                             ("bad\x00byte", {}, "control")]:
        with store.writing() as s, pytest.raises(queue.Invalid, match=msg):
            queue.submit(s, a, t.assignment.id, text, target=2, max_chars=1000, **flags)
    with store.writing() as s, pytest.raises(queue.NotFound, match="no assignment"):
        queue.submit(s, b, t.assignment.id, "not mine", target=2, max_chars=1000)
    with store.writing() as s, pytest.raises(queue.NotFound):
        queue.submit(s, a, 999_999, "nope", target=2, max_chars=1000)
    with store.writing() as s:
        first, created = queue.submit(s, a, t.assignment.id, "open the drawer", target=2, max_chars=1000)
    with store.writing() as s:  # a retry / double click stores nothing new
        again, created2 = queue.submit(s, a, t.assignment.id, "open the drawer", target=2, max_chars=1000)
    assert created and not created2 and again.id == first.id
    with store.writing() as s, pytest.raises(queue.Conflict, match="cannot be changed"):
        queue.submit(s, a, t.assignment.id, "close the drawer", target=2, max_chars=1000)
    with store.writing() as s:  # empty text is fine with a flag
        t2 = queue.next_task(s, a, target=2, lease_seconds=60)
        ann, _ = queue.submit(s, a, t2.assignment.id, "", did_nothing=True, target=2, max_chars=1000)
    with store.read() as s:
        assert s.scalar(select(func.count(Annotation.id))) == 2
        assert s.get(Episode, t.episode.id).human_labels == 1
        p = queue.progress(s, a, target=2)
    assert (p.done, p.available) == (2, 6)  # 8 episodes, 2 of them labelled by a


@pytest.mark.postgres
def test_fifty_concurrent_annotators(db_url, tmp_path, sim_episode_dir):
    """50 threads, each its own connection, lease/submit/abandon/double-submit at once on 48 episodes x 2 labels."""
    from app.db import Store

    from .conftest import make_settings

    store = Store(make_settings(db_url, tmp_path / "data"), pool_size=10, max_overflow=60)
    try:
        sd = seed(store, sim_episode_dir, annotators=0)
        with store.writing() as s:
            users = [add_user(s, f"crowd{i:02d}")[0] for i in range(50)]
        target, lease = 2, 0.4
        acked: list[tuple[int, int, int, str]] = []  # (annotation id, episode, annotator, text) the API confirmed
        errors: list[BaseException] = []
        lock = threading.Lock()
        start = threading.Barrier(len(users))

        def worker(u, rng: random.Random):
            try:
                start.wait()
                idle = 0
                while idle < 3:
                    with store.writing() as s:
                        t = queue.next_task(s, u, target=target, lease_seconds=lease)
                    if t is None:
                        idle += 1
                        time.sleep(lease * 1.5)  # leases of others may expire and free slots
                        continue
                    idle = 0
                    if rng.random() < 0.1:
                        continue  # walks away: the lease must expire and the episode return to the pool
                    time.sleep(rng.uniform(0, 0.02))
                    text = f"{u.name} on {t.episode.id}"
                    for _ in range(2 if rng.random() < 0.2 else 1):  # some double-submit
                        try:
                            with store.writing() as s:
                                ann, _ = queue.submit(s, u, t.assignment.id, text, target=target, max_chars=100)
                            with lock:
                                acked.append((ann.id, t.episode.id, u.id, text))
                        except queue.Conflict as exc:
                            # Only a lease that expired under load and was taken over may be refused; a live
                            # lease always holds a slot.
                            if "expired" not in exc.message:
                                with lock:
                                    errors.append(exc)
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads = [threading.Thread(target=worker, args=(u, random.Random(i))) for i, u in enumerate(users)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(120)
        assert not errors, errors[:3]
        assert not any(th.is_alive() for th in threads)
        with store.read() as s:
            stored = {a.id: a for a in s.scalars(select(Annotation).where(Annotation.source == "human"))}
            eps = s.scalars(select(Episode).where(Episode.dataset_id == sd.dataset_id)).all()
        per_ep = Counter(a.episode_id for a in stored.values())
        pairs = Counter((a.episode_id, a.annotator_id) for a in stored.values())
        assert max(per_ep.values()) <= target, "an episode got more labels than asked"
        assert max(pairs.values()) == 1, "an annotator labelled an episode twice"
        assert all(e.human_labels == per_ep[e.id] for e in eps), "the slot counter drifted"
        for ann_id, ep_id, user_id, text in acked:  # no acknowledged label is lost or changed
            a = stored[ann_id]
            assert (a.episode_id, a.annotator_id, a.text) == (ep_id, user_id, text)
        assert {x[0] for x in acked} == set(stored)
        assert sum(per_ep.values()) == target * len(eps), "abandoned leases did not return to the pool"
    finally:
        store.dispose()
