"""Procedural instructions from the first and last state of an episode (docs/scene.md, "Data protocol")."""

from __future__ import annotations

import numpy as np

from ..envs.tabletop import QPOS_BLACK_MUG, QPOS_DRAWER, QPOS_FAUCET, QPOS_WHITE_MUG

MUG_THRESHOLD = 0.02
DRAWER_THRESHOLD = 0.02
FAUCET_THRESHOLD = np.pi / 10
DO_NOTHING = "do nothing"


def _mug_phrase(color: str, d: np.ndarray, rng: np.random.Generator) -> str | None:
    dirs = []
    if d[1] > MUG_THRESHOLD:
        dirs.append("down")
    elif d[1] < -MUG_THRESHOLD:
        dirs.append("up")
    if d[0] > MUG_THRESHOLD:
        dirs.append("left")
    elif d[0] < -MUG_THRESHOLD:
        dirs.append("right")
    if not dirs:
        return None
    rng.shuffle(dirs)
    return f"move {color} mug " + " and ".join(dirs)


def label_phrases(s0: np.ndarray, sT: np.ndarray, rng: np.random.Generator) -> list[str]:
    s0, sT = np.asarray(s0, np.float64), np.asarray(sT, np.float64)
    phrases = []
    for color, sl in (("white", QPOS_WHITE_MUG), ("black", QPOS_BLACK_MUG)):
        p = _mug_phrase(color, sT[sl] - s0[sl], rng)
        if p:
            phrases.append(p)
    dd = sT[QPOS_DRAWER] - s0[QPOS_DRAWER]
    if dd > DRAWER_THRESHOLD:
        phrases.append("close drawer")
    elif dd < -DRAWER_THRESHOLD:
        phrases.append("open drawer")
    df = sT[QPOS_FAUCET] - s0[QPOS_FAUCET]
    if df > FAUCET_THRESHOLD:
        phrases.append("turn faucet left")
    elif df < -FAUCET_THRESHOLD:
        phrases.append("turn faucet right")
    rng.shuffle(phrases)
    return phrases


def procedural_label(s0: np.ndarray, sT: np.ndarray, seed: int) -> str:
    """One instruction; the phrase order is shuffled with a generator seeded per episode."""
    phrases = label_phrases(s0, sT, np.random.default_rng(seed))
    return " and ".join(phrases) if phrases else DO_NOTHING
