"""Label consistency: the reward model checks each human label against its own episode and against others.

For a label l written for episode e, the job scores R(s0_e, sT_e, l) (its own start and end frames) and
R(s0_j, sT_j, l) for K other episodes j of the same dataset, drawn with a generator seeded by the label's id
(so a rerun draws the same ones). A label is *flagged* when its own score is below a threshold or when some
other episode fits it clearly better (its best other score exceeds its own by more than a margin): a label
swapped from another episode, or a generic text, usually does one or the other. The scores are stored
(label_scores, one row per label and checkpoint); the flag is decided when they are read, so an admin can
move the threshold without rescoring. Scoring is resumable: each chunk of labels is one transaction, and a
rerun skips labels that already have a score under that checkpoint.

The measured precision and recall of the flag on deliberately corrupted simulated labels are printed by
scripts/qc_flags.py (docs/crowd-checks.md).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sqlalchemy import delete, func, select

from lorel.data.episode import EpisodeFileError, EpisodeReader

from .db import Store, insert_ignore
from .models import Annotation, Annotator, Episode, LabelScore

DEFAULT_OTHERS = 8
DEFAULT_THRESHOLD = 0.5
DEFAULT_MARGIN = 0.3
CHUNK = 32  # labels per transaction (and per scoring batch of CHUNK * (1 + K) pairs)


class QCError(ValueError):
    """Bad input to a check (no checkpoint, an episode the model cannot read): the message says which."""


def model_key(checkpoint: str | Path, which: str = "best") -> str:
    """Names a checkpoint by its weights' content, so that two copies score as one and a retrained model
    (new weights in the same folder) as another."""
    from lorel.core.checkpoint import CheckpointError, find_checkpoint

    try:
        folder = find_checkpoint(checkpoint, which)
    except CheckpointError as exc:
        raise QCError(str(exc)) from exc
    weights = folder / "model.safetensors"
    if not weights.is_file():
        raise QCError(f"{folder}: no model.safetensors")
    h = hashlib.sha256()
    with open(weights, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return f"reward:{h.hexdigest()[:16]}"


def load_scorer(checkpoint: str | Path, device: str = "cpu"):
    from lorel.core.checkpoint import CheckpointError
    from lorel.reward import load_reward

    try:
        return load_reward(checkpoint, device=device)
    except (CheckpointError, OSError, ValueError) as exc:
        raise QCError(f"{checkpoint}: cannot load the reward checkpoint ({exc})") from exc


class EndFrames:
    """First and last frame of episodes, (V, H, W, 3) uint8 each in the episode's camera order; read once."""

    def __init__(self, views: int, size: int):
        self.views, self.size = views, size
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def get(self, episode_id: int, path: str, cameras: list[str], num_frames: int) -> tuple[np.ndarray, np.ndarray]:
        if episode_id in self._cache:
            return self._cache[episode_id]
        if len(cameras) != self.views:
            raise QCError(f"episode {episode_id} ({path}) has {len(cameras)} camera(s) {cameras}; the reward "
                          f"model takes {self.views}")
        try:
            with EpisodeReader(path) as r:
                first = np.stack([r.frame(c, 0) for c in cameras])
                last = np.stack([r.frame(c, num_frames - 1) for c in cameras])
        except (EpisodeFileError, OSError, IndexError, KeyError) as exc:
            raise QCError(f"episode {episode_id}: cannot read its frames ({exc})") from exc
        if first.shape[1:3] != (self.size, self.size):
            raise QCError(f"episode {episode_id} ({path}) has {first.shape[2]}x{first.shape[1]} frames; the reward "
                          f"model takes {self.size}x{self.size}")
        self._cache[episode_id] = (first, last)
        return first, last


def other_episodes(pool: list[int], own: int, k: int, seed: int, annotation_id: int) -> list[int]:
    """K episodes of the pool other than ``own``, the same for the same label and seed."""
    rest = [e for e in pool if e != own]
    if not rest:
        return []
    rng = np.random.default_rng([seed, annotation_id])
    return [rest[i] for i in rng.choice(len(rest), size=min(k, len(rest)), replace=False)]


