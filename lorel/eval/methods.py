"""Every evaluated method behind one interface: ``start`` once per trial, ``act`` every step.

Built from the typed specs of specs.py: ``random`` (uniform actions), ``planner`` (lorel/plan's
factory builds the model and cost; lorel/plan's MPC loop executes the plans), ``policy`` (LCBC,
LCRL acting from (s0, s, l)).
"""

from __future__ import annotations

import numpy as np
import torch

from .specs import KEYLESS_SCENE, MethodSpec, PlannerSpec, PolicySpec, RandomSpec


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


def _observe(env):
    from ..plan.models import Observation

    return Observation(images=env.render_images(), sim_state=env.get_state(), qpos=env.qpos_state, hand=env.hand)


class PlannerMethod(Method):
    """Models load once per worker (here); each trial gets its own cost and MPC run."""

    def __init__(self, spec: PlannerSpec, scene: str = KEYLESS_SCENE):
        from ..plan import factory

        self.spec = spec
        # the true simulator plans in the scene its trials run in
        self.model = factory.build_model(spec.model, spec.dynamics, spec.device, mug_slides=scene)
        self.reward = None
        if spec.cost == "lorel":
            self.reward = factory.load_reward_for_planning(spec.reward, spec.device)
            if spec.reward_ensemble:  # the mean of their probabilities (EnsembleRewardCost)
                self.reward = [self.reward] + [factory.load_reward_for_planning(p, spec.device)
                                               for p in spec.reward_ensemble]
        self.lpips = None
        if spec.cost == "lpips":
            from ..plan.goal_image import load_lpips

            self.lpips = load_lpips(spec.lpips_weights)

    def start(self, env, task, instruction, layout, rng):
        from ..plan import MPC, Planner, factory

        goal = render_goal(env, task, layout) if self.spec.cost in ("pixel", "lpips") else None
        cost = factory.build_cost(self.spec.cost, task=task, instruction=instruction, reward=self.reward,
                                  goal_images=goal, lpips=self.lpips)
        self.mpc = MPC(Planner(self.model, cost, self.spec.cem))
        # one random stream per trial, drawn from by every replan
        self.mpc.start(_observe(env), generator=torch.Generator().manual_seed(int(rng.integers(2**62))))

    def act(self, env, obs, t):
        return self.mpc.act(t, lambda: _observe(env))

    def trial_info(self):
        m = self.mpc
        return {"plan_score": m.scores[0] if m.scores else None, "plan_s": float(sum(m.seconds)), "plans": m.plans}


class PolicyMethod(Method):
    def __init__(self, spec: PolicySpec):
        from ..baselines import load_policy

        self.policy = load_policy(spec.checkpoint, spec.device)

    def start(self, env, task, instruction, layout, rng):
        self.s0 = env.render_images()[None]
        self.emb = self.policy.encode([instruction])[0]

    def act(self, env, obs, t):
        return np.asarray(self.policy.act(self.s0, obs["image"][None], self.emb)[0], np.float64)


def build_method(spec: MethodSpec, scene: str = KEYLESS_SCENE) -> Method:
    """The method of ``spec`` for trials in the scene variant ``scene``."""
    if isinstance(spec, RandomSpec):
        return RandomMethod()
    if isinstance(spec, PlannerSpec):
        return PlannerMethod(spec, scene)
    if isinstance(spec, PolicySpec):
        return PolicyMethod(spec)
    raise ValueError(f"not a method spec: {spec!r}")
