"""The plan service behind POST /api/plan: it owns the planning models (loaded once, in a planner
process of their own, with their versions) and a bounded queue of plans.

Why a process of its own: the request thread pool and the interpreter lock are shared with the
annotator routes; a plan is seconds of small torch calls, and run in a thread of the server it slowed
every annotator call (benchmarks/plan_saturation.py measures it). Here a request takes a slot first
(``admit``, before its body is read); when every slot is taken the route answers 429 with a
Retry-After estimated from recent plan times. A dispatcher thread hands one job at a time to the
planner process and waits for its answer. A request whose client went away is cancelled: a queued
plan is skipped, a running one stops at its next CEM iteration. If the planner process dies, the
plan it ran fails with a message and the next plan starts a new one.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import math
import multiprocessing as mp
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch and the models load in the planner process only
    from lorel.plan import LearnedDynamics
    from lorel.plan.factory import LoadedReward

log = logging.getLogger("lorel.app.plan")

TRAIN_DYNAMICS = "lorel dynamics train --snapshot SNAPSHOT --out data/checkpoints/dynamics-small"
TRAIN_REWARD = "lorel reward train --snapshot SNAPSHOT --out data/checkpoints/reward-small"
_TEXT_CACHE = 1000  # instructions whose embedding (inside their cost) the planner process keeps
_POLL_S = 0.05


class QueueFull(Exception):
    def __init__(self, retry_after: int, capacity: int):
        super().__init__(f"the planner is busy ({capacity} plan(s) queued or running); retry in about "
                         f"{retry_after} s")
        self.retry_after = retry_after


class PlanCancelled(Exception):
    """The client went away; the plan was dropped."""


class PlanFailed(Exception):
    """The planner process raised or died; the message says how."""


@dataclass
class PlanModels:
    dynamics: LearnedDynamics | None = None
    reward: LoadedReward | None = None
    problems: list[str] = field(default_factory=list)


@dataclass
class ModelInfo:
    """What the server side needs to know of the models the planner process holds."""

    problems: list[str] = field(default_factory=list)
    versions: dict[str, str] = field(default_factory=dict)
    views: int = 0
    image_size: int = 0

    @property
    def ready(self) -> bool:
        return not self.problems and self.views > 0


def load_plan_models(settings) -> PlanModels:
    """Both models from settings.dynamics_checkpoint / settings.reward_checkpoint; problems recorded, not
    raised, so a service without models still serves annotators and says which command makes them."""
    pm = PlanModels()
    if not settings.dynamics_checkpoint:
        pm.problems.append(f"no dynamics model configured: train one with `{TRAIN_DYNAMICS}` and set "
                           "LOREL_DYNAMICS_CHECKPOINT to that folder")
    if not settings.reward_checkpoint:
        pm.problems.append(f"no reward model configured: train one with `{TRAIN_REWARD}` and set "
                           "LOREL_REWARD_CHECKPOINT to that folder")
    if not settings.dynamics_checkpoint and not settings.reward_checkpoint:
        return pm  # nothing to load: no torch import for a service that does not plan
    import torch

    from lorel.plan import LearnedDynamics
    from lorel.plan.factory import load_reward_for_planning

    device = "cuda" if torch.cuda.is_available() else "cpu"
    compile = bool(getattr(settings, "plan_compile", False))  # LOREL_PLAN_COMPILE
    if compile and device == "cpu":
        from lorel.core.loop import compiler_found

        if not compiler_found():
            log.warning("LOREL_PLAN_COMPILE is set but no C++ compiler is on PATH (torch.compile's CPU backend "
                        "needs one): planning eagerly")
            compile = False
    if settings.dynamics_checkpoint:
        try:
            pm.dynamics = LearnedDynamics.from_checkpoint(settings.dynamics_checkpoint, device, compile=compile)
        except (ValueError, OSError) as exc:
            pm.problems.append(f"dynamics model {settings.dynamics_checkpoint} could not be loaded ({exc}); "
                               f"train one with `{TRAIN_DYNAMICS}`")
    if settings.reward_checkpoint:
        try:
            pm.reward = load_reward_for_planning(settings.reward_checkpoint, device, cache_dir=settings.cache_dir,
                                                 compile=compile)
        except (ValueError, OSError, ImportError) as exc:
            pm.problems.append(f"reward model {settings.reward_checkpoint} could not be loaded ({exc}); "
                               f"train one with `{TRAIN_REWARD}`")
    if pm.dynamics is not None and pm.reward is not None:
        d, r = pm.dynamics, pm.reward.scorer
        if (d.views, d.image_size) != (r.views, r.image_size):
            pm.problems.append(f"the dynamics model sees {d.views} camera(s) at {d.image_size}px but the reward "
                               f"model {r.views} at {r.image_size}px; train both on the same snapshot")
    return pm


def model_info(pm: PlanModels) -> ModelInfo:
    info = ModelInfo(problems=list(pm.problems))
    if pm.dynamics is not None and pm.reward is not None:
        info.versions = {"dynamics": pm.dynamics.version, "reward": pm.reward.version}
        info.views, info.image_size = pm.dynamics.views, pm.dynamics.image_size
    return info


class Cancellable:
    """Wraps a cost so the plan stops (between CEM iterations) once ``is_cancelled()`` holds."""

    def __init__(self, inner, is_cancelled):
        self.inner, self.is_cancelled = inner, is_cancelled
        self.name, self.needs_frames, self.needs_states = inner.name, inner.needs_frames, inner.needs_states
        self.thread_safe = getattr(inner, "thread_safe", False)

    @property
    def version(self) -> str:
        return self.inner.version

    def bind(self, s0):
        score = self.inner.bind(s0)

        def checked(r):
            if self.is_cancelled():
                raise PlanCancelled()
            return score(r)

        return checked


def _planner_process(conn, settings, cancel) -> None:
    """The planner process: load the models, report them, then plan one job at a time until told to
    stop or until the server goes away (its end of the pipe closes)."""
    # before torch loads: at nice 19 on a busy machine, OpenMP threads spinning at barriers burn the slices the
    # other thread needs; passive waits made a 2-thread plan 2-4x faster there (benchmarks/plan_latency.py)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    threads = getattr(settings, "plan_threads", None)
    if threads:
        import torch

        torch.set_num_threads(int(threads))
    # planning is batch work; the annotators' requests are interactive and go first for the CPU
    os.nice(int(getattr(settings, "plan_nice", 0)))
    pm = load_plan_models(settings)
    conn.send(("loaded", model_info(pm)))
    if pm.problems:
        return
    from lorel.plan import PRESETS, Observation, Planner
    from lorel.plan.factory import build_cost

    precision = getattr(settings, "plan_precision", "auto")  # LOREL_PLAN_PRECISION
    if pm.dynamics.compiled:
        # compiling happens at the first call of each shape: pay it now for the default plan of this camera
        # count, not in the first caller's request (requests sent meanwhile wait in the queue)
        views, size = pm.dynamics.views, pm.dynamics.image_size
        blank = Observation(np.zeros((views, size, size, 3), np.uint8))
        cfg = PRESETS["robot" if views > 1 else "sim"].with_options(precision=precision)
        t = time.perf_counter()
        try:
            Planner(pm.dynamics, build_cost("lorel", instruction="warm up", reward=pm.reward), cfg,
                    device=pm.dynamics.device).plan(blank, blank, seed=0, config=cfg)
            log.info("planner compiled and warmed up in %.0f s", time.perf_counter() - t)
        except Exception as exc:  # noqa: BLE001 - a compiler problem must not cost the service its planner
            log.warning("compiling the planner failed (%s: %s): planning eagerly", type(exc).__name__, exc)
            pm = load_plan_models(settings.model_copy(update={"plan_compile": False}))

    costs: collections.OrderedDict = collections.OrderedDict()
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        job_id, instruction, current, first, cfg, seed, hand = msg
        try:
            cost = costs.get(instruction)
            if cost is None:
                cost = costs[instruction] = build_cost("lorel", instruction=instruction, reward=pm.reward)
                if len(costs) > _TEXT_CACHE:
                    costs.popitem(last=False)
            costs.move_to_end(instruction)
            cfg = cfg.with_options(precision=precision)
            planner = Planner(pm.dynamics, Cancellable(cost, lambda: cancel.value == job_id), cfg,
                              device=pm.dynamics.device)
            # one step of lorel.plan's MPC loop: the robot client executes the actions and asks again
            res = planner.plan(Observation(current, hand=hand), Observation(first), seed=seed, config=cfg)
            res.config["compiled"] = pm.dynamics.compiled
            conn.send(("done", job_id, res))
        except PlanCancelled:
            conn.send(("cancelled", job_id, None))
        except Exception as exc:  # noqa: BLE001 - the request gets the error, the process lives on
            conn.send(("failed", job_id, f"{type(exc).__name__}: {exc}"))


@dataclass
class PlanJob:
    instruction: str
    current: np.ndarray  # (V, H, W, 3) uint8
    first: np.ndarray
    config: object  # lorel.plan.CEMConfig
    seed: int
    hand: np.ndarray | None = None  # the hand's measured position (3,) in metres, if the client sent it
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
    def __init__(self, settings):
        self.settings = settings
        self.capacity = int(settings.plan_queue_size)
        self._info: ModelInfo | None = None
        self._load_lock = threading.Lock()
        self._ctx = mp.get_context("spawn")
        self._proc = None
        self._conn = None
        self._cancel = self._ctx.Value("q", -1, lock=False)  # id of the job the planner should drop
        self._slots = threading.BoundedSemaphore(self.capacity)
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._recent = collections.deque(maxlen=20)  # seconds of recent plans, for Retry-After
        self._next_id = 0
        self.stats = Stats()
        self.in_use = 0
        self._count_lock = threading.Lock()

    # -- models -------------------------------------------------------------
    def models(self) -> ModelInfo:
        """Loaded once (the app's lifespan, or the first request); later calls return the same."""
        if self._info is None:
            with self._load_lock:
                if self._info is None:
                    self._info = self._start_planner()
        return self._info

    @property
    def loaded(self) -> bool:
        return self._info is not None

    def _start_planner(self) -> ModelInfo:
        s = self.settings
        if not s.dynamics_checkpoint or not s.reward_checkpoint:
            info = model_info(load_plan_models(s))  # what is missing is known without loading anything
        else:
            parent, child = self._ctx.Pipe()
            proc = self._ctx.Process(target=_planner_process, args=(child, s, self._cancel), name="lorel-planner",
                                     daemon=True)
            proc.start()
            child.close()
            try:
                kind, info = parent.recv()
            except (EOFError, OSError):
                proc.join(5)
                info = ModelInfo(problems=[f"the planner process exited while loading the models (exit code "
                                           f"{proc.exitcode}); see the server log"])
            if info.ready:
                self._proc, self._conn = proc, parent
            else:
                proc.join(10)
        for p in info.problems:
            log.warning("plan endpoint unavailable: %s", p)
        return info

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
                "planner_pid": self._proc.pid if self._proc is not None and self._proc.is_alive() else None,
                "recent_plan_s": round(float(np.median(self._recent)), 4) if self._recent else None}

    # -- work -----------------------------------------------------------------
    def submit(self, job: PlanJob) -> concurrent.futures.Future:
        """Queue an admitted job; its slot is released when the job ends, however it ends."""
        if not self.models().ready:
            self.release()
            raise PlanFailed("; ".join(self.models().problems))
        with self._load_lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._dispatch, name="lorel-plan-dispatch", daemon=True)
                self._thread.start()
        self._jobs.put(job)
        return job.future

    def close(self, timeout: float = 10.0) -> None:
        t, self._thread = self._thread, None
        if t is not None:
            self._jobs.put(None)
            t.join(timeout)
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            try:
                conn.send(None)
            except OSError:
                pass
        if proc is not None:
            proc.join(timeout)
            if proc.is_alive():
                proc.terminate()
                proc.join(5)

    def _dispatch(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            result, error = None, None
            try:
                if job.cancelled.is_set():
                    raise PlanCancelled()
                t0 = time.perf_counter()
                result = self._run(job)
                self._recent.append(time.perf_counter() - t0)
                self.stats.completed += 1
            except PlanCancelled as exc:
                self.stats.cancelled += 1
                error = exc
            except Exception as exc:  # noqa: BLE001 - the request gets the error, the dispatcher lives on
                self.stats.failed += 1
                log.error("plan failed: %s", exc)
                error = exc if isinstance(exc, PlanFailed) else PlanFailed(f"{type(exc).__name__}: {exc}")
            # the slot is free before the caller hears back, so it may ask again at once
            self.release()
            if error is not None:
                job.future.set_exception(error)
            else:
                job.future.set_result(result)

    def _ensure_planner(self) -> None:
        if self._proc is None or not self._proc.is_alive():
            with self._load_lock:
                info = self._start_planner()  # the last one died: start another
            if not info.ready:
                raise PlanFailed("; ".join(info.problems))

    def _died(self, what: str) -> PlanFailed:
        proc = self._proc
        self._proc = self._conn = None
        if proc is not None:
            proc.join(5)
        code = proc.exitcode if proc is not None else None
        return PlanFailed(f"the planner process died {what} (exit code {code}); the next plan starts a new one")

    def _run(self, job: PlanJob):
        self._next_id += 1
        job_id = self._next_id
        msg = (job_id, job.instruction, job.current, job.first, job.config, job.seed, job.hand)
        self._ensure_planner()
        try:
            self._conn.send(msg)
        except (OSError, EOFError):  # it died between plans: nothing ran yet, so start another and send again
            self._died("between plans")
            self._ensure_planner()
            self._conn.send(msg)
        try:
            while not self._conn.poll(_POLL_S):
                if job.cancelled.is_set():
                    self._cancel.value = job_id
                if not self._proc.is_alive():
                    raise self._died("during the plan")
            kind, got, payload = self._conn.recv()
        except (OSError, EOFError) as exc:
            raise self._died("during the plan") from exc
        if got != job_id:
            raise PlanFailed(f"the planner answered job {got}, expected {job_id}")
        if kind == "done":
            return payload
        if kind == "cancelled":
            raise PlanCancelled()
        raise PlanFailed(payload)