@dataclass
class ScoreReport:
    model: str
    scored: int = 0
    already: int = 0  # had a score under this checkpoint (skipped)
    not_scorable: int = 0  # "did nothing" / "can't tell" labels, or no text: the nothing filter checks those
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"model": self.model, "scored": self.scored, "already": self.already,
                "not_scorable": self.not_scorable, "problems": self.problems}


def scorable(text: str, did_nothing: bool, cant_tell: bool) -> bool:
    return bool(text.strip()) and not did_nothing and not cant_tell


def score_labels(store: Store, checkpoint: str | Path, *, dataset: str | int | None = None,
                 others: int = DEFAULT_OTHERS, seed: int = 0, rescore: bool = False, device: str = "cpu",
                 scorer=None, progress: bool = True, sources: tuple[str, ...] = ("human",)) -> ScoreReport:
    """Score the kept labels (human by default) of a dataset (or all datasets) and store the scores."""
    from .models import Dataset

    if others < 1:
        raise QCError("others must be at least 1")
    key = model_key(checkpoint)
    scorer = scorer or load_scorer(checkpoint, device)
    rep = ScoreReport(model=key)
    with store.reading() as s:
        ds_ids = None
        if dataset is not None:
            q = select(Dataset.id).where(Dataset.id == dataset if isinstance(dataset, int) else Dataset.name == dataset)
            ds = s.scalar(q)
            if ds is None:
                raise QCError(f"no dataset {dataset!r}")
            ds_ids = [ds]
        stmt = (select(Annotation.id, Annotation.episode_id, Annotation.text, Annotation.did_nothing,
                       Annotation.cant_tell, Episode.dataset_id)
                .join(Episode, Episode.id == Annotation.episode_id)
                .where(Annotation.excluded.is_(False), Annotation.source.in_(sources)))
        if ds_ids is not None:
            stmt = stmt.where(Episode.dataset_id.in_(ds_ids))
        rows = s.execute(stmt.order_by(Annotation.id)).all()
        done = set() if rescore else set(s.scalars(select(LabelScore.annotation_id).where(LabelScore.model == key)))
        eps = {e.id: e for e in s.execute(select(Episode.id, Episode.dataset_id, Episode.path, Episode.cameras,
                                                 Episode.num_frames)
                                          .where(Episode.dataset_id.in_({r.dataset_id for r in rows})))}
    pools: dict[int, list[int]] = {}
    for e in sorted(eps):
        pools.setdefault(eps[e].dataset_id, []).append(e)
    todo = []
    for r in rows:
        if not scorable(r.text, r.did_nothing, r.cant_tell):
            rep.not_scorable += 1
        elif r.id in done:
            rep.already += 1
        else:
            todo.append(r)
    frames = EndFrames(scorer.views, scorer.image_size)

    def ends(eid: int):
        e = eps[eid]
        return frames.get(eid, e.path, list(e.cameras), e.num_frames)

    import torch
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="qc score", unit="label", disable=not progress)
    try:
        for i in range(0, len(todo), CHUNK):
            chunk = todo[i:i + CHUNK]
            s0, sT, texts, spans, plan = [], [], [], [], []
            for r in chunk:
                try:
                    picks = [r.episode_id] + other_episodes(pools[r.dataset_id], r.episode_id, others, seed, r.id)
                    pairs = [ends(e) for e in picks]
                except QCError as exc:
                    rep.problems.append(f"annotation {r.id}: {exc}")
                    continue
                if len(picks) < 2:
                    rep.problems.append(f"annotation {r.id}: its dataset has no other episode to compare with")
                    continue
                spans.append((len(s0), len(picks)))
                plan.append((r, picks))
                s0.extend(p[0] for p in pairs)
                sT.extend(p[1] for p in pairs)
                texts.append(r.text)
            if plan:
                emb = scorer.encode(texts)
                reps = torch.as_tensor(np.concatenate([[j] * n for j, (_, n) in enumerate(spans)]), device=emb.device)
                scores = scorer.score(np.stack(s0), np.stack(sT), emb[reps]).float().cpu().numpy()
                out = []
                for (start, n), (r, picks) in zip(spans, plan):
                    sc = scores[start:start + n]
                    own, rest = float(sc[0]), sc[1:]
                    j = int(np.argmax(rest))
                    out.append(dict(annotation_id=r.id, model=key, own_score=own, other_max=float(rest[j]),
                                    other_mean=float(rest.mean()), others=int(rest.size),
                                    other_episode_id=picks[1 + j], higher_elsewhere=int((rest > own).sum())))
                with store.writing() as s:  # one chunk, one transaction: a killed job leaves whole chunks
                    if rescore:
                        s.execute(delete(LabelScore).where(LabelScore.model == key,
                                                           LabelScore.annotation_id.in_([o["annotation_id"]
                                                                                         for o in out])))
                    insert_ignore(s, LabelScore, out)
                rep.scored += len(out)
            bar.update(len(chunk))
    finally:
        bar.close()
    return rep


