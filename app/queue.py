"""The assignment queue: who labels which episode next, under a lease, safely under concurrency.

Invariant: an episode never gets more than ``target`` human annotations, never two from one annotator,
and every annotation the API acknowledged is stored. It holds because every change to an episode's
leases or annotations happens while that episode's row is locked (PostgreSQL ``FOR UPDATE``; the
candidate search uses ``SKIP LOCKED`` so annotators never queue behind each other), and because each
annotator's own operations are serialised on their annotator row. Lock order is always annotator, then
episode, so two transactions cannot deadlock. On SQLite the write transaction is ``BEGIN IMMEDIATE``
(app.db), which serialises all of this; the same code runs on both. Unique constraints on
(episode, annotator) in assignments and annotations back the invariant up. Two exceptions to "the same code": on
PostgreSQL the submit route of a caller without a study calls lorel_submit (migration 0007), which takes the same
locks in the same order and applies submit's rules in one statement (submit_in_one_call), and its next route (in
the default order) calls lorel_next (migration 0008), next_task's sign-in, progress, live lease, candidate search
and lease in one statement (next_in_one_call); a change to those rules or to the candidate search is made in
both.

Slots: an episode's taken slots are its submitted human labels plus live (unexpired) leases of other
annotators. Expired leases simply stop counting, so their episodes go back to the pool without a
sweeper; a late submit on an expired lease is still accepted if the episode has room. To find an episode with
room quickly the candidate search reads counts that the database keeps on each episode row (its leased rows and
their earliest expiry: Episode.open_leases, kept by triggers); the lease itself counts the live leases again,
under the episode's lock, so a count that is off can only cost a retry, never an episode over its target.
Procedural labels (simulation) do not take slots: they are not the crowd's work. An admin's exclusion
gives the label's slot back unless the admin keeps it (``review``): ``episodes.human_labels`` counts the
human labels that hold a slot.

Time: the clock is read after the locks are taken, so lease decisions follow the lock order (reading
it before a lock wait let a lease that expired during the wait count as live; the 50-annotator test
caught that). Service nodes are assumed to have synchronised clocks.
"""

from __future__ import annotations

import datetime as dt
import functools
import itertools
import threading
import time
import unicodedata
from collections import namedtuple
from dataclasses import dataclass

from sqlalchemy import (Integer, String, and_, bindparam, case, cast, event, exists, func, insert, literal, select,
                        true, update)
from sqlalchemy import text as sql_text
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from .models import Annotation, Annotator, Assignment, Dataset, Episode, Review, Study, UTCDateTime, utcnow
from .rawsql import direct
from .textnorm import normalise_text


class QueueError(Exception):
    status_code = 400

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class NotFound(QueueError):
    status_code = 404


class Forbidden(QueueError):
    status_code = 403


class Conflict(QueueError):
    status_code = 409


class Invalid(QueueError):
    status_code = 422


@dataclass
class Lease:
    """An assignment row as the queue hands it out (the annotator's lease on one episode)."""

    id: int
    episode_id: int
    annotator_id: int
    leased_at: dt.datetime
    lease_expires_at: dt.datetime


@dataclass
class Task:
    assignment: Lease
    episode: object  # a row of EPISODE_COLUMNS (fields as attributes: id, key, cameras, ...)
    resumed: bool  # an unexpired lease the annotator already held (page reload, second tab)


# Statements are built once with bind parameters: building SQLAlchemy expressions per call cost more than
# running them (profiled with benchmarks/load_service.py).
_ME, _NOW, _TARGET = bindparam("me"), bindparam("now", type_=UTCDateTime()), bindparam("target")
_UNREAD = object()  # next_task: the live lease was not read yet

# Counts and locks that load no object use table columns (plain Core): the ORM's per-statement work was most of
# their cost (benchmarks/load_service.py --capacity). Statements that load rows to change keep the ORM.
_Ep, _As, _An, _Ds = Episode.__table__.c, Assignment.__table__.c, Annotation.__table__.c, Dataset.__table__.c

_As_t, _Ep_t, _An_t = Assignment.__table__, Episode.__table__, Annotation.__table__
# What the API shows of an episode (app.routes.common.episode_out) and what the queue decides on.
EPISODE_COLUMNS = (_Ep.id, _Ep.dataset_id, _Ep.key, _Ep.cameras, _Ep.num_frames, _Ep.num_steps, _Ep.frame_width,
                   _Ep.frame_height, _Ep.fps, _Ep.meta, _Ep.human_labels)
_LEASE_COLUMNS = (_As.id.label("lease_id"), _As.leased_at.label("lease_leased_at"),
                  _As.lease_expires_at.label("lease_expires_at"))

_LOCK_ANNOTATOR = select(Annotator.__table__.c.id).where(Annotator.__table__.c.id == bindparam("me")).with_for_update()
_LOCK_EPISODE = (select(Episode).where(Episode.id == bindparam("ep")).with_for_update()
                 .execution_options(populate_existing=True))


def _live_leases_of_others(episode_id):
    return (select(func.count(_As.id))
            .where(_As.episode_id == episode_id, _As.annotator_id != _ME, _As.state == "leased",
                   _As.lease_expires_at > _NOW)
            .scalar_subquery())


