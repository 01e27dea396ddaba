"""A planner = rollout model + cost + CEM settings; and the closed-loop episode runner."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .cem import CEMConfig, cem
from .costs import Cost
from .models import Observation, RolloutModel


@dataclass
class PlanResult:
    actions: np.ndarray  # (H, A) float32
    score: float  # the cost of the chosen sequence, as the planner scored it
    final_frame: np.ndarray | None  # (V, H, W, 3) uint8, the model's predicted last frame for it
    iteration_best: list[float]
    timing: dict  # seconds: total, model, cost
    versions: dict
    config: dict


class Planner:
    def __init__(self, model: RolloutModel, cost: Cost, config: CEMConfig | None = None,
                 device: str | torch.device = "cpu"):
        self.model = model
        self.cost = cost
        self.config = (config or CEMConfig()).validate()
        self.device = torch.device(device)
        if self.config.action_dim != getattr(model, "action_dim", self.config.action_dim):
            raise ValueError(f"planner action_dim {self.config.action_dim} != model's {model.action_dim}")

    def plan(self, current: Observation, s0: Observation | None = None, seed: int = 0,
             config: CEMConfig | None = None, with_frame: bool = True) -> PlanResult:
        """Best action sequence from ``current``; the cost compares predictions with ``s0``
        (the episode's first view; defaults to ``current``). Same inputs and seed, same plan."""
        cfg = (config or self.config).validate()
        t0 = time.perf_counter()
        need_frames = self.cost.needs_frames
        roll = self.model.bind(current, need_frames=need_frames, need_states=self.cost.needs_states)
        score_of = self.cost.bind(s0 if s0 is not None else current)
        spent = {"model": 0.0, "cost": 0.0}

        def score(actions):
            t = time.perf_counter()
            r = roll(actions)
            spent["model"] += time.perf_counter() - t
            t = time.perf_counter()
            s = score_of(r)
            spent["cost"] += time.perf_counter() - t
            return s

        g = torch.Generator().manual_seed(int(seed))
        res = cem(score, cfg, generator=g, device=self.device)
        frame = None
        if with_frame:
            # one more rollout of the winner, with frames even when the cost did not need them
            r = self.model.bind(current, need_frames=True, need_states=False)(res.actions.unsqueeze(0))
            frame = (r.frames[0].clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
        total = time.perf_counter() - t0
        return PlanResult(
            actions=res.actions.cpu().numpy().astype(np.float32), score=res.score, final_frame=frame,
            iteration_best=res.iteration_best,
            timing={"total_s": total, "model_s": spent["model"], "cost_s": spent["cost"]},
            versions={"model": f"{self.model.name}:{self.model.version}", "cost": self.cost.version},
            config=cfg.to_dict(),
        )


@dataclass
class EpisodeResult:
    success: bool
    success_step: int | None  # first step at which the task's success check held
    steps: int
    plans: int
    plan_scores: list[float]
    plan_seconds: list[float]
    frames: np.ndarray = field(repr=False, default=None)  # (T+1, V, H, W, 3) executed views

    def to_dict(self) -> dict:
        return {"success": self.success, "success_step": self.success_step, "steps": self.steps,
                "plans": self.plans, "plan_scores": [round(s, 4) for s in self.plan_scores],
                "plan_seconds": [round(s, 2) for s in self.plan_seconds]}


def run_task_episode(env, task, planner: Planner, seed: int, stop_on_success: bool = True) -> EpisodeResult:
    """The simulation protocol: start state from the task, plan, execute (open-loop for the sim
    preset; replanning every k steps otherwise), success checked after every step."""
    cfg = planner.config
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed, options={"layout": task.start(rng)})
    q0 = info["state"].copy()
    first = Observation(obs["image"], env.get_state(), q0)
    frames = [obs["image"]]
    step, plans, scores, secs = 0, 0, [], []
    success_step = None
    execute = cfg.replan_every or cfg.horizon
    while step < cfg.episode_steps and success_step is None:
        current = Observation(obs["image"], env.get_state(), info["state"].copy())
        res = planner.plan(current, first if cfg.fix_s0 else current, seed=seed * 1000 + plans, with_frame=False)
        plans += 1
        scores.append(res.score)
        secs.append(res.timing["total_s"])
        for a in res.actions[:execute]:
            obs, _, _, _, info = env.step(a)
            frames.append(obs["image"])
            step += 1
            if task.success(q0, info["state"]) and success_step is None:
                success_step = step
                if stop_on_success:
                    break
            if step >= cfg.episode_steps:
                break
    return EpisodeResult(success_step is not None, success_step, step, plans, scores, secs, np.stack(frames))
