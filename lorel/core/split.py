"""One episode split for every model family: train / validation / test, by seed.

The split is over the snapshot's episode indices 0..N-1 (not over the labelled
ones), so one seed gives the reward, the dynamics model and the baselines the
same validation and test episodes. Validation picks checkpoints; test is only
reported (docs/protocol.md, "Splits").
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np


class SplitError(ValueError):
    pass


def indices_digest(idx) -> str:
    """A short content digest of an index set (recorded so a report can check it redid the same split)."""
    return hashlib.sha256(np.asarray(idx, np.int64).tobytes()).hexdigest()[:16]


def _count(n: int, fraction: float) -> int:
    return max(1, int(round(n * fraction))) if fraction > 0 else 0


@dataclass(frozen=True)
class EpisodeSplit:
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    seed: int
    val_fraction: float
    test_fraction: float

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in ("train", "val", "test"):
            raise KeyError(f"no split {name!r} (train, val or test)")
        return getattr(self, name)

    def describe(self) -> dict:
        return {"seed": self.seed, "val_fraction": self.val_fraction, "test_fraction": self.test_fraction,
                "train": int(len(self.train)), "val_episodes": self.val.tolist(), "test_episodes": self.test.tolist(),
                "val_digest": indices_digest(self.val), "test_digest": indices_digest(self.test)}


def split_episodes(n: int, val_fraction: float = 0.1, test_fraction: float = 0.1, seed: int = 0) -> EpisodeSplit:
    """A pure function of (n, fractions, seed): validation takes the first places of one seeded
    permutation, test the next ones, train the rest. A fraction > 0 gets at least one episode."""
    for name, f in (("val_fraction", val_fraction), ("test_fraction", test_fraction)):
        if not 0.0 <= f < 1.0:
            raise SplitError(f"{name} must be in [0, 1), got {f}")
    perm = np.random.default_rng(seed).permutation(n)
    n_val, n_test = _count(n, val_fraction), _count(n, test_fraction)
    if n_val + n_test >= n:
        raise SplitError(f"{n} episode(s) leave none for training after a {val_fraction} validation and "
                         f"{test_fraction} test hold-out; use more episodes or smaller fractions")
    return EpisodeSplit(np.sort(perm[n_val + n_test:]), np.sort(perm[:n_val]), np.sort(perm[n_val:n_val + n_test]),
                        seed, val_fraction, test_fraction)


def split_from_record(n: int, record: dict) -> EpisodeSplit:
    """The split a checkpoint recorded (its episode lists win over recomputing, and are checked against n)."""
    val = np.asarray(record.get("val_episodes", []), np.int64)
    test = np.asarray(record.get("test_episodes", []), np.int64)
    held = np.concatenate([val, test])
    if len(held) and (held.min() < 0 or held.max() >= n):
        raise SplitError(f"the recorded split names episodes up to {held.max()}, but the snapshot has {n}")
    train = np.setdiff1d(np.arange(n), held)
    return EpisodeSplit(train, np.sort(val), np.sort(test), int(record.get("seed", 0)),
                        float(record.get("val_fraction", 0.0)), float(record.get("test_fraction", 0.0)))


def recorded_split(record: dict, n: int) -> EpisodeSplit:
    """The split a checkpoint's config.json recorded: its episode lists, or (an older checkpoint that kept only
    seed and fractions) the same split redone."""
    if "val_episodes" in record or "test_episodes" in record:
        return split_from_record(n, record)
    return split_episodes(n, record.get("val_fraction", 0.1), record.get("test_fraction", 0.0),
                          record.get("seed", 0))
