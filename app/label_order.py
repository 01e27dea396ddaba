"""What to label next: episode priorities for the queue's optional "informative" order.

Two measures of how much an episode's label should teach the reward model, both computed by
`lorel qc priorities` and stored in episode_priorities (higher first):

* ``rarity``: rare changes first, covered evenly. Each episode's first and last simulator states give the
  changes it shows (the procedural labeller's phrases: "open drawer", "move white mug left", ...); episodes
  are ordered greedily by the surprisal (-log2 p) of their changes, discounted by how often the episodes
  already chosen show them (coverage_order), so the few that open the drawer come early without the order
  taking all of them before anything else. Needs the tabletop's 15-value state (lorel.envs).
* ``uncertainty``: where the current reward model is least certain. R(s0, sT, l) over a bank of instructions
  (the dataset's labels so far); an episode scores the mean binary entropy of those scores.

With the order on (LOREL_QUEUE_ORDER=informative, or a study's label_order), the queue takes the highest
priority among the episodes that still need labels; episodes without a priority come after, in the default
order. scripts/label_order_curve.py measures held-out reward accuracy against labels, this order vs random.
"""

from __future__ import annotations

import collections
import math

import numpy as np
from sqlalchemy import delete, select

from lorel.data.episode import EpisodeFileError, EpisodeReader

from .db import Store
from .models import Annotation, Dataset, Episode, EpisodePriority

METHODS = ("rarity", "uncertainty")


class OrderError(ValueError):
    pass


def order_for(default: str, study) -> str:
    """The queue order of a task request: the study's option, else the service setting."""
    return study.label_order if study is not None and study.label_order else default


def prioritised(candidate):
    """The queue's candidate statement, highest stored priority first (then its own order)."""
    return (candidate.outerjoin(EpisodePriority, EpisodePriority.episode_id == Episode.id)
            .order_by(None).order_by(EpisodePriority.priority.desc().nulls_last(), Episode.human_labels.desc(),
                                     Episode.id.desc()))


def changes(s0: np.ndarray, sT: np.ndarray) -> list[str]:
    """The changes an episode shows, as the procedural labeller names them (phrase order fixed)."""
    from lorel.data.labels import label_phrases

    phrases = label_phrases(s0, sT, np.random.default_rng(0))
    # "move white mug up and left" and "... left and up" are one change
    out = []
    for p in phrases:
        if " mug " in p:
            head, dirs = p.split(" mug ", 1)
            p = f"{head} mug " + " and ".join(sorted(dirs.split(" and ")))
        out.append(p)
    return sorted(out) or ["no change"]


def coverage_order(signatures: list[list[str]]) -> tuple[list[int], list[str]]:
    """A labelling order that covers rare changes first without piling on one: greedily the episode whose
    changes add the most surprisal (-log2 p of each change in the dataset), each change's worth divided by
    1 + the number of chosen episodes that show it already. Returns (episode positions in order, the reason
    for each position's choice). Lazy greedy: gains only fall as episodes are chosen, so a stale heap entry
    is recomputed only when it reaches the top."""
    import heapq

    n = len(signatures)
    sigs = [sorted(set(sig)) for sig in signatures]
    counts = collections.Counter(c for sig in sigs for c in sig)
    bits = {c: -math.log2(k / max(n, 1)) for c, k in counts.items()}
    chosen: collections.Counter = collections.Counter()

    def gain(i: int) -> float:
        return sum(bits[c] / (1 + chosen[c]) for c in sigs[i])

    heap = [(-gain(i), i) for i in range(n)]
    heapq.heapify(heap)
    order, why = [], {}
    while heap:
        _, i = heapq.heappop(heap)
        g = gain(i)
        if heap and g < -heap[0][0] - 1e-12:
            heapq.heappush(heap, (-g, i))
            continue
        rarest = min(sigs[i], key=lambda c: (counts[c], c))
        why[i] = f"{rarest} ({counts[rarest]} of {n} episodes; {chosen[rarest]} before it)"
        order.append(i)
        chosen.update(sigs[i])
    return order, [why[i] for i in range(n)]


