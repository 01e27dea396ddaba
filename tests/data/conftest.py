"""The simulated tabletop, shared by the env and scene tests of a module (building it takes a while)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def env():
    from lorel.envs import LorelTabletopEnv

    e = LorelTabletopEnv()
    yield e
    e.close()
