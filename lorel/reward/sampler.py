"""Training pairs for the reward classifier, drawn as index arrays from a snapshot.

A batch is a set of (episode, first frame, second frame, instruction, label)
index arrays; frames are gathered from the snapshot's memory map afterwards,
so nothing but the batch is ever in RAM and the sampler itself is cheap to
test. Kinds (docs/protocol.md, "Sampler"):

* positive: (s_i, s_j, l) of an episode labelled l, i <= alpha*(T-1),
  j >= (1-alpha)*(T-1) (alpha < 0.5, so always i < j);
* different-instruction negative: frames of an episode that does *not*
  carry l among its labels, with l;
* flipped negative: (s_j, s_i, l) of an episode labelled l;
* near-miss negatives (``hard_negatives``, off by default; not in the paper): a share of the
  different-instruction negatives taken from episodes whose instruction shares the most words with l
  without containing all of them ("open drawer" for "close drawer", "move black mug down" for "move white
  mug down"), so that the verb, the colour and the direction have to be read (lorel.reward.sampler.near_misses).

Every ablation switch of the paper maps onto a constructor flag; the negative
quota (2 x positives, as the original 32 + 64) is shared by the enabled kinds.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import numpy as np

from ..core.labels import describe_filter, usable_rows
from ..core.split import EpisodeSplit, SplitError, split_episodes
from ..data.snapshot import Snapshot, SnapshotError

POSITIVE, DIFFERENT, FLIPPED = 0, 1, 2
KIND_NAMES = {POSITIVE: "positive", DIFFERENT: "different_instruction", FLIPPED: "flipped"}


class RewardDataError(ValueError):
    """A snapshot that cannot train a reward model (the message names the snapshot and the problem)."""


@dataclass
class PairBatch:
    episode: np.ndarray  # (B,) int64, episode index in the snapshot
    t_first: np.ndarray  # (B,) frame index of the "s0" input
    t_second: np.ndarray  # (B,) frame index of the "s" input
    instruction: np.ndarray  # (B,) int64 into RewardData.instructions
    label: np.ndarray  # (B,) float32, 1 = s completes the instruction from s0
    kind: np.ndarray  # (B,) int8, POSITIVE / DIFFERENT / FLIPPED

    def __len__(self) -> int:
        return len(self.label)

    def subset(self, sl) -> "PairBatch":
        return PairBatch(*(getattr(self, f)[sl] for f in ("episode", "t_first", "t_second", "instruction",
                                                           "label", "kind")))


def gather_frames(frames: np.ndarray, batch: PairBatch) -> tuple[np.ndarray, np.ndarray]:
    """(B, V, H, W, 3) uint8 arrays for s0 and s; reads only these frames from the memory map."""
    order = np.argsort(batch.episode, kind="stable")  # ascending reads are kinder to the page cache
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    ep = batch.episode[order]
    s0 = frames[ep, :, batch.t_first[order]]
    s = frames[ep, :, batch.t_second[order]]
    return np.ascontiguousarray(s0[inv]), np.ascontiguousarray(s[inv])


def open_snapshot(path: str | os.PathLike) -> Snapshot:
    try:
        return Snapshot(path)
    except SnapshotError as exc:
        raise RewardDataError(f"cannot read snapshot: {exc}") from exc
    except (OSError, ValueError) as exc:
        raise RewardDataError(f"{path}: cannot read snapshot frames ({exc})") from exc


class RewardData:
    """The usable label rows of a snapshot (lorel.core.labels), on the shared train / validation / test split of
    its episodes (lorel.core.split), checked for training."""

    def __init__(self, snapshot: Snapshot | str | os.PathLike, *, filter_do_nothing: str | bool = "auto",
                 split: EpisodeSplit | None = None, val_fraction: float = 0.1, test_fraction: float = 0.1,
                 split_seed: int = 0):
        self.snapshot = snapshot if isinstance(snapshot, Snapshot) else open_snapshot(snapshot)
        snap = self.snapshot
        self.frames = snap.frames
        n_ep, self.views, self.num_frames = snap.frames.shape[:3]
        self.image_size = snap.frames.shape[3]
        where = str(snap.path)
        if self.num_frames < 2:
            raise RewardDataError(f"{where}: episodes have {self.num_frames} frame(s); pairs need at least 2")
        if snap.frames.shape[3] != snap.frames.shape[4]:
            raise RewardDataError(f"{where}: frames are {snap.frames.shape[3]}x{snap.frames.shape[4]}, need square")
        if isinstance(filter_do_nothing, bool):  # the older switch: True dropped every flagged row
            filter_do_nothing = "on" if filter_do_nothing else "off"
        self.filter_do_nothing = filter_do_nothing
        rows = usable_rows(snap.labels, filter_do_nothing)
        if not rows:
            raise RewardDataError(f"{where}: no usable positives ({describe_filter(snap.labels, filter_do_nothing)})")
        bad = sorted({r["episode_index"] for r in rows if not 0 <= r["episode_index"] < n_ep})
        if bad:
            raise RewardDataError(f"{where}: labels refer to episodes {bad[:5]} but frames.npy holds {n_ep} "
                                  f"episodes (missing frames)")
        self.instructions = sorted({r["instruction"] for r in rows})
        if len(self.instructions) < 2:
            raise RewardDataError(f"{where}: only one instruction ({self.instructions[0]!r}) among the usable labels;"
                                  f" the classifier needs at least two to learn what language means")
        ids = {t: i for i, t in enumerate(self.instructions)}
        self.row_episode = np.array([r["episode_index"] for r in rows], np.int64)
        self.row_instruction = np.array([ids[r["instruction"]] for r in rows], np.int64)
        self._check_frames(np.unique(self.row_episode))
        if split is None:
            try:
                split = split_episodes(n_ep, val_fraction, test_fraction, split_seed)
            except SplitError as exc:
                raise RewardDataError(f"{where}: {exc}") from exc
        self.split = split
        self.val_episodes, self.test_episodes = split.val, split.test
        self.split_rows = {s: np.flatnonzero(np.isin(self.row_episode, split[s])) for s in ("train", "val", "test")}
        if len(self.split_rows["train"]) == 0:
            raise RewardDataError(f"{where}: no usable label rows left for training after the split")
        # (episode, instruction) membership, for "does this episode carry l?" in one vectorised lookup.
        self._member = np.unique(self.row_episode * len(self.instructions) + self.row_instruction)

    def _check_frames(self, episodes: np.ndarray) -> None:
        """An episode whose first and last frames are all zero was never written (missing frames)."""
        blank = []
        ends = np.array([0, self.num_frames - 1])[None, :]
        for c in np.array_split(episodes, len(episodes) // 1024 + 1):
            if len(c):
                px = np.asarray(self.frames[c[:, None], :, ends])  # (n, 2, V, H, W, 3), only these frames
                blank += c[px.reshape(len(c), -1).max(1) == 0].tolist()
        if blank:
            raise RewardDataError(f"{self.snapshot.path}/frames.npy: episodes {blank[:5]} have blank first/last "
                                  f"frames (missing frames)")

    def has_instruction(self, episode: np.ndarray, instruction: np.ndarray) -> np.ndarray:
        return np.isin(episode * len(self.instructions) + instruction, self._member)

    def episode_instructions(self, episode: int) -> list[str]:
        return [self.instructions[i] for i in self.row_instruction[self.row_episode == episode]]

    def summary(self) -> dict:
        out = {"label_rows": int(len(self.row_episode)), "instructions": len(self.instructions),
               "filter_do_nothing": self.filter_do_nothing}
        for name, rows in self.split_rows.items():
            out[f"{name}_rows"] = int(len(rows))
            out[f"{name}_episodes_labelled"] = int(len(np.unique(self.row_episode[rows])))
        return out


# Words that carry no meaning for the near-miss match (crowd text has articles; procedural text joins with "and").
_STOP = frozenset({"a", "an", "the", "and", "to", "of", "then", "please"})


def _words(text: str) -> frozenset[str]:
    return frozenset(w for w in re.findall(r"[a-z0-9]+", text.lower()) if w not in _STOP)


def near_misses(instructions: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(near, covers), two (n, n) bool matrices over the instruction list.

    covers[i, j]: instruction j's words include all of i's ("close drawer and turn faucet left" covers "close
    drawer"): an episode labelled j may well have done i, so it is never i's near miss. near[i, j]: among the
    instructions that do not cover i, j shares the most words with i (at least one). Word sets, not embeddings:
    the point is to contrast the words that differ, and a text encoder would rank "open drawer" as a synonym."""
    words = [_words(t) for t in instructions]
    vocab = {w: k for k, w in enumerate(sorted(set().union(*words)))}
    m = np.zeros((len(words), max(len(vocab), 1)), np.int32)
    for i, ws in enumerate(words):
        m[i, [vocab[w] for w in ws]] = 1
    shared = m @ m.T
    size = m.sum(1)
    covers = shared >= size[:, None]
    open_ = np.where(covers, -1, shared)
    best = open_.max(1, keepdims=True)
    near = (open_ == best) & (best > 0)
    return near, covers