def _episode_states(path: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        with EpisodeReader(path) as r:
            ep = r.read()
    except EpisodeFileError as exc:
        raise OrderError(str(exc)) from exc
    return ep.states[0], ep.states[-1]


def compute_priorities(store: Store, dataset: str | int, *, method: str = "rarity", checkpoint=None,
                       progress: bool = True, scorer=None, bank_size: int = 64) -> dict:
    """Compute and store the priorities of a dataset's episodes (replacing its old ones in one transaction)."""
    from tqdm import tqdm

    if method not in METHODS:
        raise OrderError(f"method must be one of {', '.join(METHODS)}")
    with store.reading() as s:
        q = select(Dataset).where(Dataset.id == dataset if isinstance(dataset, int) else Dataset.name == dataset)
        ds = s.scalar(q)
        if ds is None:
            raise OrderError(f"no dataset {dataset!r}")
        eps = s.execute(select(Episode.id, Episode.path, Episode.cameras, Episode.num_frames)
                        .where(Episode.dataset_id == ds.id).order_by(Episode.id)).all()
        bank = sorted({t.strip() for t in s.scalars(
            select(Annotation.text).join(Episode, Episode.id == Annotation.episode_id)
            .where(Episode.dataset_id == ds.id, Annotation.excluded.is_(False), Annotation.did_nothing.is_(False),
                   Annotation.cant_tell.is_(False))) if t.strip()})
    if not eps:
        raise OrderError(f"dataset {ds.name!r} has no episodes")
    if method == "rarity":
        sigs = []
        for e in tqdm(eps, desc="priorities", unit="ep", disable=not progress):
            s0, sT = _episode_states(e.path)
            if s0.shape[0] != 15:
                raise OrderError(f"episode {e.id} has a {s0.shape[0]}-value state, not the tabletop's 15: "
                                 f"use --method uncertainty with a reward checkpoint")
            sigs.append(changes(s0, sT))
        order, why = coverage_order(sigs)
        values, reasons = [0.0] * len(eps), why
        for rank, i in enumerate(order):
            values[i] = float(len(eps) - rank)  # the first in the coverage order gets the highest priority
        label = "rarity"
    else:
        from .qc import EndFrames, QCError, load_scorer, model_key

        if checkpoint is None and scorer is None:
            raise OrderError("method uncertainty needs a reward checkpoint")
        if not bank:
            raise OrderError(f"dataset {ds.name!r} has no labels yet to form the instruction bank")
        scorer = scorer or load_scorer(checkpoint)
        rng = np.random.default_rng(0)
        if len(bank) > bank_size:
            bank = [bank[i] for i in sorted(rng.choice(len(bank), bank_size, replace=False))]
        emb = scorer.encode(bank)
        frames = EndFrames(scorer.views, scorer.image_size)
        values, reasons = [], []
        for e in tqdm(eps, desc="priorities", unit="ep", disable=not progress):
            try:
                s0, sT = frames.get(e.id, e.path, list(e.cameras), e.num_frames)
            except QCError as exc:
                raise OrderError(str(exc)) from exc
            p = scorer.score(s0[None], np.repeat(sT[None], len(bank), 0), emb).float().cpu().numpy().clip(1e-6, 1 - 1e-6)
            h = float(np.mean(-(p * np.log2(p) + (1 - p) * np.log2(1 - p))))
            values.append(h)
            reasons.append(f"reward entropy {h:.3f} bits over {len(bank)} instructions")
        label = f"uncertainty:{model_key(checkpoint)}" if checkpoint is not None else "uncertainty"
    rows = [dict(episode_id=e.id, priority=float(v), reason=r[:200], method=label)
            for e, v, r in zip(eps, values, reasons)]
    with store.writing() as s:
        s.execute(delete(EpisodePriority).where(EpisodePriority.episode_id.in_(
            select(Episode.id).where(Episode.dataset_id == ds.id))))
        s.execute(EpisodePriority.__table__.insert(), rows)
    top = sorted(rows, key=lambda r: -r["priority"])[:5]
    return {"dataset": ds.name, "method": label, "episodes": len(rows),
            "top": [{"episode_id": r["episode_id"], "priority": round(r["priority"], 4), "reason": r["reason"]}
                    for r in top]}
