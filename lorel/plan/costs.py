"""What the planner maximises. A cost is a small class: say what it needs from a rollout
(frames, states) and turn (s0, rollout) into one score per candidate, higher is better.

New costs subclass ``Cost`` and implement ``bind`` (the goal-image Pixel and LPIPS costs are in
goal_image.py). A cost only reads the models it is given: whatever layout a shared model should
have is set once where it is loaded (factory.py), not by each cost.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .models import Observation, Rollout, images_to_tensor


class Cost:
    name = "cost"
    needs_frames = True
    needs_states = False
    # whether a bound score may be called from several threads at once on parts of the candidates
    # (Planner splits a batch only when the model and the cost both say so)
    thread_safe = False

    @property
    def version(self) -> str:
        return self.name

    def bind(self, s0: Observation):
        """-> function(Rollout) -> (M,) scores; s0 is the start observation R compares against."""
        raise NotImplementedError


class LorelRewardCost(Cost):
    """R(s0, s_H, l) of the LOReL classifier; the instruction is encoded once."""

    name = "lorel_reward"

    def __init__(self, scorer, instruction: str, reward_version: str = ""):
        if not instruction or not instruction.strip():
            raise ValueError("instruction must not be empty")
        self.scorer = scorer
        self.instruction = instruction.strip()
        self.text_emb = scorer.encode([self.instruction])[0]
        self._version = reward_version or "reward"

    @property
    def version(self) -> str:
        return self._version

    @property
    def device(self) -> torch.device:
        return self.scorer.device

    @property
    def thread_safe(self) -> bool:
        # the eager classifier only reads its weights; a torch.compile'd one stays on one thread
        return not hasattr(self.scorer.model, "_orig_mod")

    def bind(self, s0: Observation):
        x0 = images_to_tensor(s0.images, self.scorer.device)

        def score(r: Rollout) -> Tensor:
            # the sigmoid in fp32: under bf16 autocast the logits are bf16, and a bf16 reward near 1 would
            # move in steps of 0.004, tying candidates CEM should tell apart
            return torch.sigmoid(self.scorer.logits(x0, r.frames.to(self.scorer.device), self.text_emb).float())

        return score


class EnsembleRewardCost(Cost):
    """The mean of several LOReL rewards' probabilities R_i(s0, s_H, l), e.g. one classifier per training seed.
    Not the paper's method (it plans with one classifier): two trainings of the same data rank the top of a
    start state's candidates differently (results/small/ANALYSIS.md), and the mean is what they agree on."""

    name = "lorel_reward_ensemble"

    def __init__(self, members: list[LorelRewardCost]):
        if len(members) < 2:
            raise ValueError("an ensemble needs at least two rewards")
        self.members = members

    @property
    def version(self) -> str:
        return "mean(" + ", ".join(m.version for m in self.members) + ")"

    @property
    def device(self) -> torch.device:
        return self.members[0].device

    @property
    def thread_safe(self) -> bool:
        return all(m.thread_safe for m in self.members)

    def bind(self, s0: Observation):
        scores = [m.bind(s0) for m in self.members]

        def score(r: Rollout) -> Tensor:
            return torch.stack([f(r) for f in scores]).mean(0)

        return score


class OracleCost(Cost):
    """The task's true progress from simulator states (an upper bound for diagnostics)."""

    name = "oracle"
    needs_frames = False
    needs_states = True

    def __init__(self, task):
        self.task = task

    @property
    def version(self) -> str:
        return f"oracle:{self.task.name}"

    def bind(self, s0: Observation):
        if s0.qpos is None:
            raise ValueError("the oracle cost needs the start observation's qpos state")
        q0 = torch.as_tensor(s0.qpos, dtype=torch.float32)

        def score(r: Rollout) -> Tensor:
            if r.states is None:
                raise ValueError("the oracle cost needs simulator states (use the simulator model)")
            return torch.tensor([self.task.progress(q0.numpy(), s.numpy()) for s in r.states])

        return score


class CallableCost(Cost):
    """Wrap any f(s0 (1, V, 3, H, W), frames (M, V, 3, H, W)) -> (M,), e.g. for tests or notebooks."""

    def __init__(self, fn, name: str = "callable"):
        self.fn = fn
        self.name = name

    def bind(self, s0: Observation):
        x0 = images_to_tensor(s0.images)
        return lambda r: self.fn(x0, r.frames)