_LABELLED_BY_ME = exists().where(_An.episode_id == _Ep.id, _An.annotator_id == _ME)
# The live leases of others on an episode as the candidate search needs them, from the counts the database keeps
# on the episode row (app.models.Episode.open_leases, migration 0006): none when it has no leased row; all of them
# while the earliest expiry lies ahead (none is the caller's: a caller with a live lease in the search's scope
# resumes it instead); otherwise (some lease expired) counted row by row as before. A count that is off can only
# offer an episode without room, which the lease refuses (its own count, under the episode's lock).
_LEASES_FOR_SEARCH = case((_Ep.open_leases == 0, 0), (_Ep.open_leases_end > _NOW, _Ep.open_leases),
                          else_=_live_leases_of_others(_Ep.id))
_LIVE_OTHERS = select(_live_leases_of_others(bindparam("ep")))
_LIVE_ALL = select(func.count(_As.id)).where(_As.episode_id == bindparam("ep"), _As.state == "leased",
                                             _As.lease_expires_at > _NOW)
_NEEDS_LABELS = (_Ds.open_for_labelling.is_(True), _Ep.human_labels < _TARGET, ~_LABELLED_BY_ME)


_DONE = select(func.count(_An.id)).where(_An.annotator_id == _ME, _An.source == "human")
_DONE_IN_STUDY = (select(func.count(_An.id)).select_from(Annotation.__table__.join(Assignment.__table__,
                                                                                   _As.id == _An.assignment_id))
                  .where(_An.annotator_id == _ME, _An.source == "human", _As.study_id == bindparam("study")))



@functools.cache
def _statements(by_dataset: bool) -> dict:
    in_ds = (_Ep.dataset_id == bindparam("ds"),) if by_dataset else ()
    # The live lease with its episode's fields, in one statement.
    live = (select(*_LEASE_COLUMNS, *EPISODE_COLUMNS).select_from(_As_t.join(_Ep_t, _Ep.id == _As.episode_id))
            .where(_As.annotator_id == _ME, _As.state == "leased", _As.lease_expires_at > _NOW, *in_ds)
            .order_by(_As.id).limit(1))
    # Finish episodes that already have labels first, so complete pairs appear early; among equals the newest.
    # That order is an index read backwards (app.models), so the search stops at the first episode that fits
    # rather than testing and sorting every one (21 ms a call at 4,800 episodes on PostgreSQL, 2 ms now).
    candidate = (select(*EPISODE_COLUMNS).select_from(_Ep_t.join(Dataset.__table__, _Ds.id == _Ep.dataset_id))
                 .where(*_NEEDS_LABELS, _Ep.human_labels + _LEASES_FOR_SEARCH < _TARGET,
                        _Ep.id.not_in(bindparam("tried", expanding=True)), *in_ds)
                 .order_by(_Ep.human_labels.desc(), _Ep.id.desc()).limit(1)
                 .with_for_update(of=_Ep_t, skip_locked=True))
    # Progress ignores leases: "episodes that still need labels and that you have not labelled", counted as
    # (episodes that need labels) - (my labels on them): exact, since one annotator labels an episode once, and
    # without the per-episode NOT EXISTS that made the count cost as much as the rest of a label.
    needs = (_Ds.open_for_labelling.is_(True), _Ep.human_labels < _TARGET, *in_ds)
    open_eps = Episode.__table__.join(Dataset.__table__, _Ds.id == _Ep.dataset_id)
    need = select(func.count(_Ep.id)).select_from(open_eps).where(*needs)
    mine = (select(func.count(_An.id)).select_from(Annotation.__table__.join(open_eps, _Ep.id == _An.episode_id))
            .where(_An.annotator_id == _ME, *needs).scalar_subquery())
    # Progress in one round trip: labels done (overall, or in a study) and my labels on episodes that need labels.
    progress = select(_DONE.scalar_subquery(), mine)
    progress_in_study = select(_DONE_IN_STUDY.scalar_subquery(), mine)
    # next's first two reads in one round trip: progress, and the live lease (if any) joined onto it, on one row
    # (a lease's columns are NULL when there is none).
    one, live_sq = select(literal(1).label("one")).subquery("one"), live.subquery("live")
    with_live = {name: select(*stmt.selected_columns, *live_sq.c).select_from(one.outerjoin(live_sq, true()))
                 for name, stmt in (("progress_live", progress), ("progress_in_study_live", progress_in_study))}
    from .label_order import prioritised  # the optional "informative" order (app.label_order)

    candidates = {"candidate": candidate, "candidate_informative": prioritised(candidate)}
    # next's first two reads and its candidate search in one round trip (progress_and_live(order=...)): the search
    # runs, and locks an episode, only when there is no live lease (correlate(None): that test reads its own
    # tables, not the search's episode).
    no_live = ~(live.with_only_columns(_As.id).correlate(None).exists())
    with_candidate = {}
    for name, stmt in (("progress_live", progress), ("progress_in_study_live", progress_in_study)):
        for order, cand in candidates.items():
            cand_sq = cand.where(no_live).subquery("cand")
            with_candidate[(name, order)] = (
                select(*stmt.selected_columns, *live_sq.c, *(c.label(f"cand_{c.name}") for c in cand_sq.c))
                .select_from(one.outerjoin(live_sq, true()).outerjoin(cand_sq, true())))
    return {"live": live, **candidates, "progress": progress, "progress_in_study": progress_in_study, "need": need,
            **with_live, "with_candidate": with_candidate}


