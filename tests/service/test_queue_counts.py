"""What the queue keeps or derives to save statements, checked against what it stands for, on both stores.

episodes.open_leases / open_leases_end (migration 0006, kept by triggers) against the assignment rows they count,
after every kind of write; the candidate search that reads them, when they are right and when they are wrong;
and submit_with_progress's progress against progress() read afresh (issue 12, capacity).
"""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import delete, func, select, text, update

from app import queue
from app.models import Annotation, Annotator, Assignment, Dataset, Episode
from app.users import add_study, add_user

T0 = dt.datetime(2030, 1, 1, tzinfo=dt.timezone.utc)


def _user(store, name):
    with store.read() as s:
        return s.scalar(select(Annotator).where(Annotator.name == name))


def _counts_right(store) -> list[tuple]:
    """(episode, kept count, kept end, true count, true end) for every episode whose kept counts are wrong."""
    with store.read() as s:
        truth = {e: (n, end) for e, n, end in s.execute(
            select(Assignment.episode_id, func.count(), func.min(Assignment.lease_expires_at))
            .where(Assignment.state == "leased").group_by(Assignment.episode_id))}
        kept = s.execute(select(Episode.id, Episode.open_leases, Episode.open_leases_end)).all()
    return [(e, n, end, *truth.get(e, (0, None))) for e, n, end in kept if (n, end) != truth.get(e, (0, None))]


def test_open_lease_counts_follow_every_writer(seeded):
    store = seeded.store
    a, b, c = (_user(store, f"annotator{i}") for i in range(3))
    assert _counts_right(store) == []
    with store.writing() as s:  # a lease (INSERT)
        ta = queue.next_task(s, a, target=2, lease_seconds=60, now=T0)
    with store.writing() as s:  # a second lease on the same episode (it has room for two)
        tb = queue.next_task(s, b, target=2, lease_seconds=30, now=T0 + dt.timedelta(seconds=1))
    assert tb.episode.id == ta.episode.id
    with store.read() as s:
        ep = s.get(Episode, ta.episode.id)
        assert ep.open_leases == 2 and ep.open_leases_end == T0 + dt.timedelta(seconds=31)
    assert _counts_right(store) == []
    with store.writing() as s:  # a submit ends b's lease (UPDATE of state)
        queue.submit(s, b, tb.assignment.id, "open the drawer", target=2, max_chars=100,
                     now=T0 + dt.timedelta(seconds=2))
    with store.read() as s:
        ep = s.get(Episode, ta.episode.id)
        assert ep.open_leases == 1 and ep.open_leases_end == T0 + dt.timedelta(seconds=60)
    later = T0 + dt.timedelta(seconds=120)  # a's lease expired; its row stays "leased" and is counted
    with store.writing() as s:
        tc = queue.next_task(s, c, target=2, lease_seconds=60, now=later)
    assert tc.episode.id == ta.episode.id  # the expired lease does not hold the slot
    assert _counts_right(store) == []
    with store.writing() as s:  # a takes its old row again (INSERT ... ON CONFLICT DO UPDATE)
        ta2 = queue.next_task(s, a, target=3, lease_seconds=60, now=later)
    assert _counts_right(store) == []
    with store.writing() as s:  # the ORM, as gold leases write them; then a raw UPDATE and a DELETE
        s.add(Assignment(episode_id=ta2.episode.id, annotator_id=seeded.admin_id, state="leased",
                         leased_at=later, lease_expires_at=later - dt.timedelta(seconds=5)))
    assert _counts_right(store) == []
    with store.writing() as s:  # moved to another episode: both are counted again
        elsewhere = s.scalar(select(func.min(Episode.id)).where(Episode.id != ta.episode.id))
        s.execute(update(Assignment).where(Assignment.annotator_id == seeded.admin_id)
                  .values(episode_id=elsewhere, lease_expires_at=later + dt.timedelta(seconds=9)))
    assert _counts_right(store) == []
    with store.writing() as s:
        s.execute(delete(Assignment).where(Assignment.annotator_id == c.id))
    assert _counts_right(store) == []
    with store.writing() as s:  # deleting an episode deletes its assignments with it
        s.execute(delete(Episode).where(Episode.id == ta.episode.id))
    assert _counts_right(store) == []


