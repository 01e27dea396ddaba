"""The six evaluation tasks: start states, success checks, goal layouts (FACTS.md)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .tabletop import MUG_CENTER, QPOS_BLACK_MUG, QPOS_DRAWER, QPOS_FAUCET, QPOS_WHITE_MUG, SceneLayout

DRAWER_EPS = 0.02
FAUCET_EPS = np.pi / 10
MUG_EPS = 0.02


@dataclass(frozen=True)
class Task:
    name: str
    instruction: str
    start: Callable[[np.random.Generator], SceneLayout]
    success: Callable[[np.ndarray, np.ndarray], bool]  # (initial state, current state) -> done
    goal: Callable[[SceneLayout], SceneLayout]  # goal-image layout for Pixel/LPIPS baselines

    def progress(self, s0: np.ndarray, s: np.ndarray) -> float:
        """Signed distance moved in the task's direction (used by the oracle cost)."""
        return float(_PROGRESS[self.name](np.asarray(s0), np.asarray(s)))


def _base_layout(rng: np.random.Generator, hand) -> SceneLayout:
    return SceneLayout(
        hand=np.asarray(hand, float),
        white_mug=MUG_CENTER + rng.uniform(-0.1, 0.1, 2),
        black_mug=MUG_CENTER + rng.uniform(-0.1, 0.1, 2),
        faucet=float(rng.uniform(-np.pi / 4, np.pi / 4)),
        drawer=float(rng.uniform(-0.09, 0.0)),
    )


HAND_MUG = (-0.1, 0.55, 0.1)
HAND_OTHER = (0.0, 0.45, 0.1)


def _start_open_drawer(rng):
    return replace(_base_layout(rng, HAND_OTHER), drawer=float(rng.uniform(-0.05, 0.0)))


def _start_close_drawer(rng):
    return replace(_base_layout(rng, HAND_OTHER), drawer=float(-0.1 + rng.uniform(-0.05, 0.05)))


def _start_faucet(rng):
    return replace(_base_layout(rng, HAND_OTHER), faucet=float(rng.uniform(-np.pi / 5, np.pi / 5)))


def _start_black_mug(rng):
    return replace(_base_layout(rng, HAND_MUG), black_mug=MUG_CENTER + rng.uniform(-0.05, 0.05, 2))


def _start_white_mug(rng):
    return replace(_base_layout(rng, HAND_MUG), white_mug=MUG_CENTER + rng.uniform(-0.05, 0.05, 2))


_PROGRESS = {
    "close_drawer": lambda s0, s: s[QPOS_DRAWER] - s0[QPOS_DRAWER],
    "open_drawer": lambda s0, s: s0[QPOS_DRAWER] - s[QPOS_DRAWER],
    "turn_faucet_left": lambda s0, s: s[QPOS_FAUCET] - s0[QPOS_FAUCET],
    "turn_faucet_right": lambda s0, s: s0[QPOS_FAUCET] - s[QPOS_FAUCET],
    "move_black_mug_right": lambda s0, s: s0[QPOS_BLACK_MUG][0] - s[QPOS_BLACK_MUG][0],
    "move_white_mug_down": lambda s0, s: s[QPOS_WHITE_MUG][1] - s0[QPOS_WHITE_MUG][1],
}
_EPS = {"close_drawer": DRAWER_EPS, "open_drawer": DRAWER_EPS, "turn_faucet_left": FAUCET_EPS,
        "turn_faucet_right": FAUCET_EPS, "move_black_mug_right": MUG_EPS, "move_white_mug_down": MUG_EPS}


def _success(name):
    return lambda s0, s: bool(_PROGRESS[name](np.asarray(s0), np.asarray(s)) > _EPS[name])


def _goal_black(l):
    return replace(l, black_mug=l.black_mug + np.array([-0.1, 0.0]))


def _goal_white(l):
    return replace(l, white_mug=l.white_mug + np.array([0.0, 0.1]))


TASKS: dict[str, Task] = {
    t.name: t
    for t in [
        Task("close_drawer", "close drawer", _start_close_drawer, _success("close_drawer"),
             lambda l: replace(l, drawer=0.0)),
        Task("open_drawer", "open drawer", _start_open_drawer, _success("open_drawer"),
             lambda l: replace(l, drawer=-0.15)),
        Task("turn_faucet_left", "turn faucet left", _start_faucet, _success("turn_faucet_left"),
             lambda l: replace(l, faucet=np.pi / 5)),
        Task("turn_faucet_right", "turn faucet right", _start_faucet, _success("turn_faucet_right"),
             lambda l: replace(l, faucet=-np.pi / 5)),
        Task("move_black_mug_right", "move black mug right", _start_black_mug,
             _success("move_black_mug_right"), _goal_black),
        Task("move_white_mug_down", "move white mug down", _start_white_mug,
             _success("move_white_mug_down"), _goal_white),
    ]
}
