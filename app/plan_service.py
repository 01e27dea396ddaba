"""The plan service behind POST /api/plan: it owns the planning models (loaded once, with their
versions), and runs plans on its own worker thread behind a bounded queue.

Why a worker of its own: the request thread pool is shared with the annotator routes, so a plan
request must never hold one of its threads while it waits or plans. A request takes a slot first
(``admit``, before its body is read); when every slot is taken the route answers 429 with a
Retry-After estimated from recent plan times. A request whose client went away is cancelled: a
queued plan is skipped, a running one stops at its next CEM iteration.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from lorel.plan import Cost, LearnedDynamics, Observation, Planner, PlanResult
from lorel.plan.cem import CEMConfig
from lorel.plan.factory import LoadedReward, build_cost, load_reward_for_planning

log = logging.getLogger("lorel.app.plan")

TRAIN_DYNAMICS = "lorel dynamics train --snapshot SNAPSHOT --out data/checkpoints/dynamics-small"
TRAIN_REWARD = "lorel reward train --snapshot SNAPSHOT --out data/checkpoints/reward-small"
_TEXT_CACHE = 1000  # instructions whose embedding (inside their cost) is kept


class QueueFull(Exception):
    def __init__(self, retry_after: int, capacity: int):
        super().__init__(f"the planner is busy ({capacity} plan(s) queued or running); retry in about "
                         f"{retry_after} s")
        self.retry_after = retry_after


class PlanCancelled(Exception):
    """The client went away; the plan was dropped."""


@dataclass
class PlanModels:
    dynamics: LearnedDynamics | None = None
    reward: LoadedReward | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def ready(self) -> bool:
        return self.dynamics is not None and self.reward is not None and not self.problems

    @property
    def versions(self) -> dict[str, str]:
        return {"dynamics": self.dynamics.version if self.dynamics else "",
                "reward": self.reward.version if self.reward else ""}


def load_plan_models(settings) -> PlanModels:
    """Both models from settings.dynamics_checkpoint / settings.reward_checkpoint; problems recorded, not
    raised, so a service without models still serves annotators and says which command makes them."""
    import torch

    device = "cuda" if torch.cuda.is_available() else "cpu"
    pm = PlanModels()
    if not settings.dynamics_checkpoint:
        pm.problems.append(f"no dynamics model configured: train one with `{TRAIN_DYNAMICS}` and set "
                           "LOREL_DYNAMICS_CHECKPOINT to that folder")
    else:
        try:
            pm.dynamics = LearnedDynamics.from_checkpoint(settings.dynamics_checkpoint, device)
        except (ValueError, OSError) as exc:
            pm.problems.append(f"dynamics model {settings.dynamics_checkpoint} could not be loaded ({exc}); "
                               f"train one with `{TRAIN_DYNAMICS}`")
    if not settings.reward_checkpoint:
        pm.problems.append(f"no reward model configured: train one with `{TRAIN_REWARD}` and set "
                           "LOREL_REWARD_CHECKPOINT to that folder")
    else:
        try:
            pm.reward = load_reward_for_planning(settings.reward_checkpoint, device, cache_dir=settings.cache_dir)
        except (ValueError, OSError, ImportError) as exc:
            pm.problems.append(f"reward model {settings.reward_checkpoint} could not be loaded ({exc}); "
                               f"train one with `{TRAIN_REWARD}`")
    if pm.dynamics is not None and pm.reward is not None:
        d, r = pm.dynamics, pm.reward.scorer
        if (d.views, d.image_size) != (r.views, r.image_size):
            pm.problems.append(f"the dynamics model sees {d.views} camera(s) at {d.image_size}px but the reward "
                               f"model {r.views} at {r.image_size}px; train both on the same snapshot")
    for p in pm.problems:
        log.warning("plan endpoint unavailable: %s", p)
    return pm


class _Cancellable(Cost):
    """A cost that stops the plan (between CEM iterations) once its request is cancelled."""

    def __init__(self, inner: Cost, cancelled: threading.Event):
        self.inner, self.cancelled = inner, cancelled
        self.name, self.needs_frames, self.needs_states = inner.name, inner.needs_frames, inner.needs_states

    @property
    def version(self) -> str:
        return self.inner.version

    def bind(self, s0):
        score = self.inner.bind(s0)

        def checked(r):
            if self.cancelled.is_set():
                raise PlanCancelled()
            return score(r)

        return checked


@dataclass
class PlanJob:
    instruction: str
    current: np.ndarray  # (V, H, W, 3) uint8
    first: np.ndarray
    config: CEMConfig
    seed: int
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)
    cancelled: threading.Event = field(default_factory=threading.Event)

    def cancel(self) -> None:
        self.cancelled.set()


@dataclass
class Stats:
    completed: int = 0
    cancelled: int = 0
    failed: int = 0
    refused: int = 0


class PlanService:
    def __init__(self, settings, loader=load_plan_models):
        self.settings = settings
        self.capacity = int(settings.plan_queue_size)
        self._loader = loader
        self._models: PlanModels | None = None
        self._load_lock = threading.Lock()
        self._slots = threading.BoundedSemaphore(self.capacity)
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._start_lock = threading.Lock()
        self._costs: collections.OrderedDict[str, Cost] = collections.OrderedDict()  # worker thread only
        self._recent = collections.deque(maxlen=20)  # seconds of recent plans, for Retry-After
        self.stats = Stats()
        self.in_use = 0
        self._count_lock = threading.Lock()

    # -- models -------------------------------------------------------------
    def models(self) -> PlanModels:
        """Loaded once (the app's lifespan, or the first request); later calls return the same."""
        if self._models is None:
            with self._load_lock:
                if self._models is None:
                    self._models = self._loader(self.settings)
        return self._models

    @property
    def loaded(self) -> bool:
        return self._models is not None

    # -- admission ----------------------------------------------------------
    def admit(self) -> None:
        """Take a slot or raise QueueFull. Every admitted request must end in submit() or release()."""
        if not self._slots.acquire(blocking=False):
            with self._count_lock:
                self.stats.refused += 1
            raise QueueFull(self.retry_after(), self.capacity)
        with self._count_lock:
            self.in_use += 1

    def release(self) -> None:
        with self._count_lock:
            self.in_use -= 1
        self._slots.release()

    def retry_after(self) -> int:
        typical = float(np.median(self._recent)) if self._recent else 1.0
        return max(1, min(60, math.ceil(typical * max(1, self.in_use))))

    def status(self) -> dict:
        return {"ready": self.loaded and self.models().ready, "capacity": self.capacity, "in_use": self.in_use,
                "completed": self.stats.completed, "cancelled": self.stats.cancelled, "failed": self.stats.failed,
                "refused": self.stats.refused,
                "recent_plan_s": round(float(np.median(self._recent)), 4) if self._recent else None}

    # -- work -----------------------------------------------------------------
    def submit(self, job: PlanJob) -> concurrent.futures.Future:
        """Queue an admitted job; its slot is released when the job ends, however it ends."""
        self._ensure_worker()
        self._jobs.put(job)
        return job.future

    def _ensure_worker(self) -> None:
        with self._start_lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._work, name="lorel-planner", daemon=True)
                self._thread.start()

    def close(self, timeout: float = 10.0) -> None:
        with self._start_lock:
            t, self._thread = self._thread, None
        if t is not None:
            self._jobs.put(None)
            t.join(timeout)

    def _work(self) -> None:
        threads = getattr(self.settings, "plan_threads", None)
        if threads:
            import torch

            torch.set_num_threads(int(threads))
        while True:
            job = self._jobs.get()
            if job is None:
                return
            result, error = None, None
            try:
                if job.cancelled.is_set():
                    raise PlanCancelled()
                t0 = time.perf_counter()
                result = self._plan(job)
                self._recent.append(time.perf_counter() - t0)
                self.stats.completed += 1
            except PlanCancelled as exc:
                self.stats.cancelled += 1
                error = exc
            except Exception as exc:  # noqa: BLE001 - the request gets the error, the worker lives on
                self.stats.failed += 1
                log.exception("plan failed")
                error = exc
            # the slot is free before the caller hears back, so it may ask again at once
            self.release()
            if error is not None:
                job.future.set_exception(error)
            else:
                job.future.set_result(result)

    def _cost(self, pm: PlanModels, instruction: str) -> Cost:
        cost = self._costs.get(instruction)
        if cost is None:
            cost = build_cost("lorel", instruction=instruction, reward=pm.reward)
            self._costs[instruction] = cost
            if len(self._costs) > _TEXT_CACHE:
                self._costs.popitem(last=False)
        else:
            self._costs.move_to_end(instruction)
        return cost

    def _plan(self, job: PlanJob) -> PlanResult:
        pm = self.models()
        cost = _Cancellable(self._cost(pm, job.instruction), job.cancelled)
        planner = Planner(pm.dynamics, cost, job.config, device=pm.dynamics.device)
        # one step of lorel.plan's MPC loop: the robot client executes the actions and asks again
        return planner.plan(Observation(job.current), Observation(job.first), seed=job.seed, config=job.config)
