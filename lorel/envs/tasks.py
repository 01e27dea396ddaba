"""The six evaluation tasks: start states, success checks, goal images (docs/scene.md, "Tasks")."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from .tabletop import (MUG_CENTER, QPOS_BLACK_MUG, QPOS_DRAWER, QPOS_FAUCET, QPOS_WHITE_MUG, SceneLayout, TaskStart,
                       random_layout)

DRAWER_EPS = 0.02
FAUCET_EPS = np.pi / 10
MUG_EPS = 0.02

HAND_MUG = (-0.1, 0.55, 0.1)
HAND_OTHER = (0.0, 0.45, 0.1)


@dataclass(frozen=True)
class Task:
    """One task moves one value of the 15-value state in one direction.

    ``sample`` draws the task's start values (fields of TaskStart) after the
    collection reset's draw; the goal image moves the value to ``goal_absolute``
    or, when that is None, by ``goal_offset`` from its start in the task's direction.
    """

    name: str
    instruction: str
    value: int  # index into the 15-value state
    direction: float  # +1: the value must grow; -1: shrink
    tolerance: float
    hand: tuple[float, float, float]
    sample: Callable[[np.random.Generator], dict]
    goal_offset: float = 0.0
    goal_absolute: float | None = None

    def progress(self, s0: np.ndarray, s: np.ndarray) -> float:
        """Signed distance moved in the task's direction (also the oracle cost)."""
        return float(self.direction * (np.asarray(s)[self.value] - np.asarray(s0)[self.value]))

    def success(self, s0: np.ndarray, s: np.ndarray) -> bool:
        return bool(self.progress(s0, s) > self.tolerance)

    def start(self, rng: np.random.Generator) -> SceneLayout:
        """A collection reset followed by this task's start values and hand start."""
        base = random_layout(rng)
        return replace(base, task=TaskStart(hand=np.asarray(self.hand, float), **self.sample(rng)))

    def goal(self, s0: np.ndarray) -> np.ndarray:
        """The goal image's state from the trial's start state (drawer absolute; faucet, mugs relative)."""
        g = np.array(s0, np.float64)
        g[self.value] = self.goal_absolute if self.goal_absolute is not None else (
            g[self.value] + self.direction * self.goal_offset)
        return g


def _mug_start(name: str):
    return lambda rng: {name: MUG_CENTER + rng.uniform(-0.05, 0.05, 2)}


TASKS: dict[str, Task] = {
    t.name: t
    for t in [
        Task("close_drawer", "close drawer", QPOS_DRAWER, +1, DRAWER_EPS, HAND_OTHER,
             lambda rng: {"drawer": float(-0.1 + rng.uniform(-0.05, 0.05))}, goal_absolute=0.0),
        Task("open_drawer", "open drawer", QPOS_DRAWER, -1, DRAWER_EPS, HAND_OTHER,
             lambda rng: {"drawer": float(rng.uniform(-0.05, 0.0))}, goal_absolute=-0.15),
        Task("turn_faucet_left", "turn faucet left", QPOS_FAUCET, +1, FAUCET_EPS, HAND_OTHER,
             lambda rng: {"faucet": float(rng.uniform(-np.pi / 5, np.pi / 5))}, goal_offset=np.pi / 5),
        Task("turn_faucet_right", "turn faucet right", QPOS_FAUCET, -1, FAUCET_EPS, HAND_OTHER,
             lambda rng: {"faucet": float(rng.uniform(-np.pi / 5, np.pi / 5))}, goal_offset=np.pi / 5),
        Task("move_black_mug_right", "move black mug right", QPOS_BLACK_MUG.start, -1, MUG_EPS, HAND_MUG,
             _mug_start("black_mug"), goal_offset=0.1),
        Task("move_white_mug_down", "move white mug down", QPOS_WHITE_MUG.start + 1, +1, MUG_EPS, HAND_MUG,
             _mug_start("white_mug"), goal_offset=0.1),
    ]
}
