"""Every evaluated method behind one interface: ``start`` once per trial, ``act`` every step.

Kinds (``MethodSpec.kind``):
- ``random``: uniform actions in [-1, 1];
- ``planner``: CEM over a rollout model (``learned`` dynamics or the true ``simulator``) and a cost
  (``lorel`` reward, ``oracle`` task progress, ``pixel`` or ``lpips`` distance to a goal image);
  open-loop by default (plan once, execute the sequence), closed-loop with ``replan_every``;
- ``policy``: a learned language-conditioned policy (LCBC, LCRL) acting from (s0, s, l).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from .runner import MethodSpec


class Method:
    def start(self, env, task, instruction: str, layout, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def act(self, env, obs, t: int) -> np.ndarray:
        raise NotImplementedError

    def trial_info(self) -> dict:
        return {}


class RandomMethod(Method):
    def start(self, env, task, instruction, layout, rng):
        self.rng = rng

    def act(self, env, obs, t):
        return self.rng.uniform(-1.0, 1.0, 5)


def render_goal(env, task, layout) -> np.ndarray:
    """The trial's goal image, made by the env's start chain (docs/scene.md, "Goal images")."""
    return env.render_goal(task)


class PlannerMethod(Method):
    def __init__(self, model: str, cost: str, dynamics: str | None = None, reward: str | None = None,
                 cem: dict | None = None, replan_every: int | None = None, lpips_weights: str | None = None,
                 device: str = "cpu"):
        from ..plan.cem import PRESETS

        self.cfg = PRESETS["sim"].with_options(**(cem or {}))
        self.replan_every = replan_every
        self.cost_kind = cost
        self.device = device
        if model == "learned":
            from ..plan.models import LearnedDynamics

            if not dynamics:
                raise ValueError("the learned-dynamics planner needs a dynamics checkpoint")
            self.model = LearnedDynamics.from_checkpoint(dynamics, device)
        elif model == "simulator":
            from ..plan.models import SimulatorModel

            self.model = SimulatorModel()
        else:
            raise ValueError(f"unknown rollout model {model!r}")
        self.scorer = None
        if cost == "lorel":
            from ..reward import load_reward

            if not reward:
                raise ValueError("the LOReL cost needs a reward checkpoint")
            self.scorer = load_reward(reward, device)
        elif cost == "lpips":
            from .goal_image import load_lpips

            self.lpips = load_lpips(lpips_weights)
        elif cost not in ("oracle", "pixel"):
            raise ValueError(f"unknown cost {cost!r}")

    def _cost(self, env, task, instruction, layout):
        from ..plan.costs import LorelRewardCost, OracleCost

        if self.cost_kind == "lorel":
            return LorelRewardCost(self.scorer, instruction)
        if self.cost_kind == "oracle":
            return OracleCost(task)
        from .goal_image import LpipsGoalCost, PixelGoalCost

        goal = render_goal(env, task, layout)
        return PixelGoalCost(goal) if self.cost_kind == "pixel" else LpipsGoalCost(goal, self.lpips)

    def start(self, env, task, instruction, layout, rng):
        from ..plan.models import Observation

        self.generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        self.cost = self._cost(env, task, instruction, layout)
        obs0 = Observation(images=env.render_images(), sim_state=env.get_state(), qpos=env.qpos_state)
        self.score_fn = self.cost.bind(obs0)  # s0 stays the trial's first frame when replanning
        self.plan_s = 0.0
        self.scores = []
        self.plan = None

    def _replan(self, env):
        from ..plan.cem import cem
        from ..plan.models import Observation

        t0 = time.perf_counter()
        obs = Observation(images=env.render_images(), sim_state=env.get_state(), qpos=env.qpos_state)
        rollout = self.model.bind(obs, need_frames=self.cost.needs_frames, need_states=self.cost.needs_states)
        res = cem(lambda a: self.score_fn(rollout(a)), self.cfg, generator=self.generator)
        self.plan_s += time.perf_counter() - t0
        self.scores.append(res.score)
        return res.actions.numpy()

    def act(self, env, obs, t):
        k = self.replan_every
        if self.plan is None or (k and t % k == 0):
            self.plan, self.plan_t0 = self._replan(env), t
        i = t - self.plan_t0
        return self.plan[i] if i < len(self.plan) else np.zeros(5)

    def trial_info(self):
        return {"plan_score": self.scores[0] if self.scores else None, "plan_s": self.plan_s,
                "plans": len(self.scores)}


class PolicyMethod(Method):
    def __init__(self, checkpoint: str, device: str = "cpu"):
        from ..baselines import load_policy

        self.policy = load_policy(checkpoint, device)

    def start(self, env, task, instruction, layout, rng):
        self.s0 = env.render_images()[None]
        self.emb = self.policy.encode([instruction])[0]

    def act(self, env, obs, t):
        return np.asarray(self.policy.act(self.s0, obs["image"][None], self.emb)[0], np.float64)


def build_method(spec: MethodSpec) -> Method:
    if spec.kind == "random":
        return RandomMethod()
    if spec.kind == "planner":
        return PlannerMethod(**spec.options)
    if spec.kind == "policy":
        return PolicyMethod(**spec.options)
    raise ValueError(f"unknown method kind {spec.kind!r}")