def test_candidate_search_reads_the_counts_and_a_wrong_count_never_overfills(seeded):
    store = seeded.store
    users = [_user(store, f"annotator{i}") for i in range(3)]
    with store.writing() as s:
        extra = [add_user(s, f"extra{i}")[0] for i in range(6)]
    with store.writing() as s:  # target 1: each lease fills its episode while it lives
        first = [queue.next_task(s, u, target=1, lease_seconds=60, now=T0) for u in users]
    assert len({t.episode.id for t in first}) == 3
    # Counts that say "no lease" on the leased episodes: the search offers them, the lease refuses, the search
    # goes on; nobody gets a full episode.
    with store.writing() as s:
        s.execute(text("UPDATE episodes SET open_leases = 0, open_leases_end = NULL"))
    with store.writing() as s:
        got = [queue.next_task(s, u, target=1, lease_seconds=60, now=T0 + dt.timedelta(seconds=1)) for u in extra]
    taken = [t.episode.id for t in first] + [t.episode.id for t in got if t is not None]
    assert len(taken) == len(set(taken)) == 8  # every episode once, 8 episodes
    with store.read() as s:
        live = s.execute(select(Assignment.episode_id, func.count()).where(Assignment.state == "leased")
                         .group_by(Assignment.episode_id)).all()
    assert all(n == 1 for _, n in live)
    # Right counts again (the triggers recount on the next write of an episode's rows): once the first leases
    # expire their episodes come back, through the row-by-row count the search falls back to.
    with store.writing() as s:
        s.execute(text("UPDATE assignments SET lease_expires_at = lease_expires_at"))
    assert _counts_right(store) == []
    with store.writing() as s:
        late = queue.next_task(s, users[0], target=2, lease_seconds=60, now=T0 + dt.timedelta(seconds=61))
    assert late is not None and late.episode.id in {t.episode.id for t in first}


def _progress_both_ways(store, user, assignment_id, text, *, target, dataset_id=None, study=None, now=None):
    with store.writing() as s:
        ann, created, prog = queue.submit_with_progress(s, user, assignment_id, text, target=target, max_chars=100,
                                                        dataset_id=dataset_id, study=study, now=now)
        fresh = queue.progress(s, user, target=target, dataset_id=dataset_id, study=study)
    return created, prog, fresh


def test_submit_with_progress_equals_progress_read_afresh(seeded):
    store = seeded.store
    a, b = _user(store, "annotator0"), _user(store, "annotator1")
    seen = []
    for target in (2, 1):  # target 1: the label completes its episode
        for who in (a, b):
            with store.writing() as s:
                t = queue.next_task(s, who, target=target, lease_seconds=60)
            created, prog, fresh = _progress_both_ways(store, who, t.assignment.id, f"label {target}", target=target)
            assert created and prog == fresh, (target, who.name, prog, fresh)
            # a repeated submit stores nothing and shows the same progress
            created, prog2, fresh2 = _progress_both_ways(store, who, t.assignment.id, f"label {target}",
                                                         target=target)
            assert not created and prog2 == fresh2 == fresh
            seen.append(prog)
    assert {p.available for p in seen} != {seen[0].available}  # the cases differ
    # In a dataset, and in a study whose lease was made in that study.
    with store.writing() as s:
        other = Dataset(name="other", description="")
        s.add(other)
        s.flush()
        s.execute(update(Episode).where(Episode.id.in_(select(Episode.id).order_by(Episode.id).limit(2)))
                  .values(dataset_id=other.id))
        study, _ = add_study(s, "s1", "prolific", dataset_id=seeded.dataset_id, episodes_per_worker=3)
        s.expunge(study)
    with store.writing() as s:
        t = queue.next_task(s, a, target=2, lease_seconds=60, dataset_id=seeded.dataset_id, study=study)
    created, prog, fresh = _progress_both_ways(store, a, t.assignment.id, "in the study", target=2,
                                               dataset_id=seeded.dataset_id, study=study)
    assert created and prog == fresh and prog.done == 1 and prog.goal == 3
    with store.writing() as s:  # a lease made outside the study, submitted in the study's scope
        t = queue.next_task(s, b, target=2, lease_seconds=60, dataset_id=seeded.dataset_id)
    created, prog, fresh = _progress_both_ways(store, b, t.assignment.id, "outside", target=2,
                                               dataset_id=seeded.dataset_id, study=study)
    assert created and prog == fresh and prog.done == 0
    with store.writing() as s:  # a closed dataset: its episodes need nothing
        s.execute(update(Dataset).where(Dataset.id == seeded.dataset_id).values(open_for_labelling=False))
        t = queue.next_task(s, b, target=3, lease_seconds=60)
    assert t is not None and t.episode.dataset_id == other.id
    created, prog, fresh = _progress_both_ways(store, b, t.assignment.id, "other dataset", target=3)
    assert created and prog == fresh
    with store.read() as s:
        assert s.scalar(select(func.count(Annotation.id))) == 7


