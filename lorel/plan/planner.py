"""A planner = rollout model + cost + CEM settings; the one MPC loop that executes its plans;
and the simulated-task episode runner of `lorel plan tasks` on top of that loop.

The evaluation (lorel/eval) and the plan service use the same two pieces: the service answers one
``Planner.plan`` per request (the robot client runs the loop on its side), the evaluation drives
``MPC`` once per trial."""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch

from ..core.precision import autocast, resolve_precision
from .cem import CEMConfig, cem
from .costs import Cost
from .models import Observation, RolloutModel

# fewer candidates than this per worker thread and a split batch costs more than it saves
MIN_CANDIDATES_PER_THREAD = 16

_pools: dict[tuple[int, int], ThreadPoolExecutor] = {}  # by (process id, threads): a forked child starts its own
_pools_lock = threading.Lock()


def candidate_pool(n: int) -> ThreadPoolExecutor:
    """``n`` worker threads with one torch thread each, started once per process and shared by all planners.

    Why threads with one torch thread each: a plan is many small operations (the recurrent cell's 20 steps,
    the elementwise work around the convolutions), and with two torch threads each of them pays OpenMP's
    fork and join; with passive waits (the plan service sets OMP_WAIT_POLICY=PASSIVE so that spinning
    threads do not take the annotators' CPU) a 200 x 20 x 3 plan at two threads took 1.6x as long as split
    into two halves on two threads of one torch thread each, which need no such synchronisation
    (docs/protocol.md, "Planner"; benchmarks/plan_latency.py)."""
    key = (os.getpid(), n)
    with _pools_lock:
        pool = _pools.get(key)
        if pool is not None:
            return pool
        outer = torch.get_num_threads()

        def one_torch_thread():
            torch.get_num_threads()  # torch sets a new thread's count lazily from the process-wide one: now,
            torch.set_num_threads(1)  # then one; this also sets the process-wide count, put back below

        pool = ThreadPoolExecutor(n, thread_name_prefix="lorel-plan", initializer=one_torch_thread)
        started = threading.Barrier(n + 1)  # every submit while all threads are busy starts one more
        waits = [pool.submit(started.wait, 60) for _ in range(n)]
        try:
            started.wait(60)
            for w in waits:
                w.result()
        finally:
            torch.set_num_threads(outer)  # this thread's count, and the one threads started later inherit
        _pools[key] = pool
        return pool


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
                 device: str | torch.device = "cpu", candidate_threads: int | None = None):
        """``candidate_threads``: on the CPU, score the candidates in that many parallel chunks, each on a
        worker thread with one torch thread (None: as many as torch's thread count; 1: one batch on torch's
        own threads). Only a model and a cost that are both ``thread_safe`` are split (the simulator is
        not, nor anything compiled), and never below MIN_CANDIDATES_PER_THREAD candidates a thread."""
        if candidate_threads is not None and candidate_threads < 1:
            raise ValueError(f"candidate_threads must be >= 1, got {candidate_threads}")
        self.candidate_threads = candidate_threads
        self.model = model
        self.cost = cost
        self.config = (config or CEMConfig()).validate()
        self.device = torch.device(device)
        # autocast follows the device the networks run on (a model on CUDA with CEM on the CPU; the
        # simulator model with the reward on CUDA)
        nets = [d for d in (getattr(model, "device", None), getattr(cost, "device", None)) if d is not None]
        self.compute_device = torch.device(nets[0]) if nets else self.device
        if self.config.action_dim != getattr(model, "action_dim", self.config.action_dim):
            raise ValueError(f"planner action_dim {self.config.action_dim} != model's {model.action_dim}")

    def threads_for(self, candidates: int) -> int:
        """How many worker threads score a batch of ``candidates`` (1: the calling thread alone)."""
        if self.compute_device.type != "cpu" or self.device.type != "cpu":
            return 1
        if not (getattr(self.model, "thread_safe", False) and getattr(self.cost, "thread_safe", False)):
            return 1
        n = self.candidate_threads or torch.get_num_threads()
        return max(1, min(n, candidates // MIN_CANDIDATES_PER_THREAD))

    def plan(self, current: Observation, s0: Observation | None = None, seed: int = 0,
             config: CEMConfig | None = None, with_frame: bool = True,
             generator: torch.Generator | None = None) -> PlanResult:
        """Best action sequence from ``current``; the cost compares predictions with ``s0``
        (the episode's first view; defaults to ``current``). Same inputs and seed, same plan.
        ``generator``, when given, is drawn from instead of a fresh one seeded with ``seed``.

        The rollouts and the cost run in ``config.precision`` (one autocast context for the whole plan,
        so weights are cast to bf16 once, not once per call); the scores CEM ranks are fp32."""
        cfg = (config or self.config).validate()
        precision = resolve_precision(cfg.precision, self.compute_device)
        t0 = time.perf_counter()
        spent = {"model": 0.0, "cost": 0.0}
        draws = cfg.latent_samples
        if draws > 1 and not getattr(self.model, "latent_dim", 0):
            raise ValueError(f"latent_samples {draws} needs a stochastic dynamics model (one with a latent code); "
                             f"the {self.model.name} model has none")
        with torch.inference_mode(), autocast(self.compute_device, precision):
            extra = {"latent_samples": draws} if draws > 1 else {}
            if cfg.hand_from != "observation":
                if not getattr(self.model, "hand_walk", False):
                    raise ValueError(f"hand_from {cfg.hand_from!r} is for a hand_walk dynamics model; the "
                                     f"{self.model.name} model has no hand walk")
                extra["hand_from"] = cfg.hand_from
            roll = self.model.bind(current, need_frames=self.cost.needs_frames, need_states=self.cost.needs_states,
                                   **extra)
            score_of = self.cost.bind(s0 if s0 is not None else current)

            def timed(actions):
                t0 = time.perf_counter()
                r = roll(actions)  # with several draws of z: (M * draws) frames, a candidate's draws adjacent
                t1 = time.perf_counter()
                s = score_of(r).float()
                if draws > 1:
                    s = s.view(-1, draws).mean(1)
                return s, t1 - t0, time.perf_counter() - t1

            def in_worker(actions):  # inference mode and autocast are per thread: enter them again
                with torch.inference_mode(), autocast(self.compute_device, precision):
                    return timed(actions)

            def score(actions):
                n = self.threads_for(actions.shape[0])
                if n == 1:
                    s, tm, tc = timed(actions)
                    spent["model"] += tm
                    spent["cost"] += tc
                    return s
                parts = list(candidate_pool(n).map(in_worker, actions.tensor_split(n)))
                # the chunks run side by side: the slowest one's share is the wall time spent
                spent["model"] += max(p[1] for p in parts)
                spent["cost"] += max(p[2] for p in parts)
                return torch.cat([p[0] for p in parts])

            g = generator if generator is not None else torch.Generator().manual_seed(int(seed))
            res = cem(score, cfg, generator=g, device=self.device)
            frame = None
            if with_frame:
                # one more rollout of the winner, with frames even when the cost did not need them
                r = self.model.bind(current, need_frames=True, need_states=False)(res.actions.unsqueeze(0))
                frame = (r.frames[0].float().clamp(0, 1) * 255).round().to(torch.uint8)
                frame = frame.permute(0, 2, 3, 1).cpu().numpy()
        total = time.perf_counter() - t0
        return PlanResult(
            actions=res.actions.cpu().numpy().astype(np.float32), score=res.score, final_frame=frame,
            iteration_best=res.iteration_best,
            timing={"total_s": total, "model_s": spent["model"], "cost_s": spent["cost"]},
            versions={"model": f"{self.model.name}:{self.model.version}", "cost": self.cost.version},
            config={**cfg.to_dict(), "precision": precision},  # what ran: "auto" resolved
        )


class MPC:
    """Model-predictive control with a planner: plan from the current view, execute the plan's first
    ``replan_every`` actions (all of them when it is None), plan again from the view reached then;
    a plan that runs out is followed by a new one. With ``fix_s0`` the cost keeps comparing with the
    episode's first view (the paper's R(s0, s, l)).

    Plans draw their random numbers either from one generator for the whole episode, or from a
    seed per plan (``seed * 1000 + plan index``, the rule the HTTP client in scripts/ follows too).
    """

    def __init__(self, planner: Planner):
        self.planner = planner
        self.config = planner.config

    def start(self, first: Observation, seed: int = 0, generator: torch.Generator | None = None) -> None:
        self.first = first
        self.seed = int(seed)
        self.generator = generator
        self.actions: np.ndarray | None = None
        self.plan_t0 = 0
        self.scores: list[float] = []
        self.seconds: list[float] = []

    @property
    def plans(self) -> int:
        return len(self.scores)

    def act(self, t: int, observe) -> np.ndarray:
        """The action for step ``t`` (0, 1, ... in order); ``observe()`` -> Observation is called
        only when a new plan is needed, so a caller renders only then."""
        k = self.config.replan_every
        due = self.actions is None or (k is not None and t - self.plan_t0 >= k) \
            or t - self.plan_t0 >= len(self.actions)
        if due:
            current = observe()
            res = self.planner.plan(current, self.first if self.config.fix_s0 else current,
                                    seed=self.seed * 1000 + self.plans, generator=self.generator, with_frame=False)
            self.actions, self.plan_t0 = res.actions, t
            self.scores.append(res.score)
            self.seconds.append(res.timing["total_s"])
        return self.actions[t - self.plan_t0]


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
    """The simulation protocol: start state from the task, then the MPC loop (open-loop for the sim
    preset; replanning every k steps otherwise), success checked after every step."""
    cfg = planner.config
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed, options={"layout": task.start(rng)})
    q0 = info["state"].copy()
    mpc = MPC(planner)
    mpc.start(Observation(obs["image"], env.get_state(), q0, env.hand), seed=seed)
    frames = [obs["image"]]
    success_step = None
    step = 0
    while step < cfg.episode_steps:
        a = mpc.act(step, lambda: Observation(obs["image"], env.get_state(), info["state"].copy(), info["hand"]))
        obs, _, _, _, info = env.step(a)
        frames.append(obs["image"])
        step += 1
        if success_step is None and task.success(q0, info["state"]):
            success_step = step
            if stop_on_success:
                break
    return EpisodeResult(success_step is not None, success_step, step, mpc.plans, mpc.scores, mpc.seconds,
                         np.stack(frames))