class PairSampler:
    """Balanced batches from one split: ``n_pos`` positives + ``2 * n_pos`` negatives.

    ``hard_negatives`` in [0, 1]: the share of the different-instruction negatives drawn as near misses
    (module docstring); an instruction with no near-miss episode in the split falls back to a uniform one."""

    def __init__(self, data: RewardData, split: str = "train", *, n_pos: int = 32, alpha: float = 0.0,
                 flipped_negatives: bool = True, different_negatives: bool = True, hard_negatives: float = 0.0,
                 seed: int = 0):
        if not 0.0 <= alpha < 0.5:
            raise ValueError(f"alpha must be in [0, 0.5), got {alpha}")
        if not 0.0 <= hard_negatives <= 1.0:
            raise ValueError(f"hard_negatives must be in [0, 1], got {hard_negatives}")
        if not (flipped_negatives or different_negatives):
            raise ValueError("at least one kind of negative (flipped or different-instruction) must be enabled")
        self.data = data
        self.rows = data.split_rows[split]
        if len(self.rows) == 0:
            raise RewardDataError(f"{data.snapshot.path}: the {split} split has no usable label rows")
        self.split = split
        self.n_pos = n_pos
        self.alpha = alpha
        self.kinds = [k for k, on in ((DIFFERENT, different_negatives), (FLIPPED, flipped_negatives)) if on]
        self.pool = np.unique(data.row_episode[self.rows])  # episodes that may serve as negatives
        self.rng = np.random.default_rng(seed)
        if different_negatives:
            self._check_negatives_exist()
        last = data.num_frames - 1
        w = int(np.floor(alpha * last))
        self.first_range = (0, w)  # inclusive
        self.second_range = (last - w, last)
        self.hard_negatives = hard_negatives if different_negatives else 0.0
        self.near_episodes = self._near_episodes() if self.hard_negatives > 0 else None

    def _near_episodes(self) -> list[np.ndarray]:
        """For each instruction, the pool episodes labelled with one of its near misses and with nothing that
        covers it."""
        d = self.data
        near, covers = near_misses(d.instructions)
        carry = np.zeros((len(self.pool), len(d.instructions)), np.int32)  # episode x instruction, this split
        # the pool is np.unique of these rows' episodes, so sorted: searchsorted finds each row's place in it
        carry[np.searchsorted(self.pool, d.row_episode[self.rows]), d.row_instruction[self.rows]] = 1
        has_near = carry @ near.T.astype(np.int32) > 0  # (episodes, instructions)
        has_cover = carry @ covers.T.astype(np.int32) > 0
        ok = has_near & ~has_cover
        return [self.pool[np.flatnonzero(ok[:, i])] for i in range(len(d.instructions))]

    def near_miss_coverage(self) -> float:
        """Share of this split's label rows whose instruction has at least one near-miss episode."""
        if self.near_episodes is None:
            return 0.0
        instr = self.data.row_instruction[self.rows]
        return float(np.mean([len(self.near_episodes[i]) > 0 for i in instr]))

    def _near_or_other(self, instruction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Near-miss episodes where the instruction has some, uniform different-instruction ones elsewhere."""
        out = self._other_episodes(instruction, rng)
        for k, i in enumerate(instruction):
            cand = self.near_episodes[i]
            if len(cand):
                out[k] = cand[rng.integers(0, len(cand))]
        return out

    def _check_negatives_exist(self) -> None:
        d = self.data
        instr = np.unique(d.row_instruction[self.rows])
        # Episodes per instruction within the pool; an instruction carried by every pool episode has no negative.
        keys = np.unique(d.row_episode[self.rows] * len(d.instructions) + d.row_instruction[self.rows])
        counts = np.bincount(keys % len(d.instructions), minlength=len(d.instructions))
        full = instr[counts[instr] >= len(self.pool)]
        if len(full):
            raise RewardDataError(
                f"{d.snapshot.path}: every {self.split} episode carries the instruction "
                f"{d.instructions[full[0]]!r}, so there is no different-instruction negative for it")

    @property
    def batch_size(self) -> int:
        return 3 * self.n_pos

    def _windows(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        i = rng.integers(self.first_range[0], self.first_range[1] + 1, n)
        j = rng.integers(self.second_range[0], self.second_range[1] + 1, n)
        return i, j

    def _other_episodes(self, instruction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """For each instruction, a pool episode that does not carry it (vectorised rejection sampling)."""
        out = self.pool[rng.integers(0, len(self.pool), len(instruction))]
        bad = self.data.has_instruction(out, instruction)
        for _ in range(1000):
            if not bad.any():
                return out
            idx = np.flatnonzero(bad)
            out[idx] = self.pool[rng.integers(0, len(self.pool), len(idx))]
            bad[idx] = self.data.has_instruction(out[idx], instruction[idx])
        raise RewardDataError("could not find different-instruction negatives (instruction on nearly every episode)")

    def sample(self, rng: np.random.Generator | None = None) -> PairBatch:
        """One batch, drawn from ``rng`` (the training loop's per-step stream) or the sampler's own stream."""
        d, n = self.data, self.n_pos
        rng = self.rng if rng is None else rng
        parts = []
        rows = self.rows[rng.integers(0, len(self.rows), n)]
        i, j = self._windows(n, rng)
        parts.append((d.row_episode[rows], i, j, d.row_instruction[rows], 1.0, POSITIVE))
        quota = [2 * n // len(self.kinds)] * len(self.kinds)
        quota[0] += 2 * n - sum(quota)
        for kind, m in zip(self.kinds, quota):
            rows = self.rows[rng.integers(0, len(self.rows), m)]
            i, j = self._windows(m, rng)
            instr = d.row_instruction[rows]
            if kind == DIFFERENT:
                eps = self._other_episodes(instr, rng)
                if self.hard_negatives > 0:
                    hard = rng.random(m) < self.hard_negatives
                    if hard.any():
                        eps[hard] = self._near_or_other(instr[hard], rng)
                parts.append((eps, i, j, instr, 0.0, DIFFERENT))
            else:
                parts.append((d.row_episode[rows], j, i, instr, 0.0, FLIPPED))
        return _concat(parts)

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state


def _concat(parts) -> PairBatch:
    ep, a, b, ins, lab, kind = [], [], [], [], [], []
    for e, i, j, l, y, k in parts:
        ep.append(e), a.append(i), b.append(j), ins.append(l)
        lab.append(np.full(len(e), y, np.float32)), kind.append(np.full(len(e), k, np.int8))
    return PairBatch(*(np.concatenate(x) for x in (ep, a, b, ins)), np.concatenate(lab), np.concatenate(kind))


def eval_pairs(data: RewardData, split: str, *, max_rows: int | None = None, seed: int = 12345) -> PairBatch:
    """A fixed evaluation set: for each (sampled) row its positive (s0, sT, l), the flipped pair and one
    different-instruction negative. Same kinds for every ablation, so their accuracies compare."""
    rows = data.split_rows[split]
    rng = np.random.default_rng(seed)
    if max_rows is not None and len(rows) > max_rows:
        rows = np.sort(rng.choice(rows, max_rows, replace=False))
    if len(rows) == 0:
        raise RewardDataError(f"{data.snapshot.path}: the {split} split has no usable label rows to evaluate")
    last = data.num_frames - 1
    ep, instr = data.row_episode[rows], data.row_instruction[rows]
    pool = np.unique(data.row_episode[data.split_rows[split]])
    other = pool[rng.integers(0, len(pool), len(rows))]
    bad = data.has_instruction(other, instr)
    for _ in range(1000):
        if not bad.any():
            break
        idx = np.flatnonzero(bad)
        other[idx] = pool[rng.integers(0, len(pool), len(idx))]
        bad[idx] = data.has_instruction(other[idx], instr[idx])
    keep = ~bad  # rows whose instruction is on every episode of the split get no different negative
    n = len(rows)
    zeros, lasts = np.zeros(n, np.int64), np.full(n, last, np.int64)
    return _concat([(ep, zeros, lasts, instr, 1.0, POSITIVE),
                    (other[keep], zeros[keep], lasts[keep], instr[keep], 0.0, DIFFERENT),
                    (ep, lasts, zeros, instr, 0.0, FLIPPED)])
