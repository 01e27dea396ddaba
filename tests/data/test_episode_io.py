import numpy as np
import pytest

from lorel.data.episode import Episode, EpisodeFileError, EpisodeReader, read_episode, write_episode


def _episode(cams=("a", "b"), t=6):
    rng = np.random.default_rng(0)
    return Episode(frames={c: rng.integers(0, 255, (t, 64, 64, 3), dtype=np.uint8) for c in cams},
                   actions=rng.uniform(-1, 1, (t - 1, 5)).astype(np.float32),
                   states=rng.normal(size=(t, 15)).astype(np.float32),
                   metadata={"source": "test", "seed": 3})


def test_round_trip_multi_camera(tmp_path):
    ep = _episode()
    digest = write_episode(tmp_path / "e.mcap", ep)
    assert len(digest) == 64
    back = read_episode(tmp_path / "e.mcap")
    assert back.cameras == ["a", "b"]
    for c in ep.frames:
        assert np.array_equal(back.frames[c], ep.frames[c])
    assert np.array_equal(back.actions, ep.actions) and np.array_equal(back.states, ep.states)
    assert back.metadata["source"] == "test" and back.metadata["seed"] == 3
    with EpisodeReader(tmp_path / "e.mcap") as r:
        assert np.array_equal(r.frame("b", 4), ep.frames["b"][4])
        with pytest.raises(IndexError):
            r.frame("a", 6)
        with pytest.raises(KeyError):
            r.frame("zzz", 0)


def test_file_is_standard_mcap_with_index_and_foxglove_schema(tmp_path):
    from mcap.reader import make_reader

    write_episode(tmp_path / "e.mcap", _episode(cams=("lorel_front",)))
    with open(tmp_path / "e.mcap", "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        schemas = {s.name for s in summary.schemas.values()}
        assert topics == {"/camera/lorel_front/image", "/state", "/action"}
        assert "foxglove.CompressedImage" in schemas
        assert summary.chunk_indexes and summary.statistics.message_count == 6 + 6 + 5


def test_truncated_and_corrupt_files_are_rejected_with_the_file_name(tmp_path):
    write_episode(tmp_path / "e.mcap", _episode())
    data = (tmp_path / "e.mcap").read_bytes()
    (tmp_path / "trunc.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(EpisodeFileError, match="trunc.mcap"):
        read_episode(tmp_path / "trunc.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(EpisodeFileError, match="junk.mcap"):
        read_episode(tmp_path / "junk.mcap")
    bad = bytearray(data)
    mid = len(bad) // 3
    bad[mid: mid + 200] = b"\x00" * 200
    (tmp_path / "flipped.mcap").write_bytes(bytes(bad))
    with pytest.raises(EpisodeFileError, match="flipped.mcap"):
        read_episode(tmp_path / "flipped.mcap")
    with pytest.raises(EpisodeFileError, match="no such file"):
        read_episode(tmp_path / "missing.mcap")


def test_atomic_write_leaves_no_file_when_writing_fails(tmp_path):
    ep = _episode()
    ep.frames["a"] = ep.frames["a"][:3]  # inconsistent: rejected before anything is written
    with pytest.raises(ValueError):
        write_episode(tmp_path / "e.mcap", ep)
    assert list(tmp_path.iterdir()) == []