def flag_reasons(own: float, other_max: float, threshold: float, margin: float) -> list[str]:
    reasons = []
    if own < threshold:
        reasons.append("low own score")
    if other_max > own + margin:
        reasons.append("fits another episode better")
    return reasons


def latest_model(s, dataset_id: int | None = None) -> str | None:
    """The checkpoint whose scores were written last (the page shows those unless told otherwise)."""
    stmt = select(LabelScore.model)
    if dataset_id is not None:
        stmt = (stmt.join(Annotation, Annotation.id == LabelScore.annotation_id)
                .join(Episode, Episode.id == Annotation.episode_id).where(Episode.dataset_id == dataset_id))
    return s.scalar(stmt.order_by(LabelScore.id.desc()).limit(1))


SORTS = ("own_score", "gap", "other_max", "annotator", "annotation_id")


def scored_labels(store: Store, *, model: str | None = None, dataset_id: int | None = None,
                  threshold: float = DEFAULT_THRESHOLD, margin: float = DEFAULT_MARGIN, flagged_only: bool = True,
                  sort: str = "own_score", descending: bool = False, limit: int = 100, offset: int = 0) -> dict:
    """Scored labels with their flag, sorted: {"model", "total", "flagged", "items": [...]}."""
    if sort not in SORTS:
        raise QCError(f"sort must be one of {', '.join(SORTS)}")
    with store.reading() as s:
        model = model or latest_model(s, dataset_id)
        if model is None:
            return {"model": None, "total": 0, "flagged": 0, "items": []}
        own, other = LabelScore.own_score, LabelScore.other_max
        flag = (own < threshold) | (other > own + margin)
        base = (select(LabelScore, Annotation.text, Annotation.episode_id, Annotation.excluded, Episode.key,
                       Episode.dataset_id, Annotator.id.label("annotator_id"), Annotator.name, Episode.num_frames,
                       Episode.frame_width, Episode.frame_height, Episode.cameras)
                .join(Annotation, Annotation.id == LabelScore.annotation_id)
                .join(Episode, Episode.id == Annotation.episode_id)
                .join(Annotator, Annotator.id == Annotation.annotator_id)
                .where(LabelScore.model == model))
        if dataset_id is not None:
            base = base.where(Episode.dataset_id == dataset_id)
        count = select(func.count()).select_from(base.subquery())
        total = s.scalar(count)
        flagged = s.scalar(select(func.count()).select_from(base.where(flag).subquery()))
        if flagged_only:
            base = base.where(flag)
        col = {"own_score": own, "gap": other - own, "other_max": other, "annotator": Annotator.name,
               "annotation_id": LabelScore.annotation_id}[sort]
        base = base.order_by(col.desc() if descending else col.asc(), LabelScore.annotation_id)
        rows = s.execute(base.limit(limit).offset(offset)).all()
    items = [dict(annotation_id=ls.annotation_id, episode_id=ep_id, episode_key=key, dataset_id=ds,
                  annotator_id=aid, annotator=name, instruction=text, excluded=ex,
                  own_score=round(ls.own_score, 4), other_max=round(ls.other_max, 4),
                  other_mean=round(ls.other_mean, 4), others=ls.others, other_episode_id=ls.other_episode_id,
                  higher_elsewhere=ls.higher_elsewhere,
                  reasons=flag_reasons(ls.own_score, ls.other_max, threshold, margin),
                  frames_url=f"/api/episodes/{ep_id}/frames.png", num_frames=nf, frame_width=fw, frame_height=fh,
                  views=len(cams))
             for ls, text, ep_id, ex, key, ds, aid, name, nf, fw, fh, cams in rows]
    for it in items:
        it["flagged"] = bool(it["reasons"])
    return {"model": model, "total": total, "flagged": flagged, "items": items}