_EXPIRES = bindparam("expires", type_=UTCDateTime())


@functools.cache
def _lease_if_room(dialect: str):
    """Lease an episode in one statement, if it still has room now that its row is locked (the candidate search
    ran on an older snapshot): a new assignment row, or this annotator's old row of it (an expired lease) taken
    again. Nothing comes back when it has no room, or when that row is submitted (its label was deleted by hand:
    never hand it out again)."""
    room = (select(func.count(_As.id)).where(_As.episode_id == bindparam("ep"), _As.annotator_id != _ME,
                                             _As.state == "leased", _As.lease_expires_at > _NOW)
            .scalar_subquery() + bindparam("labels", type_=Integer()) < _TARGET)
    values = select(cast(bindparam("ep"), Integer), cast(_ME, Integer), literal("leased", String()), _NOW, _EXPIRES,
                    cast(bindparam("study"), Integer), cast(bindparam("ext"), String())).where(room)
    ins = (postgresql.insert if dialect == "postgresql" else sqlite.insert)(_As_t).from_select(
        ["episode_id", "annotator_id", "state", "leased_at", "lease_expires_at", "study_id", "external_assignment_id"],
        values)
    again = {"state": "leased", "leased_at": ins.excluded.leased_at, "lease_expires_at": ins.excluded.lease_expires_at,
             "submitted_at": None, "study_id": ins.excluded.study_id,
             "external_assignment_id": ins.excluded.external_assignment_id}
    return (ins.on_conflict_do_update(index_elements=[_As.episode_id, _As.annotator_id], set_=again,
                                      where=_As.state != "submitted").returning(_As.id))


# Submit reads the assignment (only the caller's), locks its episode and finds the caller's label of it, if any,
# in one statement; then three writes. (The ORM's get, lock, query and flush took twice as many round trips.)
_SUBMIT_ROW = (select(_As.state, _As.episode_id, _As.leased_at, _As.lease_expires_at, _As.study_id, _Ep.human_labels,
                      _Ep.dataset_id, _Ds.open_for_labelling, _An.id.label("ann_id"), _An.text, _An.did_nothing,
                      _An.cant_tell, _An.source, _An.created_at)
               .select_from(_As_t.join(_Ep_t, _Ep.id == _As.episode_id)
                            .join(Dataset.__table__, _Ds.id == _Ep.dataset_id)
                            .outerjoin(_An_t, and_(_An.episode_id == _As.episode_id, _An.annotator_id == _ME)))
               .where(_As.id == bindparam("aid"), _As.annotator_id == _ME)
               .with_for_update(of=_Ep_t))
_INSERT_ANNOTATION = insert(_An_t).values(
    episode_id=bindparam("ep"), annotator_id=_ME, assignment_id=bindparam("aid"), text=bindparam("text"),
    did_nothing=bindparam("did_nothing"), cant_tell=bindparam("cant_tell"), source="human",
    time_spent_ms=bindparam("ms"), created_at=_NOW,
    # given here: SQLAlchemy leaves Python-side column defaults unset in an INSERT that carries WITH statements
    text_norm=bindparam("text_norm"), excluded=False, slot_freed=False).returning(_An.id)
_SUBMITTED = update(_As_t).where(_As.id == bindparam("aid")).values(state="submitted", submitted_at=_NOW)
_ONE_MORE_LABEL = update(_Ep_t).where(_Ep.id == bindparam("ep")).values(human_labels=_Ep.human_labels + 1)
# PostgreSQL does the three writes in one statement (data-modifying WITH); SQLite, in process, needs no such saving.
_STORE_LABEL_PG = _INSERT_ANNOTATION.add_cte(_SUBMITTED.cte("submitted")).add_cte(_ONE_MORE_LABEL.cte("counted"))


@functools.cache
def _submit_row_with_progress(by_dataset: bool, in_study: bool):
    """_SUBMIT_ROW with the caller's progress as it stands before the label (the two counts of progress()), so
    that submit needs no progress statement after its writes: the label's own change to them is known
    (submit_with_progress)."""
    st = _statements(by_dataset)
    counts = st["progress_in_study" if in_study else "progress"].selected_columns
    # correlate(None): the counts read annotations and episodes on their own, not the assignment's joined rows
    return _SUBMIT_ROW.add_columns(*(c.correlate(None).label(f"progress_{i}") for i, c in enumerate(counts)))


def _lock_annotator(s: Session, annotator_id: int) -> None:
    direct(s).execute(_LOCK_ANNOTATOR, {"me": annotator_id})


def _lock_episode(s: Session, episode_id: int) -> Episode | None:
    return s.scalar(_LOCK_EPISODE, {"ep": episode_id})


