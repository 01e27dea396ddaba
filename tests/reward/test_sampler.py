"""Sampler correctness on the real 48-episode snapshot, the split, and the bad-input cases."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest

from lorel.data.snapshot import EpisodeRef, LabelRow, Snapshot, write_snapshot
from lorel.reward.sampler import (DIFFERENT, FLIPPED, POSITIVE, PairSampler, RewardData, RewardDataError,
                                  eval_pairs, gather_frames, near_misses)


@pytest.fixture(scope="module")
def data(sim_snapshot_path):
    return RewardData(sim_snapshot_path, test_fraction=0.25)


def _labels_of(data, ep):
    return set(data.episode_instructions(int(ep)))


def _check_batch(data, b, alpha=0.0):
    last = data.num_frames - 1
    w = int(np.floor(alpha * last))
    for ep, i, j, ins, y, k in zip(b.episode, b.t_first, b.t_second, b.instruction, b.label, b.kind):
        text = data.instructions[ins]
        if k == POSITIVE:
            assert y == 1.0
            assert i < j, "a positive is never a flipped pair"
            assert 0 <= i <= w and last - w <= j <= last
            assert text in _labels_of(data, ep)
        elif k == FLIPPED:
            assert y == 0.0
            assert i > j and last - w <= i and j <= w
            assert text in _labels_of(data, ep)  # the episode's own instruction, reversed in time
        else:
            assert k == DIFFERENT and y == 0.0
            assert text not in _labels_of(data, ep), "negatives never share the instruction"


def test_batches_are_correct_and_balanced(data):
    s = PairSampler(data, "train", n_pos=32, seed=3)
    train_eps = set(data.row_episode[data.split_rows["train"]].tolist())
    for _ in range(20):
        b = s.sample()
        assert len(b) == 96
        assert np.bincount(b.kind, minlength=3).tolist() == [32, 32, 32]
        assert set(b.episode.tolist()) <= train_eps
        _check_batch(data, b)


def test_noisy_positive_window(data):
    s = PairSampler(data, "train", n_pos=64, alpha=0.25, seed=1)
    firsts, seconds = [], []
    for _ in range(10):
        b = s.sample()
        _check_batch(data, b, alpha=0.25)
        pos = b.kind == POSITIVE
        firsts += b.t_first[pos].tolist()
        seconds += b.t_second[pos].tolist()
    assert set(firsts) == set(range(0, 6)) and set(seconds) == set(range(15, 21))
    with pytest.raises(ValueError, match="alpha"):
        PairSampler(data, "train", alpha=0.5)


def test_ablation_switches(data, sim_snapshot_path):
    b = PairSampler(data, "train", n_pos=8, flipped_negatives=False, seed=0).sample()
    assert np.bincount(b.kind, minlength=3).tolist() == [8, 16, 0]
    _check_batch(data, b)
    b = PairSampler(data, "train", n_pos=8, different_negatives=False, seed=0).sample()
    assert np.bincount(b.kind, minlength=3).tolist() == [8, 0, 16]
    with pytest.raises(ValueError, match="at least one kind of negative"):
        PairSampler(data, "train", flipped_negatives=False, different_negatives=False)
    # "do nothing" rows: simulated (procedural) ones are kept by default, as the original keeps them; "on" drops
    # every flagged row. The split is the same either way.
    assert "do nothing" in data.instructions and data.filter_do_nothing == "auto"
    filtered = RewardData(sim_snapshot_path, filter_do_nothing="on", test_fraction=0.25)
    assert "do nothing" not in filtered.instructions
    assert len(filtered.row_episode) < len(data.row_episode)
    assert np.array_equal(filtered.test_episodes, data.test_episodes)  # same split for every ablation
    assert np.array_equal(filtered.val_episodes, data.val_episodes)
    assert RewardData(sim_snapshot_path, filter_do_nothing=True, test_fraction=0.25).filter_do_nothing == "on"


def test_near_misses_contrast_the_words_that_differ():
    texts = ["close drawer", "open drawer", "close drawer and turn faucet left", "move white mug down",
             "move black mug down", "move white mug up", "move the white mug down and left", "do nothing",
             "turn faucet right"]
    near, covers = near_misses(texts)
    ix = {t: i for i, t in enumerate(texts)}

    def nm(t):
        return {texts[j] for j in np.flatnonzero(near[ix[t]])}

    assert nm("close drawer") == {"open drawer"}  # the compound covers it: it may have closed the drawer too
    assert covers[ix["close drawer"], ix["close drawer and turn faucet left"]]
    assert nm("move white mug down") == {"move black mug down", "move white mug up"}
    assert covers[ix["move white mug down"], ix["move the white mug down and left"]]  # articles ignored
    assert nm("open drawer") == {"close drawer", "close drawer and turn faucet left"}
    assert nm("do nothing") == set()  # no shared word: the uniform negatives serve it
    assert all(covers[i, i] and not near[i, i] for i in range(len(texts)))


def test_hard_negatives_are_near_misses(data):
    near, covers = near_misses(data.instructions)
    s = PairSampler(data, "train", n_pos=32, hard_negatives=1.0, seed=4)
    uniform = PairSampler(data, "train", n_pos=32, seed=4)
    assert 0 < s.near_miss_coverage() <= 1 and uniform.near_miss_coverage() == 0
    hits, tried, shared = 0, 0, {"hard": [], "uniform": []}
    words = [set(t.split()) for t in data.instructions]
    for _ in range(10):
        for name, sampler in (("hard", s), ("uniform", uniform)):
            b = sampler.sample()
            _check_batch(data, b)  # kinds, counts and "never shares the instruction" hold as before
            assert np.bincount(b.kind, minlength=3).tolist() == [32, 32, 32]
            for ep, ins, k in zip(b.episode, b.instruction, b.kind):
                if k != DIFFERENT:
                    continue
                labels = [data.instructions.index(t) for t in _labels_of(data, ep)]
                shared[name].append(max(len(words[ins] & words[j]) for j in labels))
                if name == "hard" and len(s.near_episodes[ins]):
                    tried += 1
                    hits += any(near[ins, j] for j in labels) and not any(covers[ins, j] for j in labels)
    assert tried > 0 and hits == tried  # every hard negative that could be a near miss is one
    assert np.mean(shared["hard"]) > np.mean(shared["uniform"]) + 0.5
    with pytest.raises(ValueError, match="hard_negatives"):
        PairSampler(data, "train", hard_negatives=1.5)
    # with the different-instruction negatives off there is nothing to make hard
    assert PairSampler(data, "train", different_negatives=False, hard_negatives=1.0).near_episodes is None


def test_sampler_is_reproducible_and_resumable(data):
    a, b = PairSampler(data, "train", seed=7), PairSampler(data, "train", seed=7)
    a.sample()
    b.set_state(a.state())
    x, y = a.sample(), b.sample()
    assert all(np.array_equal(getattr(x, f), getattr(y, f)) for f in ("episode", "t_first", "instruction", "kind"))
    z = PairSampler(data, "train", seed=8).sample()
    assert not np.array_equal(x.episode, z.episode)
    # the training loop's per-step stream: the same generator seed gives the same batch, whatever the sampler
    u, v = a.sample(np.random.default_rng(3)), PairSampler(data, "train", seed=99).sample(np.random.default_rng(3))
    assert all(np.array_equal(getattr(u, f), getattr(v, f)) for f in ("episode", "t_first", "instruction", "kind"))


def test_split_by_episode(sim_snapshot_path, data):
    tr = set(data.row_episode[data.split_rows["train"]].tolist())
    va = set(data.row_episode[data.split_rows["val"]].tolist())
    te = set(data.row_episode[data.split_rows["test"]].tolist())
    assert tr and va and te and not tr & te and not tr & va and not va & te
    assert len(data.test_episodes) == 12 and len(data.val_episodes) == 5  # 25% and 10% of 48
    # the split is lorel.core.split's, so the dynamics model and the baselines hold out the same episodes
    from lorel.core.split import split_episodes

    shared = split_episodes(48, 0.1, 0.25, 0)
    assert np.array_equal(shared.test, data.test_episodes) and np.array_equal(shared.val, data.val_episodes)
    again = RewardData(sim_snapshot_path, test_fraction=0.25)
    other = RewardData(sim_snapshot_path, test_fraction=0.25, split_seed=1)
    assert np.array_equal(again.test_episodes, data.test_episodes)
    assert not np.array_equal(other.test_episodes, data.test_episodes)


def test_eval_pairs_fixed_and_complete(data):
    ev = eval_pairs(data, "test")
    n = len(data.split_rows["test"])
    assert (ev.kind == POSITIVE).sum() == n and (ev.kind == FLIPPED).sum() == n
    _check_batch(data, ev)
    ev2 = eval_pairs(data, "test")
    assert np.array_equal(ev.episode, ev2.episode)
    assert set(ev.episode.tolist()) <= set(data.test_episodes.tolist())


def test_gather_frames_reads_the_right_frames(data):
    b = PairSampler(data, "train", n_pos=5, alpha=0.2, seed=2).sample()
    s0, s = gather_frames(data.frames, b)
    assert s0.shape == (15, data.views, 64, 64, 3) and s0.dtype == np.uint8
    for k in range(len(b)):
        assert np.array_equal(s0[k], data.frames[b.episode[k], :, b.t_first[k]])
        assert np.array_equal(s[k], data.frames[b.episode[k], :, b.t_second[k]])


# -- bad input -----------------------------------------------------------------------------------------

def _small_snapshot(tmp_path, sim_episode_dir, labels_for):
    paths = sorted(sim_episode_dir.glob("*.mcap"))[:6]
    refs = [EpisodeRef(p.stem, str(p)) for p in paths]
    rows = [LabelRow(r.episode_id, *labels_for(i)) for i, r in enumerate(refs)]
    return write_snapshot(tmp_path / "snap", refs, rows, progress=False)


def test_no_usable_positives(tmp_path, sim_episode_dir):
    # every row a crowd annotator's "did nothing" flag: dropped by default, so nothing is left
    snap = _small_snapshot(tmp_path, sim_episode_dir, lambda i: ("do nothing", "ann", "human", True))
    with pytest.raises(RewardDataError, match="no usable positives.*6 flagged.*0 usable"):
        RewardData(snap)
    # simulated "do nothing" rows are kept, but one instruction cannot teach what language means
    sim = _small_snapshot(tmp_path / "sim", sim_episode_dir, lambda i: ("do nothing", "procedural", "procedural", True))
    with pytest.raises(RewardDataError, match="only one instruction.*'do nothing'"):
        RewardData(sim)


def test_one_instruction_only(tmp_path, sim_episode_dir):
    snap = _small_snapshot(tmp_path, sim_episode_dir, lambda i: ("open drawer",))
    with pytest.raises(RewardDataError, match="only one instruction.*'open drawer'"):
        RewardData(snap)


def test_missing_frames_file(tmp_path, sim_snapshot_path):
    snap = tmp_path / "snap"
    shutil.copytree(sim_snapshot_path, snap)
    (snap / "frames.npy").unlink()
    with pytest.raises(RewardDataError, match="missing frames.npy"):
        RewardData(snap)


def test_truncated_frames_file(tmp_path, sim_snapshot_path):
    snap = tmp_path / "snap"
    shutil.copytree(sim_snapshot_path, snap)
    with open(snap / "frames.npy", "r+b") as f:
        f.truncate(1 << 20)
    with pytest.raises(RewardDataError, match="frames"):
        RewardData(snap)


def test_blank_episode_frames(tmp_path, sim_snapshot_path, data):
    snap = tmp_path / "snap"
    shutil.copytree(sim_snapshot_path, snap)
    ep = int(data.row_episode[0])
    fr = np.load(snap / "frames.npy", mmap_mode="r+")
    fr[ep] = 0
    fr.flush()
    del fr
    with pytest.raises(RewardDataError, match=rf"episodes \[{ep}\] have blank.*missing frames"):
        RewardData(snap)


def test_label_beyond_the_frames(tmp_path, sim_snapshot_path):
    snap = tmp_path / "snap"
    shutil.copytree(sim_snapshot_path, snap)
    rows = list(csv.DictReader(open(snap / "labels.csv")))
    rows.append(dict(rows[0], episode_index="999", instruction="open drawer", did_nothing="0"))
    with open(snap / "labels.csv", "w", newline="") as f:
        w = csv.DictWriter(f, rows[0].keys())
        w.writeheader()
        w.writerows(rows)
    assert len(Snapshot(snap)) == 48
    with pytest.raises(RewardDataError, match=r"episodes \[999\].*missing frames"):
        RewardData(snap)
