"""Fixtures for the baseline tests: the shared text encoder and a snapshot without usable labels."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def text_encoder(tmp_path_factory):
    from lorel.text import load_text_encoder

    return load_text_encoder(cache_dir=tmp_path_factory.mktemp("text-cache"))


@pytest.fixture(scope="session")
def no_usable_snapshot_path(sim_episode_dir, tmp_path_factory) -> Path:
    """Real episodes whose every label is a crowd annotator's flag (did nothing / can't tell)."""
    from lorel.data.snapshot import EpisodeRef, LabelRow, write_snapshot

    paths = sorted(Path(sim_episode_dir).glob("*.mcap"))[:6]
    refs = [EpisodeRef(p.stem, str(p)) for p in paths]
    labels = [LabelRow(p.stem, "do nothing", source="human", did_nothing=True) if i % 2 else
              LabelRow(p.stem, "", source="human", cant_tell=True) for i, p in enumerate(paths)]
    return write_snapshot(tmp_path_factory.mktemp("flagged") / "snapshot", refs, labels, source="test",
                          progress=False)