def next_task(s: Session, annotator: Annotator, *, target: int, lease_seconds: float,
              dataset_id: int | None = None, study: Study | None = None,
              external_assignment_id: str | None = None, now: dt.datetime | None = None,
              locked: bool = False, order: str = "default", live=_UNREAD, candidate=_UNREAD) -> Task | None:
    """The annotator's live lease if any, else a new lease on an episode that still needs labels; None if none.

    ``locked``: the caller has already locked the annotator's row in this transaction (app.deps.authenticate).
    ``order`` "informative": episodes with the highest app.label_order priority first. ``live``: the live lease
    (a row, or None) as progress_and_live read it in this transaction after the lock, when nothing was leased
    since; ``candidate``: the first candidate progress_and_live searched with it (in this ``order``)."""
    fixed = now
    me = annotator.id
    st = _statements(dataset_id is not None)
    conn = direct(s)  # Core statements on the session's connection, sent to the driver (app.rawsql)
    if not locked:
        _lock_annotator(s, me)
    now = fixed or utcnow()  # read the clock after each lock wait, so lease checks follow the lock order
    params = {"me": me, "now": now, "target": target, "ds": dataset_id}
    row = conn.execute(st["live"], params).first() if live is _UNREAD else live
    if row is not None:
        return Task(Lease(row.lease_id, row.id, me, row.lease_leased_at, row.lease_expires_at), row, resumed=True)

    lease_if_room = _lease_if_room(conn.dialect.name)
    tried: list[int] = []
    while True:
        which = "candidate_informative" if order == "informative" else "candidate"
        if candidate is not _UNREAD:  # the first search came with progress_and_live
            ep, candidate = candidate, _UNREAD
        else:
            ep = conn.execute(st[which], {**params, "tried": tried}).first()
        if ep is None:
            return None
        now = fixed or utcnow()
        expires = now + dt.timedelta(seconds=lease_seconds)
        lease_id = conn.execute(lease_if_room, {"ep": ep.id, "me": me, "now": now, "expires": expires,
                                                "labels": ep.human_labels, "target": target,
                                                "study": study.id if study is not None else None,
                                                "ext": external_assignment_id}).scalar()
        if lease_id is None:  # full after all, or labelled by hand-deleted label of ours: try the next one
            tried.append(ep.id)
            continue
        return Task(Lease(lease_id, ep.id, me, now, expires), ep, resumed=False)


def validate_label(text: str, did_nothing: bool, cant_tell: bool, max_chars: int) -> str:
    """The text as typed, if acceptable; raises Invalid with a message for the annotator otherwise."""
    if did_nothing and cant_tell:
        raise Invalid("choose either 'the robot did nothing' or 'I can't tell', not both")
    if len(text) > max_chars:
        raise Invalid(f"the instruction has {len(text)} characters; at most {max_chars} are allowed")
    if not text.strip() and not (did_nothing or cant_tell):
        raise Invalid("write what the robot did as a command, or choose 'the robot did nothing' / 'I can't tell'")
    bad = [c for c in text if unicodedata.category(c) in ("Cc", "Cs", "Cn") and c not in "\t\n\r"]
    if bad:
        raise Invalid(f"the instruction contains control or invalid characters ({ascii(bad[0])})")
    return text


def submit(s: Session, annotator: Annotator, assignment_id: int, text: str, *, did_nothing: bool = False,
           cant_tell: bool = False, target: int, max_chars: int,
           now: dt.datetime | None = None, locked: bool = False) -> tuple[Annotation, bool]:
    """Store the label of an assignment. Returns (annotation, created); a repeated identical submit is a no-op.

    ``locked``: the caller has already locked the annotator's row in this transaction (app.deps.authenticate).
    The annotation comes back detached (in no session)."""
    ann, created, _ = _submit(s, annotator, assignment_id, text, did_nothing, cant_tell, target, max_chars, now,
                              locked, None)
    return ann, created


def submit_with_progress(s: Session, annotator: Annotator, assignment_id: int, text: str, *,
                         did_nothing: bool = False, cant_tell: bool = False, target: int, max_chars: int,
                         dataset_id: int | None = None, study: Study | None = None, now: dt.datetime | None = None,
                         locked: bool = False) -> tuple[Annotation, bool, Progress]:
    """submit(), and the caller's progress() after it, with one statement fewer: the assignment's statement also
    reads the progress counts as they were before the label, and the label's own change to them is added."""
    return _submit(s, annotator, assignment_id, text, did_nothing, cant_tell, target, max_chars, now, locked,
                   (dataset_id, study))