def test_first_candidate_read_with_progress_is_the_search_of_next_task(seeded):
    """progress_and_live(order=...) searches as next_task would, in either order and scope; with a live lease it
    finds nothing and locks nothing (PostgreSQL: every episode row can be locked from elsewhere meanwhile)."""
    store = seeded.store
    a, b = _user(store, "annotator0"), _user(store, "annotator1")
    with store.writing() as s:  # some history: a label and a lease by b
        t = queue.next_task(s, b, target=2, lease_seconds=60)
        queue.submit(s, b, t.assignment.id, "open", target=2, max_chars=100)
        queue.next_task(s, b, target=2, lease_seconds=60)
    st = queue._statements(True)
    for order in ("default", "informative"):
        for ds in (None, seeded.dataset_id):
            with store.writing() as s:
                prog, live, cand = queue.progress_and_live(s, a, target=2, dataset_id=ds, order=order)
                which = "candidate_informative" if order == "informative" else "candidate"
                own = s.connection().execute(queue._statements(ds is not None)[which],
                                             {"me": a.id, "now": queue.utcnow(), "target": 2, "ds": ds,
                                              "tried": []}).first()
                assert live is None and cand is not None and tuple(cand) == tuple(own), (order, ds)
                assert prog == queue.progress(s, a, target=2, dataset_id=ds)
    with store.writing() as s:
        task = queue.next_task(s, a, target=2, lease_seconds=60)
    assert task is not None and not task.resumed
    with store.writing() as s:
        prog, live, cand = queue.progress_and_live(s, a, target=2, order="default")
        assert live is not None and live.lease_id == task.assignment.id and cand is None
        if store.engine.dialect.name == "postgresql":
            with store.engine.connect() as other:  # nothing is locked by the search that did not run
                n = len(other.execute(text("SELECT id FROM episodes FOR UPDATE NOWAIT")).all())
                other.rollback()
            assert n == 8
    assert st["with_candidate"]  # the statements exist for both orders and both progress kinds
    assert len(st["with_candidate"]) == 4


@pytest.mark.postgres
def test_submit_in_one_call_keeps_the_need_counts(pg_url, tmp_path, small_episode_dir):
    """PostgreSQL's one-call submit moves the process's kept counts of episodes that need labels as a submit in a
    transaction does, for the count over all datasets and for the episode's own dataset."""
    from app.db import Store

    from .conftest import make_settings, seed

    store = Store(make_settings(pg_url, tmp_path))
    try:
        seeded = seed(store, small_episode_dir)
        a = _user(store, "annotator0")
        with store.writing() as s:  # keep both counts in this process
            for ds in (None, seeded.dataset_id):
                queue.progress(s, a, target=1, dataset_id=ds)
        with store.writing() as s:
            t = queue.next_task(s, a, target=1, lease_seconds=60)
        with store.quick_read() as conn:
            ann, created, prog = queue.submit_in_one_call(conn, _token_hash(seeded.annotator_tokens[0]),
                                                          t.assignment.id, "open", target=1, max_chars=100)
        assert created and ann.text == "open" and prog.done == 1 and prog.available == 7
        with store.reading() as s:  # kept counts, adjusted by the commit, against a fresh count
            kept = [queue.progress(s, a, target=1, dataset_id=ds).available for ds in (None, seeded.dataset_id)]
            fresh = s.scalar(select(func.count(Episode.id)).where(Episode.human_labels < 1))
        assert kept == [fresh, fresh] == [7, 7]
    finally:
        store.dispose()


def _token_hash(token: str) -> str:
    from app.users import hash_token

    return hash_token(token)


def _next_both_ways(store, user, token: str, *, target: int, dataset_id=None):
    """next_task (after progress(), as the route's transaction reads them), rolled back; then PostgreSQL's
    next_in_one_call, committed. Both answers, as (episode row or None, resumed, lease id, progress)."""
    from sqlalchemy.orm import Session

    with store.engine.connect() as c, Session(bind=c) as s:
        prog = queue.progress(s, user, target=target, dataset_id=dataset_id)
        task = queue.next_task(s, user, target=target, lease_seconds=60, dataset_id=dataset_id)
        s.rollback()
    def fields(ep):
        return tuple(getattr(ep, c.name) for c in queue.EPISODE_COLUMNS)

    py = (None, None, None, prog) if task is None else (fields(task.episode), task.resumed, task.assignment.id, prog)
    with store.quick_read() as conn:
        got = queue.next_in_one_call(conn, _token_hash(token), target=target, lease_seconds=60, dataset_id=dataset_id)
    task, prog = got
    pg = (None, None, None, prog) if task is None else (fields(task.episode), task.resumed, task.assignment.id, prog)
    return py, pg, task


