import numpy as np
import pytest

from lorel.data.labels import DO_NOTHING, label_phrases, procedural_label
from lorel.envs.tabletop import QPOS_BLACK_MUG, QPOS_DRAWER, QPOS_FAUCET, QPOS_WHITE_MUG


def _s(white=(-0.2, 0.65), black=(-0.2, 0.65), faucet=0.0, drawer=-0.05):
    s = np.zeros(15)
    s[QPOS_WHITE_MUG], s[QPOS_BLACK_MUG], s[QPOS_FAUCET], s[QPOS_DRAWER] = white, black, faucet, drawer
    return s


@pytest.mark.parametrize("after,expected", [
    (dict(), DO_NOTHING),
    (dict(white=(-0.2, 0.675)), "move white mug down"),
    (dict(white=(-0.2, 0.625)), "move white mug up"),
    (dict(black=(-0.175, 0.65)), "move black mug left"),
    (dict(black=(-0.225, 0.65)), "move black mug right"),
    (dict(white=(-0.19, 0.665)), DO_NOTHING),  # under the 0.02 m threshold
    (dict(drawer=-0.025), "close drawer"),
    (dict(drawer=-0.075), "open drawer"),
    (dict(drawer=-0.065), DO_NOTHING),
    (dict(faucet=0.33), "turn faucet left"),
    (dict(faucet=-0.33), "turn faucet right"),
    (dict(faucet=0.30), DO_NOTHING),  # pi/10 = 0.314
])
def test_single_phrases(after, expected):
    assert procedural_label(_s(), _s(**after), seed=0) == expected


def test_combined_phrases_are_shuffled_and_joined_with_and():
    s0, s1 = _s(), _s(white=(-0.17, 0.68), drawer=0.0, faucet=-0.5)
    seen = {procedural_label(s0, s1, seed) for seed in range(40)}
    for text in seen:
        parts = set(text.replace("move white mug ", "").split(" and "))
        assert parts == {"down", "left", "close drawer", "turn faucet right"}
    assert len(seen) > 4  # both the phrase order and the mug's axis order vary
    assert procedural_label(s0, s1, 5) == procedural_label(s0, s1, 5)  # seeded


def test_phrases_list():
    assert label_phrases(_s(), _s(black=(-0.25, 0.7)), np.random.default_rng(0))[0] in (
        "move black mug right and down", "move black mug down and right")
