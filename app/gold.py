"""Gold episodes: episodes with a known label, mixed into a crowd study's tasks at a set rate.

A worker cannot tell a gold task from another: it is an ordinary lease on an ordinary episode, and nothing
in the task's JSON or the page says gold (the gold label stays in gold_episodes). The study's ``gold_rate``
keeps the share of gold among a worker's tasks at floor(rate x tasks): before the worker's n-th task in the
study, a gold episode is served when fewer than floor(rate x n) of their labels so far were gold. A gold
lease is marked in gold_assignments so that its submit takes no slot of the episode: every worker may
label a gold episode, beyond the dataset's annotations per episode.

Agreement with gold is the cosine similarity of the MiniLM sentence embeddings of the worker's label and
the gold label (app.similarity, cached in the store) and, where `lorel qc score` has scored the labels with
a reward checkpoint, the reward's own-episode score R(s0, sT, label). A study with ``gold_pause_below`` set
pauses a worker whose mean similarity over at least ``gold_min_labels`` gold labels is below it: their next
task request gets 403 with a message (docs/crowd-checks.md).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from lorel.data.labels import DO_NOTHING

from .db import Store, insert_ignore
from .models import (Annotation, Annotator, Assignment, Dataset, Episode, GoldAssignment, GoldEpisode, LabelScore,
                     Study, utcnow)
from .queue import Conflict, Forbidden, NotFound, Task, validate_label


class GoldError(ValueError):
    pass


def _said(text: str, did_nothing: bool = False, cant_tell: bool = False) -> str:
    from .similarity import label_text

    return label_text(text, did_nothing, cant_tell)


def gold_text(instruction: str) -> str:
    """The gold label as a worker would say it ("do nothing" is the flag's text)."""
    return _said("", did_nothing=True) if instruction.strip().lower() == DO_NOTHING else _said(instruction)


# --- the gold set ---------------------------------------------------------------------------------------------

def add_gold(s: Session, episode_ids: list[int], *, created_by: str, instruction: str | None = None) -> int:
    """Mark episodes as gold: with ``instruction`` (an admin's label) or each episode's procedural label.
    Raises GoldError naming the episodes that lack one; nothing is changed then. Returns how many were new."""
    if not episode_ids:
        raise GoldError("no episodes given")
    ids = sorted(set(episode_ids))
    found = set(s.scalars(select(Episode.id).where(Episode.id.in_(ids))))
    missing = [i for i in ids if i not in found]
    if missing:
        raise GoldError(f"no episodes {missing[:10]}")
    if instruction is not None:
        if not instruction.strip():
            raise GoldError("the gold instruction is empty")
        labels = {i: (instruction.strip(), "admin") for i in ids}
    else:
        proc = {}
        for eid, text in s.execute(select(Annotation.episode_id, Annotation.text)
                                   .where(Annotation.episode_id.in_(ids), Annotation.source == "procedural")
                                   .order_by(Annotation.id)):
            proc.setdefault(eid, text)
        lacking = [i for i in ids if i not in proc]
        if lacking:
            raise GoldError(f"episodes {lacking[:10]} have no procedural label; give the gold instruction instead")
        labels = {i: (proc[i], "procedural") for i in ids}
    before = set(s.scalars(select(GoldEpisode.episode_id).where(GoldEpisode.episode_id.in_(ids))))
    for i in ids:
        g = s.get(GoldEpisode, i)
        text, source = labels[i]
        if g is None:
            s.add(GoldEpisode(episode_id=i, instruction=text, source=source, created_by=created_by))
        else:
            g.instruction, g.source, g.created_by = text, source, created_by
    s.flush()
    return len(set(ids) - before)


def remove_gold(s: Session, episode_ids: list[int]) -> int:
    return s.execute(delete(GoldEpisode).where(GoldEpisode.episode_id.in_(sorted(set(episode_ids))))).rowcount


def pick_episodes(s: Session, dataset: str | int, count: int, seed: int = 0) -> list[int]:
    """``count`` episodes of a dataset that have a procedural label, drawn with a seeded generator."""
    q = select(Dataset.id).where(Dataset.id == dataset if isinstance(dataset, int) else Dataset.name == dataset)
    ds = s.scalar(q)
    if ds is None:
        raise GoldError(f"no dataset {dataset!r}")
    ids = sorted(set(s.scalars(select(Annotation.episode_id).join(Episode, Episode.id == Annotation.episode_id)
                               .where(Episode.dataset_id == ds, Annotation.source == "procedural"))))
    if len(ids) < count:
        raise GoldError(f"dataset {dataset!r} has {len(ids)} episodes with a procedural label, fewer than {count}")
    rng = np.random.default_rng(seed)
    return sorted(int(i) for i in rng.choice(ids, size=count, replace=False))


@dataclass
class StudyOptions:
    """A study's gold and queue-order options, read fresh (the caller's study object carries only its identity)."""

    id: int
    gold_rate: float
    gold_pause_below: float | None
    gold_min_labels: int
    label_order: str | None


def study_options(store_or_session, study_id: int | None) -> StudyOptions | None:
    if study_id is None:
        return None
    stmt = select(Study.id, Study.gold_rate, Study.gold_pause_below, Study.gold_min_labels,
                  Study.label_order).where(Study.id == study_id)
    if isinstance(store_or_session, Store):
        with store_or_session.reading() as s:
            row = s.execute(stmt).first()
    else:
        row = store_or_session.execute(stmt).first()
    return None if row is None else StudyOptions(*row)


# --- serving ----------------------------------------------------------------------------------------------------

def _lock_annotator(s: Session, annotator_id: int) -> None:
    # the queue's lock order: annotator first (app.queue)
    s.execute(select(Annotator.id).where(Annotator.id == annotator_id).with_for_update())


def _study_counts(s: Session, annotator_id: int, study_id: int) -> tuple[int, int]:
    """(labels in the study, of which on gold episodes)."""
    base = (select(func.count(Annotation.id)).join(Assignment, Assignment.id == Annotation.assignment_id)
            .where(Annotation.annotator_id == annotator_id, Annotation.source == "human",
                   Assignment.study_id == study_id))
    done = s.scalar(base)
    gold = s.scalar(base.join(GoldEpisode, GoldEpisode.episode_id == Annotation.episode_id))
    return done, gold


def gold_due(s: Session, annotator_id: int, study: StudyOptions) -> bool:
    if not study.gold_rate:
        return False
    done, gold = _study_counts(s, annotator_id, study.id)
    return gold < math.floor(study.gold_rate * (done + 1) + 1e-9)


def next_gold_task(s: Session, annotator: Annotator, study: StudyOptions, *, lease_seconds: float,
                   external_assignment_id: str | None = None, now: dt.datetime | None = None) -> Task | None:
    """The worker's live gold lease, or a new one when gold is due; None to let the queue serve the task."""
    me = annotator.id
    _lock_annotator(s, me)
    now = now or utcnow()
    live = s.scalars(select(Assignment).where(Assignment.annotator_id == me, Assignment.state == "leased",
                                              Assignment.lease_expires_at > now).order_by(Assignment.id)).all()
    if live:
        gold_ids = set(s.scalars(select(GoldAssignment.assignment_id)
                                 .where(GoldAssignment.assignment_id.in_([a.id for a in live]))))
        for a in live:
            if a.id in gold_ids:
                return Task(a, s.get(Episode, a.episode_id), resumed=True)
        return None  # an ordinary live lease: the queue resumes it
    if not gold_due(s, me, study):
        return None
    mine = select(Assignment.episode_id).where(Assignment.annotator_id == me, Assignment.state == "submitted")
    labelled = select(Annotation.episode_id).where(Annotation.annotator_id == me)
    ep_id = s.scalar(select(GoldEpisode.episode_id)
                     .where(GoldEpisode.episode_id.not_in(mine), GoldEpisode.episode_id.not_in(labelled))
                     .order_by(func.random()).limit(1))
    if ep_id is None:
        return None  # this worker has labelled every gold episode
    expires = now + dt.timedelta(seconds=lease_seconds)
    a = s.scalar(select(Assignment).where(Assignment.episode_id == ep_id, Assignment.annotator_id == me))
    if a is None:
        a = Assignment(episode_id=ep_id, annotator_id=me, state="leased", leased_at=now, lease_expires_at=expires)
        s.add(a)
    else:
        a.state, a.leased_at, a.lease_expires_at, a.submitted_at = "leased", now, expires, None
    a.study_id, a.external_assignment_id = study.id, external_assignment_id
    s.flush()
    insert_ignore(s, GoldAssignment, [dict(assignment_id=a.id)])
    return Task(a, s.get(Episode, ep_id), resumed=False)


def is_gold_assignment(s: Session, assignment_id: int) -> bool:
    return s.get(GoldAssignment, assignment_id) is not None


def submit_gold(s: Session, annotator: Annotator, assignment_id: int, text: str, *, did_nothing: bool = False,
                cant_tell: bool = False, max_chars: int,
                now: dt.datetime | None = None) -> tuple[Annotation, bool] | None:
    """Store the label of a gold lease (no slot is taken); None when the assignment is not a gold one."""
    if not is_gold_assignment(s, assignment_id):
        return None
    text = validate_label(text, did_nothing, cant_tell, max_chars)
    me = annotator.id
    _lock_annotator(s, me)
    a = s.get(Assignment, assignment_id, populate_existing=True)
    if a is None or a.annotator_id != me:
        raise NotFound(f"no assignment {assignment_id} for you")
    now = now or utcnow()
    existing = s.scalar(select(Annotation).where(Annotation.episode_id == a.episode_id, Annotation.annotator_id == me))
    if existing is not None:
        if (existing.text, existing.did_nothing, existing.cant_tell) == (text, did_nothing, cant_tell):
            return existing, False
        raise Conflict(f"episode {a.episode_id} was already labelled by you; a label cannot be changed")
    if a.state != "leased":
        raise Conflict(f"assignment {assignment_id} is {a.state}; take the next episode")
    # A late submit is kept: a gold episode has no slots that others could have taken meanwhile.
    ann = Annotation(episode_id=a.episode_id, annotator_id=me, assignment_id=a.id, text=text,
                     did_nothing=did_nothing, cant_tell=cant_tell, source="human",
                     time_spent_ms=max(0, int((now - a.leased_at).total_seconds() * 1000)), created_at=now)
    s.add(ann)
    a.state, a.submitted_at = "submitted", now
    s.flush()
    return ann, True


# --- agreement --------------------------------------------------------------------------------------------------

def gold_answers(store: Store, *, annotator_ids: list[int] | None = None, study_id: int | None = None) -> list[dict]:
    """Every kept human label on a gold episode with its similarity to the gold label (and reward score)."""
    from .qc import latest_model
    from .similarity import embed

    with store.reading() as s:
        stmt = (select(Annotation.id, Annotation.annotator_id, Annotation.episode_id, Annotation.text,
                       Annotation.did_nothing, Annotation.cant_tell, GoldEpisode.instruction)
                .join(GoldEpisode, GoldEpisode.episode_id == Annotation.episode_id)
                .where(Annotation.source == "human", Annotation.excluded.is_(False)))
        if annotator_ids is not None:
            stmt = stmt.where(Annotation.annotator_id.in_(annotator_ids))
        if study_id is not None:
            stmt = stmt.join(Assignment, Assignment.id == Annotation.assignment_id).where(Assignment.study_id == study_id)
        rows = s.execute(stmt.order_by(Annotation.id)).all()
        model = latest_model(s) if rows else None
        reward = {} if model is None else dict(s.execute(
            select(LabelScore.annotation_id, LabelScore.own_score)
            .where(LabelScore.model == model, LabelScore.annotation_id.in_([r.id for r in rows]))).all())
    if not rows:
        return []
    said = [_said(r.text, r.did_nothing, r.cant_tell) for r in rows]
    gold = [gold_text(r.instruction) for r in rows]
    texts = sorted(set(said) | set(gold))
    vecs = embed(store, texts)
    index = {t: i for i, t in enumerate(texts)}
    sims = (vecs[[index[t] for t in said]] * vecs[[index[t] for t in gold]]).sum(1)
    return [dict(annotation_id=r.id, annotator_id=r.annotator_id, episode_id=r.episode_id, instruction=r.text,
                 gold=r.instruction, similarity=float(sim), reward=reward.get(r.id))
            for r, sim in zip(rows, sims.tolist())]


@dataclass
class Standing:
    gold_labels: int
    mean_similarity: float | None
    paused: bool


def standing(answers: list[dict], study: StudyOptions | None) -> Standing:
    n = len(answers)
    mean = float(np.mean([a["similarity"] for a in answers])) if n else None
    paused = (study is not None and study.gold_pause_below is not None and n >= study.gold_min_labels
              and mean is not None and mean < study.gold_pause_below)
    return Standing(n, mean, paused)


def check_not_paused(store: Store, annotator: Annotator, study: StudyOptions | None) -> None:
    """Raise Forbidden (403) when the study pauses this worker for low agreement with its gold labels.
    Run outside a write transaction: it may encode texts and store their embeddings."""
    if study is None or study.gold_pause_below is None:
        return
    st = standing(gold_answers(store, annotator_ids=[annotator.id], study_id=study.id), study)
    if st.paused:
        raise Forbidden(f"Your labels are paused: on episodes whose result we know, your descriptions matched "
                        f"{st.mean_similarity:.2f} on average, below this study's {study.gold_pause_below:.2f}. "
                        f"Please contact the study's researchers.")


def annotator_agreement(store: Store, *, study_id: int | None = None) -> list[dict]:
    """Per annotator: gold labels, mean and lowest similarity, mean reward score, paused (lowest mean first)."""
    answers = gold_answers(store, study_id=study_id)
    by: dict[int, list[dict]] = {}
    for a in answers:
        by.setdefault(a["annotator_id"], []).append(a)
    with store.reading() as s:
        people = {a.id: a for a in s.scalars(select(Annotator).where(Annotator.id.in_(list(by))))}
        studies = {sid: study_options(s, sid) for sid in s.scalars(select(Study.id))}
    out = []
    for aid, rows in by.items():
        who = people[aid]
        study = studies.get(study_id if study_id is not None else who.study_id)
        st = standing(rows, study)
        rewards = [r["reward"] for r in rows if r["reward"] is not None]
        out.append(dict(annotator_id=aid, annotator=who.name, platform=who.platform, study_id=who.study_id,
                        gold_labels=st.gold_labels, mean_similarity=round(st.mean_similarity, 4),
                        min_similarity=round(min(r["similarity"] for r in rows), 4),
                        mean_reward=round(float(np.mean(rewards)), 4) if rewards else None,
                        reward_labels=len(rewards), paused=st.paused))
    return sorted(out, key=lambda d: (d["mean_similarity"], d["annotator_id"]))
