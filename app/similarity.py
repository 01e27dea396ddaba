"""Agreement between the labels of one episode: cosine similarity of sentence embeddings.

Embeddings come from lorel's own text encoder (lorel.text, the bundled all-MiniLM-L6-v2 with mean
pooling, the reward model's default) and are kept in the store's text_embeddings table, keyed by
the encoder's fingerprint and the text's sha256: a label is embedded once, ever, by whichever worker
first needs it, and every later call (any worker, after any restart) reads it back. A process also
keeps the vectors it has seen in memory, so a repeated Agreement call touches the database only for
the labels that are new since.
"""

from __future__ import annotations

import collections
import gc
import hashlib
import re
import threading

import numpy as np
from sqlalchemy import select

from .db import Store, insert_ignore
from .models import Annotation, Annotator, Episode, TextEmbedding

_lock = threading.Lock()
_encoder = None
_mem: dict[tuple[str, str], np.ndarray] = {}  # (model key, text sha256) -> unit vector
_MEM_MAX = 500_000
_CHUNK = 500


def encoder():
    """The process's text encoder (loaded lazily; the transformer itself only when a text is new)."""
    global _encoder
    if _encoder is None:
        from lorel.text import load_text_encoder

        _encoder = load_text_encoder(disk_cache=False)  # the store is this service's cache
        # torch and transformers leave millions of long-lived objects; without this, a full garbage
        # collection set off by a call's allocations scans them all (most of a cached call's time, measured).
        gc.freeze()
    return _encoder


def model_key() -> str:
    key = encoder().key
    return key if len(key) <= 200 else "sha256:" + hashlib.sha256(key.encode()).hexdigest()


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def embed(store: Store, texts: list[str]) -> np.ndarray:
    """(N, dim) unit vectors of the texts: from memory, else the store, else encoded now and stored."""
    if not texts:
        return np.zeros((0, encoder().dim), np.float32)
    model = model_key()
    digests = [_digest(t) for t in texts]
    with _lock:
        missing = {d: t for d, t in zip(digests, texts) if (model, d) not in _mem}
    if missing:
        found = {}
        todo = list(missing)
        with store.reading() as s:
            for i in range(0, len(todo), _CHUNK):
                for d, dim, vec in s.execute(select(TextEmbedding.text_sha256, TextEmbedding.dim, TextEmbedding.vec)
                                             .where(TextEmbedding.model == model,
                                                    TextEmbedding.text_sha256.in_(todo[i:i + _CHUNK]))):
                    v = np.frombuffer(vec, np.float32)
                    if v.size == dim:
                        found[d] = v
        new = {d: t for d, t in missing.items() if d not in found}
        if new:
            with _lock:  # one encoding at a time per process; the model is not re-entrant
                vecs = encoder().encode_uncached(list(new.values())).numpy().astype(np.float32)
            vecs /= np.maximum(np.linalg.norm(vecs, axis=1, keepdims=True), 1e-12)
            rows = [dict(model=model, text_sha256=d, dim=int(v.size), vec=v.tobytes()) for d, v in zip(new, vecs)]
            for i in range(0, len(rows), _CHUNK):
                with store.writing() as s:
                    insert_ignore(s, TextEmbedding, rows[i:i + _CHUNK])
            found.update(zip(new, vecs))
        with _lock:
            if len(_mem) + len(found) > _MEM_MAX:
                _mem.clear()
            _mem.update({(model, d): v for d, v in found.items()})
            local = {d: _mem.get((model, d), found.get(d)) for d in set(digests)}
    else:
        with _lock:
            local = {d: _mem[(model, d)] for d in set(digests)}
    out = np.empty((len(digests), next(iter(local.values())).size), np.float32)
    for i, d in enumerate(digests):  # cheaper than np.stack over thousands of small arrays
        out[i] = local[d]
    return out


def normalise(text: str) -> str:
    """Lower-cased, spacing collapsed, end punctuation dropped: the admin statistics' notion of one text."""
    return re.sub(r"\s+", " ", text.strip().lower()).rstrip(".!")


def label_text(text: str, did_nothing: bool, cant_tell: bool) -> str:
    """What an annotator said, flags included (a flag with no text is a statement too)."""
    if did_nothing and not text.strip():
        return "the robot did nothing"
    if cant_tell and not text.strip():
        return "I can't tell what the robot did"
    return normalise(text)


def episode_agreement(store: Store, *, dataset_id: int | None = None, source: str | None = "human",
                      limit: int = 50) -> list[dict]:
    """Episodes with two or more kept labels, least similar first: dicts with episode_id, episode_key,
    similarity (mean pairwise cosine) and labels (annotation_id, annotator, instruction, flags)."""
    with store.reading() as s:
        stmt = (select(Annotation.id, Annotation.episode_id, Annotation.text, Annotation.did_nothing,
                       Annotation.cant_tell, Episode.key, Annotator.name)
                .join(Episode, Episode.id == Annotation.episode_id)
                .join(Annotator, Annotator.id == Annotation.annotator_id).where(Annotation.excluded.is_(False)))
        if dataset_id is not None:
            stmt = stmt.where(Episode.dataset_id == dataset_id)
        if source is not None:
            stmt = stmt.where(Annotation.source == source)
        by_ep: dict[int, list] = collections.defaultdict(list)
        keys = {}
        for row in s.execute(stmt.order_by(Annotation.episode_id, Annotation.id)):
            by_ep[row.episode_id].append(row)
            keys[row.episode_id] = row.key
    groups = {e: rows for e, rows in by_ep.items() if len(rows) >= 2}
    if not groups:
        return []
    said = {r.id: label_text(r.text, r.did_nothing, r.cant_tell) for rows in groups.values() for r in rows}
    texts = sorted(set(said.values()))
    index = {t: i for i, t in enumerate(texts)}
    vecs = embed(store, texts)
    # Mean pairwise cosine of k unit vectors, all episodes at once: (|v1 + ... + vk|^2 - k) / (k (k - 1)).
    order = list(groups)
    sizes = np.array([len(groups[e]) for e in order])
    rows_idx = np.array([index[said[r.id]] for e in order for r in groups[e]])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    v = vecs[rows_idx]
    cum = np.concatenate([np.zeros((1, v.shape[1])), np.cumsum(v, axis=0, dtype=np.float64)])  # group sums
    ends = starts + sizes
    sums = cum[ends] - cum[starts]
    cum_own = np.concatenate([[0.0], np.cumsum((v * v).sum(1))])
    sims = ((sums * sums).sum(1) - (cum_own[ends] - cum_own[starts])) / (sizes * (sizes - 1))
    scored = sorted(zip(sims.tolist(), order))
    return [dict(episode_id=e, episode_key=keys[e], similarity=round(sim, 4),
                 labels=[dict(annotation_id=r.id, annotator=r.name, instruction=r.text, did_nothing=r.did_nothing,
                              cant_tell=r.cant_tell) for r in groups[e]])
            for sim, e in scored[:limit]]