def _submit(s: Session, annotator: Annotator, assignment_id: int, text: str, did_nothing: bool, cant_tell: bool,
            target: int, max_chars: int, now: dt.datetime | None, locked: bool,
            scope: tuple[int | None, Study | None] | None) -> tuple[Annotation, bool, Progress | None]:
    """submit's body; ``scope`` (dataset id, study): also the progress in that scope after the label."""
    text = validate_label(text, did_nothing, cant_tell, max_chars)
    me = annotator.id
    conn = direct(s)
    if not locked:
        _lock_annotator(s, me)
    if scope is None:
        row = conn.execute(_SUBMIT_ROW, {"aid": assignment_id, "me": me}).first()
    else:
        dataset_id, study = scope
        pparams = {"me": me, "target": target, "ds": dataset_id, "study": study.id if study else None}
        row = conn.execute(_submit_row_with_progress(dataset_id is not None, study is not None),
                           {"aid": assignment_id, **pparams}).first()
    if row is None:  # someone else's looks like a missing one: ids reveal nothing
        raise _refusal("not_found", assignment_id)
    ep = row.episode_id
    # The clock is read once both locks are held: whoever held the episode before us has committed, so
    # "my lease is still live" and "others took my slot" cannot both be true.
    now = now or utcnow()
    if row.ann_id is not None:
        if (row.text, row.did_nothing, row.cant_tell) == (text, did_nothing, cant_tell):
            same = Annotation(id=row.ann_id, episode_id=ep, annotator_id=me, text=row.text,
                              did_nothing=row.did_nothing, cant_tell=row.cant_tell, source=row.source,
                              created_at=row.created_at)
            return same, False, _progress_after(s, conn, me, row, target, scope, labelled=False)
        raise _refusal("changed", assignment_id, ep)
    if row.state != "leased":
        raise _refusal("not_leased", assignment_id, ep, row.state)
    if row.lease_expires_at <= now:
        others = conn.execute(_LIVE_OTHERS, {"ep": ep, "me": me, "now": now}).scalar_one()
        if row.human_labels + others >= target:
            raise _refusal("expired_taken", assignment_id, ep)
    if row.human_labels >= target:
        raise _refusal("full", assignment_id, ep, target=target)
    if row.open_for_labelling and row.human_labels + 1 >= target:  # the episode stops needing labels
        _counts_change(s, target, row.dataset_id, -1)
    ms = max(0, int((now - row.leased_at).total_seconds() * 1000))
    params = {"ep": ep, "me": me, "aid": assignment_id, "text": text, "did_nothing": did_nothing,
              "cant_tell": cant_tell, "ms": ms, "now": now, "text_norm": normalise_text(text)}
    if conn.dialect.name == "postgresql":
        ann_id = conn.execute(_STORE_LABEL_PG, params).scalar_one()
    else:
        ann_id = conn.execute(_INSERT_ANNOTATION, params).scalar_one()
        conn.execute(_SUBMITTED, params)
        conn.execute(_ONE_MORE_LABEL, params)
    ann = Annotation(id=ann_id, episode_id=ep, annotator_id=me, assignment_id=assignment_id, text=text,
                     did_nothing=did_nothing, cant_tell=cant_tell, source="human", time_spent_ms=ms, created_at=now)
    return ann, True, _progress_after(s, conn, me, row, target, scope, labelled=True)


# Why a submit is refused, as the two submit paths name it (lorel_submit answers these statuses), and the error the
# annotator gets: one wording for both.
_REFUSALS = {
    "not_found": (NotFound, "no assignment {aid} for you"),
    "changed": (Conflict, "episode {ep} was already labelled by you; a label cannot be changed"),
    "not_leased": (Conflict, "assignment {aid} is {state}; take the next episode"),
    "expired_taken": (Conflict, "your lease on episode {ep} expired and others took its place; please take the next "
                                "episode"),
    "full": (Conflict, "episode {ep} already has its {target} labels"),
}


def _refusal(why: str, aid: int, ep: int | None = None, state: str | None = None, *,
             target: int | None = None) -> QueueError:
    cls, message = _REFUSALS[why]
    return cls(message.format(aid=aid, ep=ep, state=state, target=target))


# PostgreSQL: submit in one statement (migration 0007's lorel_submit), its own transaction. It answers "stored",
# "duplicate", one of _REFUSALS, or one of the two below, which the route handles (401; the usual transaction).
_SUBMIT_CALL = sql_text("SELECT * FROM lorel_submit(:h, :aid, :text, :norm, :did_nothing, :cant_tell, :target, :now)")
SIGN_IN_FAILED, NEEDS_TRANSACTION = "unauthorized", "study"