@pytest.mark.postgres
def test_next_in_one_call_answers_as_next_task(pg_url, tmp_path, small_episode_dir):
    """PostgreSQL's one-call next (migration 0008) against next_task run just before it on the same store and rolled
    back: the same episode, the same resume, the same progress, step by step through new leases, resumes, dataset
    scope, a label, full episodes, an expired lease of one's own taken again, and wrong kept counts (the retry)."""
    from app.db import Store
    from app.users import issue_token, revoke_tokens

    from .conftest import make_settings, seed

    store = Store(make_settings(pg_url, tmp_path))
    try:
        seeded = seed(store, small_episode_dir)
        users = [_user(store, f"annotator{i}") for i in range(3)]
        tokens = seeded.annotator_tokens
        ds = seeded.dataset_id

        def same(i, *, target=2, dataset_id=None):
            py, pg, task = _next_both_ways(store, users[i], tokens[i], target=target, dataset_id=dataset_id)
            assert py[:2] == pg[:2] and py[3] == pg[3], (i, py, pg)
            if py[1]:  # a resumed lease is the same row
                assert py[2] == pg[2]
            return task

        first = same(0)
        assert first is not None and not first.resumed
        assert first.assignment.lease_expires_at - first.assignment.leased_at == dt.timedelta(seconds=60)
        again = same(0)
        assert again.resumed and again.assignment.id == first.assignment.id
        assert same(0, dataset_id=ds).resumed
        assert same(0, dataset_id=ds + 1000) is None  # a scope with nothing in it: none, the lease elsewhere kept
        b = same(1, dataset_id=ds)  # the same episode: it has room for two (the search within one dataset)
        assert b.episode.id == first.episode.id and not b.resumed
        assert same(2, target=1).episode.id != first.episode.id  # target 1: both leased episodes are full
        with store.quick_read() as conn:
            queue.submit_in_one_call(conn, _token_hash(tokens[0]), first.assignment.id, "open it", target=2,
                                     max_chars=100)
        after = same(0)
        assert after.episode.id != first.episode.id and not after.resumed and after.episode.human_labels == 0
        # an expired lease of one's own, its episode still first in the order: taken again on the same row
        with store.writing() as s:
            s.execute(update(Assignment).where(Assignment.id == after.assignment.id)
                      .values(lease_expires_at=queue.utcnow() - dt.timedelta(seconds=1)))
        retaken = same(0)
        assert retaken.episode.id == after.episode.id and retaken.assignment.id == after.assignment.id
        # kept counts saying "no lease" on every leased episode: the search offers full episodes, the lease
        # refuses them and the search goes on (the function's retry), never over the target
        with store.writing() as s:
            extra = [add_user(s, f"extra{i}") for i in range(4)]
        with store.writing() as s:
            s.execute(text("UPDATE episodes SET open_leases = 0, open_leases_end = NULL"))
        got = []
        for u, tok in extra:
            with store.quick_read() as conn:
                task, _ = queue.next_in_one_call(conn, _token_hash(tok), target=1, lease_seconds=60)
            got.append(task.episode.id)
        with store.read() as s:
            live = dict(s.execute(select(Assignment.episode_id, func.count())
                                  .where(Assignment.state == "leased", Assignment.lease_expires_at > queue.utcnow())
                                  .group_by(Assignment.episode_id)).all())
            labels = dict(s.execute(select(Episode.id, Episode.human_labels)).all())
        assert len(set(got)) == 4 and all(live.get(e, 0) + labels[e] == 1 for e in got), (got, live, labels)
        # tokens: a crowd session's is left to the transaction; revoked, expired, inactive do not sign in
        with store.writing() as s:
            study, _ = add_study(s, "s", "prolific", dataset_id=None, episodes_per_worker=3)
            crowd = issue_token(s, s.get(Annotator, users[1].id), study=study)
            expired = issue_token(s, s.get(Annotator, users[2].id), lifetime=dt.timedelta(seconds=-1))
        with store.quick_read() as conn:
            assert queue.next_in_one_call(conn, _token_hash(crowd), target=2, lease_seconds=60) == \
                queue.NEEDS_TRANSACTION
            assert queue.next_in_one_call(conn, _token_hash(expired), target=2, lease_seconds=60) == \
                queue.SIGN_IN_FAILED
            assert queue.next_in_one_call(conn, _token_hash("lorel_nobody"), target=2, lease_seconds=60) == \
                queue.SIGN_IN_FAILED
        with store.writing() as s:
            revoke_tokens(s, s.get(Annotator, users[1].id))
            s.get(Annotator, users[2].id).active = False
        with store.read() as s:
            before = s.scalar(select(func.count(Assignment.id)))
        with store.quick_read() as conn:
            for i in (1, 2):
                assert queue.next_in_one_call(conn, _token_hash(tokens[i]), target=2, lease_seconds=60) == \
                    queue.SIGN_IN_FAILED
        with store.read() as s:  # nothing leased by the refused calls
            assert s.scalar(select(func.count(Assignment.id))) == before
        # the function's leases went through the triggers: the episodes it leased are counted right again
        assert not {e for e, *_ in _counts_right(store)} & set(got)
    finally:
        store.dispose()
