"""The assignment queue: who labels which episode next, under a lease, safely under concurrency.

Invariant: an episode never gets more than ``target`` human annotations, never two from one annotator,
and every annotation the API acknowledged is stored. It holds because every change to an episode's
leases or annotations happens while that episode's row is locked (PostgreSQL ``FOR UPDATE``; the
candidate search uses ``SKIP LOCKED`` so annotators never queue behind each other), and because each
annotator's own operations are serialised on their annotator row. Lock order is always annotator, then
episode, so two transactions cannot deadlock. On SQLite the write transaction is ``BEGIN IMMEDIATE``
(app.db), which serialises all of this; the same code runs on both. Unique constraints on
(episode, annotator) in assignments and annotations back the invariant up.

Slots: an episode's taken slots are its submitted human labels plus live (unexpired) leases of other
annotators. Expired leases simply stop counting, so their episodes go back to the pool without a
sweeper; a late submit on an expired lease is still accepted if the episode has room.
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
import unicodedata
from dataclasses import dataclass

from sqlalchemy import bindparam, exists, func, select
from sqlalchemy.orm import Session

from .models import Annotation, Annotator, Assignment, Dataset, Episode, Review, Study, UTCDateTime, utcnow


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
class Task:
    assignment: Assignment
    episode: Episode
    resumed: bool  # an unexpired lease the annotator already held (page reload, second tab)


# Statements are built once with bind parameters: building SQLAlchemy expressions per call cost more than
# running them (profiled with benchmarks/load_service.py).
_ME, _NOW, _TARGET = bindparam("me"), bindparam("now", type_=UTCDateTime()), bindparam("target")

# Counts and locks that load no object use table columns (plain Core): the ORM's per-statement work was most of
# their cost (benchmarks/load_service.py --capacity). Statements that load rows to change keep the ORM.
_Ep, _As, _An, _Ds = Episode.__table__.c, Assignment.__table__.c, Annotation.__table__.c, Dataset.__table__.c

_LOCK_ANNOTATOR = select(Annotator.__table__.c.id).where(Annotator.__table__.c.id == bindparam("me")).with_for_update()
_LOCK_EPISODE = (select(Episode).where(Episode.id == bindparam("ep")).with_for_update()
                 .execution_options(populate_existing=True))


def _live_leases_of_others(episode_id):
    return (select(func.count(_As.id))
            .where(_As.episode_id == episode_id, _As.annotator_id != _ME, _As.state == "leased",
                   _As.lease_expires_at > _NOW)
            .scalar_subquery())


_LABELLED_BY_ME = exists().where(_An.episode_id == _Ep.id, _An.annotator_id == _ME)
_LIVE_OTHERS = select(_live_leases_of_others(bindparam("ep")))
_LIVE_ALL = select(func.count(_As.id)).where(_As.episode_id == bindparam("ep"), _As.state == "leased",
                                             _As.lease_expires_at > _NOW)
_MY_ROW = select(Assignment).where(Assignment.episode_id == bindparam("ep"), Assignment.annotator_id == _ME)
_MY_ANNOTATION = select(Annotation).where(Annotation.episode_id == bindparam("ep"), Annotation.annotator_id == _ME)
_NEEDS_LABELS = (_Ds.open_for_labelling.is_(True), _Ep.human_labels < _TARGET, ~_LABELLED_BY_ME)


_DONE = select(func.count(_An.id)).where(_An.annotator_id == _ME, _An.source == "human")
_DONE_IN_STUDY = (select(func.count(_An.id)).select_from(Annotation.__table__.join(Assignment.__table__,
                                                                                   _As.id == _An.assignment_id))
                  .where(_An.annotator_id == _ME, _An.source == "human", _As.study_id == bindparam("study")))



@functools.cache
def _statements(by_dataset: bool) -> dict:
    in_ds = (_Ep.dataset_id == bindparam("ds"),) if by_dataset else ()
    live = (select(Assignment).join(Episode, Episode.id == Assignment.episode_id)
            .where(Assignment.annotator_id == _ME, Assignment.state == "leased", Assignment.lease_expires_at > _NOW,
                   *in_ds).order_by(Assignment.id).limit(1))
    # Finish episodes that already have labels first, so complete pairs appear early; among equals the newest.
    # That order is an index read backwards (app.models), so the search stops at the first episode that fits
    # rather than testing and sorting every one (21 ms a call at 4,800 episodes on PostgreSQL, 2 ms now).
    candidate = (select(Episode).join(Dataset, Dataset.id == Episode.dataset_id)
                 .where(*_NEEDS_LABELS, Episode.human_labels + _live_leases_of_others(Episode.id) < _TARGET,
                        Episode.id.not_in(bindparam("tried", expanding=True)), *in_ds)
                 .order_by(Episode.human_labels.desc(), Episode.id.desc()).limit(1)
                 .with_for_update(of=Episode, skip_locked=True).execution_options(populate_existing=True))
    # Progress ignores leases: "episodes that still need labels and that you have not labelled", counted as
    # (episodes that need labels) - (my labels on them): exact, since one annotator labels an episode once, and
    # without the per-episode NOT EXISTS that made the count cost as much as the rest of a label.
    needs = (_Ds.open_for_labelling.is_(True), _Ep.human_labels < _TARGET, *in_ds)
    open_eps = Episode.__table__.join(Dataset.__table__, _Ds.id == _Ep.dataset_id)
    need = select(func.count(_Ep.id)).select_from(open_eps).where(*needs).scalar_subquery()
    mine = (select(func.count(_An.id)).select_from(Annotation.__table__.join(open_eps, _Ep.id == _An.episode_id))
            .where(_An.annotator_id == _ME, *needs).scalar_subquery())
    available = need - mine
    # Progress in one round trip: labels done (overall, or in a study) and episodes available.
    progress = select(_DONE.scalar_subquery(), available)
    progress_in_study = select(_DONE_IN_STUDY.scalar_subquery(), available)
    from .label_order import prioritised  # the optional "informative" order (app.label_order)

    return {"live": live, "candidate": candidate, "candidate_informative": prioritised(candidate),
            "progress": progress, "progress_in_study": progress_in_study}


def _lock_annotator(s: Session, annotator_id: int) -> None:
    s.execute(_LOCK_ANNOTATOR, {"me": annotator_id})


def _lock_episode(s: Session, episode_id: int) -> Episode | None:
    return s.scalar(_LOCK_EPISODE, {"ep": episode_id})


def next_task(s: Session, annotator: Annotator, *, target: int, lease_seconds: float,
              dataset_id: int | None = None, study: Study | None = None,
              external_assignment_id: str | None = None, now: dt.datetime | None = None,
              order: str = "default") -> Task | None:
    """The annotator's live lease if any, else a new lease on an episode that still needs labels; None if none.
    order "informative": episodes with the highest app.label_order priority first."""
    fixed = now
    me = annotator.id
    st = _statements(dataset_id is not None)
    _lock_annotator(s, me)
    now = fixed or utcnow()  # read the clock after each lock wait, so lease checks follow the lock order
    params = {"me": me, "now": now, "target": target, "ds": dataset_id}
    a = s.scalar(st["live"], params)
    if a is not None:
        return Task(a, s.get(Episode, a.episode_id), resumed=True)

    tried: list[int] = []
    while True:
        ep = s.scalar(st["candidate_informative" if order == "informative" else "candidate"],
                      {**params, "tried": tried})
        if ep is None:
            return None
        # The search ran on the statement's snapshot; recount now that the row is ours.
        now = fixed or utcnow()
        taken = ep.human_labels + s.scalar(_LIVE_OTHERS, {"ep": ep.id, "me": me, "now": now})
        if taken >= target:
            tried.append(ep.id)
            continue
        a = s.scalar(_MY_ROW, {"ep": ep.id, "me": me})
        expires = now + dt.timedelta(seconds=lease_seconds)
        if a is None:
            a = Assignment(episode_id=ep.id, annotator_id=me, state="leased", leased_at=now, lease_expires_at=expires)
            s.add(a)
        elif a.state == "submitted":  # its annotation was deleted by hand; do not hand it out again
            tried.append(ep.id)
            continue
        else:
            a.state, a.leased_at, a.lease_expires_at, a.submitted_at = "leased", now, expires, None
        a.study_id = study.id if study is not None else None
        a.external_assignment_id = external_assignment_id
        s.flush()
        return Task(a, ep, resumed=False)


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
           now: dt.datetime | None = None) -> tuple[Annotation, bool]:
    """Store the label of an assignment. Returns (annotation, created); a repeated identical submit is a no-op."""
    text = validate_label(text, did_nothing, cant_tell, max_chars)
    me = annotator.id
    _lock_annotator(s, me)
    a = s.get(Assignment, assignment_id, populate_existing=True)
    if a is None or a.annotator_id != me:  # someone else's looks like a missing one: ids reveal nothing
        raise NotFound(f"no assignment {assignment_id} for you")
    ep = _lock_episode(s, a.episode_id)
    # The clock is read once both locks are held: whoever held the episode before us has committed, so
    # "my lease is still live" and "others took my slot" cannot both be true.
    now = now or utcnow()
    existing = s.scalar(_MY_ANNOTATION, {"ep": ep.id, "me": me})
    if existing is not None:
        if (existing.text, existing.did_nothing, existing.cant_tell) == (text, did_nothing, cant_tell):
            return existing, False
        raise Conflict(f"episode {ep.id} was already labelled by you; a label cannot be changed")
    if a.state != "leased":
        raise Conflict(f"assignment {assignment_id} is {a.state}; take the next episode")
    if a.lease_expires_at <= now:
        others = s.scalar(_LIVE_OTHERS, {"ep": ep.id, "me": me, "now": now})
        if ep.human_labels + others >= target:
            raise Conflict(f"your lease on episode {ep.id} expired and others took its place; "
                           f"please take the next episode")
    if ep.human_labels >= target:
        raise Conflict(f"episode {ep.id} already has its {target} labels")
    ann = Annotation(episode_id=ep.id, annotator_id=me, assignment_id=a.id, text=text, did_nothing=did_nothing,
                     cant_tell=cant_tell, source="human",
                     time_spent_ms=max(0, int((now - a.leased_at).total_seconds() * 1000)), created_at=now)
    s.add(ann)
    a.state, a.submitted_at = "submitted", now
    ep.human_labels += 1
    s.flush()
    return ann, True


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


def progress(s: Session, annotator: Annotator, *, target: int, dataset_id: int | None = None,
             study: Study | None = None) -> Progress:
    st = _statements(dataset_id is not None)
    params = {"me": annotator.id, "target": target, "ds": dataset_id, "study": study.id if study else None}
    done, available = s.execute(st["progress_in_study" if study is not None else "progress"], params).one()
    goal = study.episodes_per_worker if study is not None else None
    code = study.completion_code if study is not None and done >= goal else None
    return Progress(done=done, goal=goal, available=available, completion_code=code)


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