def submit_in_one_call(conn, token_hash: str, assignment_id: int, text: str, *, did_nothing: bool = False,
                       cant_tell: bool = False, target: int, max_chars: int, now: dt.datetime | None = None):
    """submit_with_progress for a caller without a study, on PostgreSQL, in one statement on an autocommit
    connection: sign-in with the annotator's lock, the assignment with its episode's lock, the checks and the
    writes, in that order inside the function (app.queue.submit's rules; the clock read after both locks).

    Returns (Annotation, created, Progress); or SIGN_IN_FAILED (the token does not sign in: nothing was done),
    or NEEDS_TRANSACTION (a crowd session: run submit_with_progress in a transaction instead); raises the same
    QueueErrors as submit. The label is committed when this returns."""
    text_ = validate_label(text, did_nothing, cant_tell, max_chars)
    started = time.monotonic()
    row = conn.execute(_SUBMIT_CALL, {"h": token_hash, "aid": assignment_id, "text": text_,
                                      "norm": normalise_text(text_), "did_nothing": did_nothing,
                                      "cant_tell": cant_tell, "target": target, "now": now}).one()
    status, ep = row.status, row.episode_id
    if status in (SIGN_IN_FAILED, NEEDS_TRANSACTION):
        return status
    if status in _REFUSALS:
        raise _refusal(status, assignment_id, ep, row.state, target=target)
    if status not in ("stored", "duplicate"):
        raise RuntimeError(f"lorel_submit answered an unknown status {status!r}")
    created = status == "stored"
    if row.closed:  # committed: the kept counts of episodes needing labels move by one (NeedCount)
        NEED.committed(_store_key(conn), started, {(target, row.ep_dataset_id): -1})
    ann = Annotation(id=row.ann_id, episode_id=ep, annotator_id=row.annotator_id, text=row.ann_text,
                     did_nothing=row.ann_did_nothing, cant_tell=row.ann_cant_tell, source=row.ann_source,
                     created_at=row.ann_created_at, time_spent_ms=row.time_spent_ms,
                     assignment_id=assignment_id if created else None)
    params = {"me": row.annotator_id, "target": target, "ds": None}
    return ann, created, _progress({}, conn, _statements(False), params, row.done, row.mine, None)


# PostgreSQL: next task in one statement (migration 0008's lorel_next), its own transaction. It answers "leased"
# (a new or a resumed lease), "none" (nothing needs labels), or one of the two above, which the route handles.
_NEXT_CALL = sql_text("SELECT * FROM lorel_next(:h, :target, :lease_seconds, :ds, :ext, :now)").columns(
    lease_leased_at=UTCDateTime(), lease_expires_at=UTCDateTime())


def next_in_one_call(conn, token_hash: str, *, target: int, lease_seconds: float, dataset_id: int | None = None,
                     external_assignment_id: str | None = None, now: dt.datetime | None = None):
    """next_task with progress_and_live for a caller without a study, in the default order, on PostgreSQL, in
    one statement on an autocommit connection: sign-in with the annotator's lock, progress and the live lease,
    then the candidate search (SKIP LOCKED) and the lease under the episode's lock, retried past an episode that
    turned out full, in that order inside the function (the clock read after each lock).

    Returns (Task or None, Progress) with the Progress as progress() read it before the lease; or SIGN_IN_FAILED
    (nothing was done) or NEEDS_TRANSACTION (a crowd session: run next_task in a transaction instead). The lease
    is committed when this returns."""
    row = conn.execute(_NEXT_CALL, {"h": token_hash, "target": target, "lease_seconds": float(lease_seconds),
                                    "ds": dataset_id, "ext": external_assignment_id, "now": now}).one()
    if row.status in (SIGN_IN_FAILED, NEEDS_TRANSACTION):
        return row.status
    if row.status not in ("leased", "none"):
        raise RuntimeError(f"lorel_next answered an unknown status {row.status!r}")
    params = {"me": row.annotator_id, "target": target, "ds": dataset_id}
    prog = _progress({}, conn, _statements(dataset_id is not None), params, row.done, row.mine, None)
    if row.status == "none":
        return None, prog
    lease = Lease(row.lease_id, row.id, row.annotator_id, row.lease_leased_at, row.lease_expires_at)
    return Task(lease, _Candidate(*(getattr(row, c.name) for c in EPISODE_COLUMNS)), resumed=row.resumed), prog


def _progress_after(s: Session, conn, me: int, row, target: int, scope, *, labelled: bool) -> Progress | None:
    """The progress in ``scope`` from the counts _submit_row_with_progress read before this submit's writes, plus
    the new label when ``labelled``: one more label done (in the study: when its lease was the study's), and one
    more of mine on an episode that needs labels when the episode still needs them with it (open, under the
    target, in the dataset)."""
    if scope is None:
        return None
    dataset_id, study = scope
    done, mine = row.progress_0, row.progress_1
    if labelled:
        done += study is None or row.study_id == study.id
        mine += bool(row.open_for_labelling and row.human_labels + 1 < target
                     and dataset_id in (None, row.dataset_id))
    params = {"me": me, "target": target, "ds": dataset_id}
    return _progress(s.info, conn, _statements(dataset_id is not None), params, done, mine, study)


@dataclass
class ReviewResult:
    changed: int
    unchanged: int
    slots_freed: int  # episodes reopened by this exclusion
    slots_retaken: int  # by this restore


def review(s: Session, ids: list[int], *, action: str, free_slot: bool, admin_id: int, reason: str,
           target: int, now: dt.datetime | None = None) -> ReviewResult:
    """Exclude or restore annotations. An exclusion frees the episode's slot (the queue offers the episode
    again) unless free_slot is false; restoring a label whose slot was freed takes the slot back, and is
    refused when that would put the episode over its target (counting live leases), with nothing changed.

    Locks: the episodes (in id order), then the annotations; the queue takes annotator then episode and never
    an annotation row, so neither can wait on the other in a cycle.
    """
    ids = sorted(set(ids))
    want = action == "exclude"
    ep_ids = sorted(set(s.scalars(select(Annotation.episode_id).where(Annotation.id.in_(ids)))))
    eps = {e: _lock_episode(s, e) for e in ep_ids}
    found = {a.id: a for a in s.scalars(select(Annotation).where(Annotation.id.in_(ids)).with_for_update()
                                        .execution_options(populate_existing=True))}
    missing = [i for i in ids if i not in found]
    if missing:
        raise NotFound(f"no annotations {missing[:10]}; nothing was changed")
    now = now or utcnow()
    todo = [a for a in found.values() if a.excluded != want]
    if not want:
        back: dict[int, int] = {}
        for a in todo:
            if a.slot_freed:
                back[a.episode_id] = back.get(a.episode_id, 0) + 1
        full = [e for e, n in back.items()
                if eps[e].human_labels + s.scalar(_LIVE_ALL, {"ep": e, "now": now}) + n > target]
        if full:
            raise Conflict(f"episodes {full[:10]} were labelled again after the exclusion; restoring would put "
                           f"them over {target} labels (exclude another of their labels first). Nothing was changed")
    _counts_change(s)
    freed = retaken = 0
    for a in todo:
        ep = eps[a.episode_id]
        if want:
            a.excluded = True
            if free_slot and a.source == "human":
                a.slot_freed = True
                ep.human_labels -= 1
                freed += 1
        else:
            a.excluded = False
            if a.slot_freed:
                a.slot_freed = False
                ep.human_labels += 1
                retaken += 1
        s.add(Review(annotation_id=a.id, admin_id=admin_id, action=action, reason=reason, created_at=now))
    s.flush()
    return ReviewResult(changed=len(todo), unchanged=len(ids) - len(todo), slots_freed=freed, slots_retaken=retaken)


@dataclass
class Progress:
    done: int  # this annotator's human labels (in the study, if one)
    goal: int | None  # the study's episodes per worker
    available: int  # episodes this annotator could still be given
    completion_code: str | None  # shown once done >= goal


class NeedCount:
    """How many episodes still need labels, per (store, target, dataset), kept by one process for up to ``ttl``
    seconds. The count reads every episode of the open datasets (2 ms at 3,400 episodes on PostgreSQL, growing
    with the data) and every next and submit showed it, yet it is only the annotator's progress display
    ("available"). So it may lag behind other processes (more workers, an ingest from the CLI) by at most ``ttl``.
    This process's own changes keep it exact: a committed submit moves the kept counts by what it changed (an
    episode that got its last label); a count whose reading may or may not have seen a commit is dropped; any
    other change to episodes or datasets made here (review, the admin's ORM writes) drops them all. Leases and
    assignments never read it."""

    def __init__(self, ttl: float = 1.0):
        self.ttl = ttl
        self._items: dict = {}  # key -> [read_started, value]
        self._lock = threading.Lock()

    def get(self, conn, stmt, params: dict, key, *, mine: dict) -> int:
        """The count as this transaction sees it; ``mine`` is its Session.info (what it changed so far)."""
        now = time.monotonic()
        with self._lock:
            hit = self._items.get(key)
            value = hit[1] if hit is not None and now - hit[0] < self.ttl else None
        if value is not None and not mine.get(_UNKNOWN):
            ds = key[2]
            return value + sum(d for (t, e_ds), d in mine.get(_DELTA, {}).items() if t == key[1] and ds in (None, e_ds))
        value = conn.execute(stmt, params).scalar_one()  # sees this transaction's own writes
        if not mine.get(_CHANGED):  # a count with uncommitted writes in it is not for others
            with self._lock:
                self._items[key] = [now, value]
        return value

    def committed(self, store_key, started: float, deltas: dict | None) -> None:
        """A transaction of this process that changed counts committed; it began committing at ``started``."""
        with self._lock:
            for key in list(self._items):
                read_at = self._items[key][0]
                if deltas is None or read_at >= started:  # unknown change, or a reading that may include it
                    if deltas is None and key[0] != store_key:
                        continue
                    del self._items[key]
                elif key[0] == store_key:
                    self._items[key][1] += sum(d for (t, e_ds), d in deltas.items()
                                               if t == key[1] and key[2] in (None, e_ds))


NEED = NeedCount()
# In Session.info: this transaction changed what NeedCount counts; by how much per (target, dataset), where it
# knows (a submit); or by an amount it does not know (review, ORM writes: the kept counts are dropped).
_CHANGED, _DELTA, _UNKNOWN, _COMMIT_AT = "lorel_need_changed", "lorel_need_delta", "lorel_need_unknown", \
    "lorel_need_commit_at"
_STORE_KEYS = itertools.count()


def _counts_change(s: Session, target: int | None = None, dataset_id: int | None = None,
                   delta: int | None = None) -> None:
    s.info[_CHANGED] = _store_key(s.connection())
    if delta is None:
        s.info[_UNKNOWN] = True
    else:
        d = s.info.setdefault(_DELTA, {})
        d[(target, dataset_id)] = d.get((target, dataset_id), 0) + delta


@event.listens_for(Session, "after_flush")
def _flushed(session: Session, _ctx) -> None:
    if not session.info.get(_UNKNOWN) and any(isinstance(o, (Episode, Dataset))
                                              for o in (*session.new, *session.dirty, *session.deleted)):
        _counts_change(session)


@event.listens_for(Session, "before_commit")
def _committing(session: Session) -> None:
    if _CHANGED in session.info:
        session.info[_COMMIT_AT] = time.monotonic()


@event.listens_for(Session, "after_commit")
def _committed(session: Session) -> None:
    info = session.info
    if _CHANGED in info:
        NEED.committed(info.pop(_CHANGED), info.pop(_COMMIT_AT, 0.0),
                       None if info.pop(_UNKNOWN, None) else info.pop(_DELTA, {}))
    info.pop(_DELTA, None)


@event.listens_for(Session, "after_rollback")
def _rolled_back(session: Session) -> None:
    for k in (_CHANGED, _DELTA, _UNKNOWN, _COMMIT_AT):
        session.info.pop(k, None)


def _store_key(conn) -> int:
    """One key per engine's pool (a Store), never reused: tests and tools open several stores on one URL. A Store's
    async engine (its hot routes on PostgreSQL) counts with its sync engine: one process, one set of counts."""
    pool = conn.engine.pool
    twin = getattr(pool, "lorel_counts_with", None)
    if twin is not None:
        pool = twin.pool
    key = getattr(pool, "_lorel_need_key", None)
    if key is None:
        key = pool._lorel_need_key = next(_STORE_KEYS)
    return key


def progress(s: Session, annotator: Annotator, *, target: int, dataset_id: int | None = None,
             study: Study | None = None) -> Progress:
    st = _statements(dataset_id is not None)
    params = {"me": annotator.id, "target": target, "ds": dataset_id, "study": study.id if study else None}
    conn = direct(s)
    done, mine = conn.execute(st["progress_in_study" if study is not None else "progress"], params).one()
    return _progress(s.info, conn, st, params, done, mine, study)


def progress_and_live(s: Session, annotator: Annotator, *, target: int, dataset_id: int | None = None,
                      study: Study | None = None, order: str | None = None) -> tuple:
    """(progress(), the annotator's live lease as next_task reads it first (its ``live`` argument)), in one
    statement. Call it after the annotator's lock (app.deps.authenticate): the lease read must follow the lock.

    ``order`` ("default" or "informative"): a third item, next_task's first candidate in that order (its
    ``candidate`` argument: a row, or None when none fits), searched by the same statement when there is no
    live lease and then locked (SKIP LOCKED) as next_task's own search would."""
    st = _statements(dataset_id is not None)
    params = {"me": annotator.id, "target": target, "ds": dataset_id, "study": study.id if study else None,
              "now": utcnow()}
    conn = direct(s)
    name = "progress_in_study_live" if study is not None else "progress_live"
    if order is None:
        row = conn.execute(st[name], params).one()
    else:
        which = "candidate_informative" if order == "informative" else "candidate"
        row = conn.execute(st["with_candidate"][(name, which)], {**params, "tried": []}).one()
    out = (_progress(s.info, conn, st, params, row[0], row[1], study), row if row.lease_id is not None else None)
    if order is None:
        return out
    cand = None if row.cand_id is None else _Candidate(*(getattr(row, f"cand_{c.name}") for c in EPISODE_COLUMNS))
    return (*out, cand)


_Candidate = namedtuple("_Candidate", [c.name for c in EPISODE_COLUMNS])  # an episode row, as the search gives it


def _progress(info: dict, conn, st: dict, params: dict, done: int, mine: int, study: Study | None) -> Progress:
    """``info``: the transaction's Session.info (what it changed so far: NeedCount), {} after a commit."""
    target, dataset_id = params["target"], params["ds"]
    need = NEED.get(conn, st["need"], params, (_store_key(conn), target, dataset_id), mine=info)
    goal = study.episodes_per_worker if study is not None else None
    code = study.completion_code if study is not None and done >= goal else None
    return Progress(done=done, goal=goal, available=max(0, need - mine), completion_code=code)


def episode_counts(s: Session, dataset_id: int, target: int) -> dict:
    """Episodes by number of human labels (0, 1, ..., target) and procedural labels, for the admin page."""
    rows = s.execute(select(Episode.human_labels, func.count(Episode.id)).where(Episode.dataset_id == dataset_id)
                     .group_by(Episode.human_labels)).all()
    by = {str(i): 0 for i in range(target + 1)}
    for n, c in rows:
        by[str(min(n, target))] += c
    procedural = s.scalar(select(func.count(Annotation.id)).join(Episode, Episode.id == Annotation.episode_id)
                          .where(Episode.dataset_id == dataset_id, Annotation.source == "procedural"))
    leased = s.scalar(select(func.count(Assignment.id)).join(Episode, Episode.id == Assignment.episode_id)
                      .where(Episode.dataset_id == dataset_id, Assignment.state == "leased",
                             Assignment.lease_expires_at > utcnow()))
    return {"by_human_labels": by, "procedural_labels": procedural, "live_leases": leased,
            "episodes": sum(by.values()), "complete": by[str(target)]}
