"""The one training loop every model family plugs into (reward, dynamics, LCBC, LCRL).

A family is a small object (see ``Family``): its model and optimiser, ``train_step``,
``validate``, what goes into config.json, any extra state to resume (LCRL's target
network), the columns and panels of its learning curve and the validation metric
that picks ``best/``. This loop owns everything else, once:

* the episode split (lorel.core.split), the snapshot and the device;
* DistributedDataParallel under ``torchrun`` (gloo on CPU, NCCL on GPUs): each rank
  draws its own batches, gradients are all-reduced, rank 0 validates and writes,
  and the replicas are checked equal at the end;
* random streams: before step k the global torch RNG (dropout, augmentation) is
  seeded from (seed, k, rank) and the step gets its own torch and numpy
  generators from the same seed, so a resumed run takes exactly the batches of
  an uninterrupted one and no RNG state needs saving;
* a time limit (``max_minutes``) and a step limit (``stop_after``) for this
  invocation; ``resume`` continues ``last/`` exactly;
* the fast path (issue 10), once for every family: ``precision`` ("auto": bf16 autocast where the
  CPU or GPU has bf16 matrix units, lorel.core.precision; fp32 master weights), channels-last
  weights, cudnn autotuning on CUDA, and batches prepared one step ahead in a background thread
  for a family that splits its step into ``fetch`` (indices, gather, host-to-device copy) and
  ``train_step`` (augmentation, forward, backward, optimiser);
* checkpoints (lorel.core.checkpoint), metrics.csv and learning_curve.png
  (lorel.core.metrics), a tqdm bar, and at the end the test-split figures of the
  ``best/`` checkpoint in summary.json.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar, Protocol

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from ..data.snapshot import Snapshot
from .atomic import atomic_write_text
from .checkpoint import (CheckpointError, find_checkpoint, has_checkpoint, load_train_state, read_config,
                         read_weights, save_checkpoint)
from .dist import DistInfo, any_rank, dist_info, init_distributed, pick_device, replica_check, step_seed
from .metrics import CURVE, METRICS, MetricsLog, plot_learning_curve
from .nets import set_fast_conv_backward
from .precision import PRECISIONS, autocast, describe_precision, resolve_precision
from .split import EpisodeSplit, split_episodes


class TrainingError(ValueError):
    """A training run that cannot start or go on (the message names the file or setting)."""


# torch.compile cost 110 s on this project's 2-core CPU (under load) for the reward model and made its bf16
# step about 2.3x faster (benchmarks/train_speed.py --compile), so it pays back after a few hundred steps;
# "auto" compiles a family that says ``compile_pays`` when the run has at least this many steps left
# (never the short runs of the tests).
COMPILE_MIN_STEPS = 300


def compiler_found() -> bool:
    """torch.compile's CPU backend builds C++ kernels: it needs a compiler on PATH."""
    import shutil

    return any(shutil.which(c) for c in ("g++", "c++", "clang++", "cc"))


def want_compile(mode: str, steps_left: int, device: torch.device, distributed: bool, pays: bool = True) -> bool:
    """pays: the family's ``compile_pays`` (measured: the reward's whole model, the dynamics model's decoder
    only, lorel.dynamics.model.DecoderCompiled; its 20-step GRU loop took 400 s to compile here and ran no
    faster)."""
    if mode == "off":
        return False
    if mode == "on":
        if device.type == "cpu" and not compiler_found():
            raise TrainingError("compile=on needs a C++ compiler (g++, c++, clang++ or cc) on PATH for torch.compile "
                                "on CPU; install one or pass --compile off")
        return True
    return (pays and steps_left >= COMPILE_MIN_STEPS and device.type in ("cpu", "cuda") and not distributed
            and (device.type == "cuda" or compiler_found()))


@dataclass
class RunConfig:
    """What every training run has. Families subclass it and may change the defaults."""

    snapshot: str = ""  # dataset snapshot folder
    out: str = ""  # run folder: best/, last/, metrics.csv, learning_curve.png, summary.json
    steps: int = 1000
    seed: int = 0
    val_fraction: float = 0.1  # validation episodes (choose best/)
    test_fraction: float = 0.1  # test episodes (reported only)
    split_seed: int = 0
    eval_every: int = 250
    log_every: int = 0  # 0 = at every evaluation
    ckpt_every: int = 0  # 0 = at every evaluation
    max_minutes: float = 0.0  # stop (and save) after this wall time in this invocation; 0 = no limit
    stop_after: int = 0  # stop (and save) after this many steps in this invocation; 0 = run to `steps`
    device: str = "auto"
    threads: int = 0  # torch CPU threads; 0 = leave as is
    resume: bool = False  # continue the run in `out` exactly
    progress: bool = True
    precision: str = "auto"  # auto (bf16 where the hardware has it), bf16 or fp32 (lorel.core.precision)
    channels_last: bool = True  # conv weights in channels-last memory order (faster convolutions)
    fast_conv_backward: bool = True  # lorel.core.nets convs: tiny outputs as matmuls, transposed-conv bias apart
    fused_optimizer: bool = True  # Adam as one fused kernel over all parameters (set_fused_adam)
    prefetch: bool = True  # prepare the next batch in a background thread while this step runs (prefetch_pays)
    compile: str = "auto"  # torch.compile the training model: auto (long runs, see COMPILE_MIN_STEPS), on, off
    ema: float = 0.0  # decay of a moving average of the weights (e.g. 0.999) validated, saved, tested; 0 = off

    CHOICES: ClassVar[dict] = {"precision": PRECISIONS, "compile": ("auto", "on", "off")}
    # settings a resumed run may change; every other one must equal the checkpoint's
    RESUMABLE: ClassVar[tuple[str, ...]] = ("snapshot", "out", "steps", "eval_every", "log_every", "ckpt_every",
                                            "max_minutes", "stop_after", "device", "threads", "resume", "progress",
                                            "precision", "channels_last", "fast_conv_backward", "fused_optimizer",
                                            "prefetch", "compile")

    def check(self) -> None:
        if not self.snapshot:
            raise TrainingError("no snapshot given (--snapshot)")
        if not self.out:
            raise TrainingError("no run folder given (--out)")
        if self.steps < 0:
            raise TrainingError(f"steps must be >= 0, got {self.steps}")
        for name in ("eval_every", "log_every", "ckpt_every", "stop_after", "threads"):
            if getattr(self, name) < 0:
                raise TrainingError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.eval_every < 1:
            raise TrainingError("eval_every must be >= 1")
        if self.compile not in ("auto", "on", "off"):
            raise TrainingError(f"compile must be auto, on or off, got {self.compile!r}")
        if self.precision not in PRECISIONS:
            raise TrainingError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if not 0.0 <= self.ema < 1.0:
            raise TrainingError(f"ema must be in [0, 1) (0 = off), got {self.ema}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class StepRNG:
    """The random streams of one step on one rank (the global torch RNG is seeded from the same seed)."""

    seed: int
    torch: torch.Generator
    numpy: np.random.Generator

    @classmethod
    def of(cls, seed: int) -> "StepRNG":
        """Fresh torch and numpy generators, both seeded with ``seed`` (lorel.core.dist.step_seed)."""
        return cls(seed, torch.Generator().manual_seed(seed), np.random.default_rng(seed))


@dataclass
class RunContext:
    """What a family is built from."""

    cfg: Any
    snapshot: Snapshot
    split: EpisodeSplit
    device: torch.device
    info: DistInfo
    out: Path
    precision: str = "fp32"  # resolved: "bf16" or "fp32"

    def autocast(self):
        """The context a family runs its forward pass and loss in (not the backward pass)."""
        return autocast(self.device, self.precision)


class Family(Protocol):
    name: str  # checkpoint "family": reward, dynamics, lcbc, lcrl
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    train_fields: list[str]  # what train_step returns (averaged over a log interval)
    val_fields: list[str]  # what validate returns (written with a val_ prefix; test_ at the end)
    panels: list[tuple[str, list[str]]]  # learning-curve panels: (y label, columns)
    select: str  # the validation metric (without val_) that picks best/
    select_mode: str  # "max" or "min"
    examples_per_step: int  # samples of one step over all ranks

    def train_step(self, net: torch.nn.Module, step: int, rng: StepRNG) -> dict[str, float]: ...
    # Optional: a family that defines ``fetch(step, rng) -> batch`` gets ``train_step(net, step, rng, batch)``;
    # fetch must use only ``rng`` (never the global RNG): it may run in a background thread one step ahead.
    def validate(self, split: str) -> dict[str, float]: ...
    def checkpoint_config(self) -> dict: ...
    def extra_state(self) -> dict: ...
    def load_extra_state(self, state: dict) -> None: ...


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _better(new: float, old: float | None, mode: str) -> bool:
    if not math.isfinite(new):
        return False
    return old is None or (new > old if mode == "max" else new < old)


def check_resumable(prev: dict, cfg: RunConfig, family: str, snapshot_hash: str, where: Path) -> None:
    """A run continues only what it started: same family, snapshot and settings (but cfg.RESUMABLE)."""
    if prev.get("family") != family:
        raise CheckpointError(f"{where}: holds a {prev.get('family')!r} run, not {family!r}")
    old_hash = str(prev.get("snapshot", {}).get("content_hash", ""))
    if old_hash != snapshot_hash:
        raise CheckpointError(f"{where}: was trained on snapshot {old_hash[:12]}, not {snapshot_hash[:12]} "
                              f"({cfg.snapshot})")
    old = prev.get("train", {})
    for f in dataclasses.fields(cfg):
        if f.name in cfg.RESUMABLE or f.name not in old:
            continue
        new = getattr(cfg, f.name)
        new = list(new) if isinstance(new, tuple) else new
        if old[f.name] != new:
            raise CheckpointError(f"{where}: cannot resume with {f.name}={getattr(cfg, f.name)!r}; the run used "
                                  f"{old[f.name]!r}")


def run_training(cfg: RunConfig, make_family: Callable[[RunContext], Family], *,
                 keep_model: bool = False) -> dict:
    """Train the family ``make_family`` builds, as ``cfg`` says; returns the run's summary (also summary.json).

    keep_model: the trained module (last weights, eval mode) under "model", for callers that go on using it.
    """
    cfg.check()
    threads_before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    info = dist_info()
    device = pick_device(cfg.device, info.local_rank)
    created = init_distributed(info, device)
    try:
        return _Runner(cfg, make_family, info, device).run(keep_model)
    finally:
        if created and dist.is_initialized():
            dist.destroy_process_group()
        torch.set_num_threads(threads_before)  # a library call must not leave the process single-threaded


def build_family(cfg: RunConfig, make_family: Callable[[RunContext], Family], info: DistInfo | None = None,
                 device: torch.device | None = None) -> tuple[Family, RunContext]:
    """A family set up as a run sets it up (split, seed, device, precision, channels-last, cudnn autotuning):
    the training loop's own set-up, and for benchmarks and tools that step a family themselves (they leave out
    info and device: then this process's, and cfg.threads torch threads if set)."""
    if info is None:
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        info = dist_info()
    device = device if device is not None else pick_device(cfg.device, info.local_rank)
    snap = Snapshot(cfg.snapshot)
    split = split_episodes(len(snap), cfg.val_fraction, cfg.test_fraction, cfg.split_seed)
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    ctx = RunContext(cfg, snap, split, device, info, Path(cfg.out) if cfg.out else None,
                     resolve_precision(cfg.precision, device))
    fam = make_family(ctx)
    if cfg.channels_last:
        fam.model.to(memory_format=torch.channels_last)
    set_fast_conv_backward(fam.model, cfg.fast_conv_backward)
    set_fused_adam(fam.opt, cfg.fused_optimizer, device)
    return fam, ctx


def usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def prefetch_pays(device: torch.device, threads: int | None = None) -> bool:
    """Whether preparing the next batch in a background thread gains: on a GPU (the CPU is free while it
    computes), and on the CPU when torch's threads leave a core for it. With every core in torch's pool the
    thread's work slows each parallel op: the fast reward step on this 2-core machine took 98.5 ms with it
    against 78.1 ms without at two threads, and 121.6 against 124.6 ms at one (benchmarks/train_speed.py's
    families; the run's ``prefetch`` setting can only turn it off). Two trainings side by side at one thread
    each, as scripts/reproduce.sh runs them, still prefetch: another process's use of the spare core is not
    seen here."""
    if device.type != "cpu":
        return True
    return (threads or torch.get_num_threads()) < usable_cpus()


FUSED_DEVICES = ("cpu", "cuda")  # where torch has the fused Adam kernel


def set_fused_adam(opt: torch.optim.Optimizer, on: bool, device: torch.device) -> None:
    """Make an Adam / AdamW take its step as one fused kernel over all parameters (``on``) or as torch's
    default multi-tensor step. Same update up to rounding; on the reward's 3.6 M parameters at one thread here
    2.8 ms a step against 16 ms. Applied to the optimiser a family built, and again after a resumed run loads
    its saved state (which carries the old run's choice); other optimisers are left as they are."""
    if not isinstance(opt, (torch.optim.Adam, torch.optim.AdamW)):
        return
    on = bool(on) and device.type in FUSED_DEVICES and all(
        p.is_floating_point() and p.device.type == device.type for g in opt.param_groups for p in g["params"])
    for g in opt.param_groups:
        g["fused"] = True if on else None
        if on:
            g["foreach"] = None  # torch refuses foreach and fused together
    if on:  # the fused kernel wants each step count as a float32 tensor beside its parameter
        for p, st in opt.state.items():
            if torch.is_tensor(st.get("step")):
                st["step"] = st["step"].to(device=p.device, dtype=torch.float32)


class WeightAverage:
    """An exponential moving average of a model's floating-point weights and buffers (``RunConfig.ema``).

    After step t (1-based) the average moves towards the weights by 1 - min(decay, (1 + t) / (10 + t)), so the
    first steps are not held at the random initialisation. ``swapped()`` puts the average into the model for
    validation and saving and the trained weights back afterwards; the optimiser only ever sees the latter.
    """

    def __init__(self, model: torch.nn.Module, decay: float, average: dict[str, torch.Tensor] | None = None):
        self.decay = decay
        state = model.state_dict()
        self.keys = [k for k, v in state.items() if v.is_floating_point()]
        self.live = [state[k] for k in self.keys]  # views of the model's own tensors (updated in place)
        src = average if average is not None else state
        self.avg = [src[k].detach().to(v.device, v.dtype).clone() for k, v in zip(self.keys, self.live)]

    @torch.no_grad()
    def update(self, step: int) -> None:
        d = min(self.decay, (1.0 + step) / (10.0 + step))
        torch._foreach_lerp_(self.avg, self.live, 1.0 - d)

    @torch.no_grad()
    def load_into_model(self) -> None:
        for v, a in zip(self.live, self.avg):
            v.copy_(a)

    @contextmanager
    def swapped(self):
        """Yields a copy of the trained weights (name -> tensor) while the model holds the average."""
        kept = [v.detach().clone() for v in self.live]
        self.load_into_model()
        try:
            yield dict(zip(self.keys, kept))
        finally:
            with torch.no_grad():
                for v, k in zip(self.live, kept):
                    v.copy_(k)


class _Runner:
    def __init__(self, cfg: RunConfig, make_family, info: DistInfo, device: torch.device):
        self.cfg, self.info, self.device = cfg, info, device
        self.out = Path(cfg.out)
        self.fam, ctx = build_family(cfg, make_family, info, device)
        self.snap, self.split, self.precision = ctx.snapshot, ctx.split, ctx.precision
        self.log = MetricsLog(self.out / METRICS, ["step", "examples", "elapsed_s", *self.fam.train_fields,
                                                   *(f"val_{k}" for k in self.fam.val_fields)])
        self.step, self.elapsed0 = 0, 0.0
        self.prefetching = False  # set by run(): whether the next batch is prepared in a background thread
        self.running: dict[str, list[float]] = {}
        self.best: dict = {"step": None, "value": None, "metric": f"val_{self.fam.select}"}
        self.last_val: dict = {}
        self.average: WeightAverage | None = None  # RunConfig.ema
        self._prepare()
        if cfg.ema > 0 and self.average is None:
            self.average = WeightAverage(self.fam.model, cfg.ema)
        self.net = self.fam.model
        if info.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.net = DDP(self.fam.model, device_ids=[device.index] if device.type == "cuda" else None)
        self.eager = self.net
        self.compiled = want_compile(cfg.compile, cfg.steps - self.step, device, info.distributed,
                                     getattr(self.fam, "compile_pays", False))
        if self.compiled:  # a family may compile part of its model (compile_model), else torch.compile of it all
            compile_model = getattr(self.fam, "compile_model", torch.compile)
            self.net = compile_model(self.net)

    # -- run folder and resume ---------------------------------------------------------------------------------
    def _prepare(self) -> None:
        cfg, out = self.cfg, self.out
        if has_checkpoint(out, "last"):
            if not cfg.resume:
                raise CheckpointError(f"{out}: already holds a run; pass --resume to continue it or choose "
                                      "another --out")
            self._resume(find_checkpoint(out, "last"))
        elif cfg.resume and (out / "config.json").is_file():
            raise CheckpointError(f"{out}: a checkpoint of an older layout (no last/); it cannot be resumed, "
                                  "start a new run in another folder")
        if self.info.is_main:
            out.mkdir(parents=True, exist_ok=True)
        if self.info.distributed:
            dist.barrier()

    def _resume(self, folder: Path) -> None:
        prev = read_config(folder)
        check_resumable(prev, self.cfg, self.fam.name, self.snap.content_hash, folder)
        if prev.get("world_size", 1) != self.info.world:
            raise CheckpointError(f"{folder}: saved with {prev.get('world_size', 1)} process(es), resuming with "
                                  f"{self.info.world}: the batches would differ")
        st = load_train_state(folder)
        weights = read_weights(folder, prev)
        if self.cfg.ema > 0:  # the files hold the average; the weights training goes on from are in the state
            if "trained_weights" not in st:
                raise CheckpointError(f"{folder}: trained without --ema; resume it without --ema or start a new run")
            self.fam.model.load_state_dict({**weights, **st["trained_weights"]})
            self.average = WeightAverage(self.fam.model, self.cfg.ema, weights)
        else:
            self.fam.model.load_state_dict(weights)
        self.fam.opt.load_state_dict(st["optimizer"])
        set_fused_adam(self.fam.opt, self.cfg.fused_optimizer, self.device)
        self.fam.load_extra_state(st.get("extra", {}))
        self.step, self.elapsed0 = int(st["step"]), float(st.get("elapsed_s", 0.0))
        self.running = {k: list(v) for k, v in st.get("running", {}).items()}
        self.best = dict(st.get("best", self.best))
        self.last_val = dict(prev.get("val") or {})
        if self.info.is_main:
            self.log.load(self.step)

    # -- checkpoints ---------------------------------------------------------------------------------------------
    def _config(self) -> dict:
        snap = self.snap
        source = {"path": str(snap.path), "content_hash": snap.content_hash}
        if getattr(snap, "mug_slides", None) is not None:  # the scene variant its episodes came from
            source["mug_slides"] = snap.mug_slides
        return {"family": self.fam.name, **self.fam.checkpoint_config(),
                "snapshot": source, "cameras": snap.cameras,
                "episodes": len(snap), "split": self.split.describe(), "train": self.cfg.to_dict(),
                "step": self.step, "examples": self.step * self.fam.examples_per_step,
                "elapsed_s": round(self._elapsed(), 1), "world_size": self.info.world, "device": self.device.type,
                "val": self.last_val, "best": self.best}

    def _save(self, best: bool) -> None:
        if not self.info.is_main:
            return
        config = self._config()
        state = {"optimizer": self.fam.opt.state_dict(), "extra": self.fam.extra_state(), "running": self.running,
                 "elapsed_s": self._elapsed(), "best": self.best}
        with self._averaged() as trained:
            if trained is not None:  # what training goes on from: the files hold the average
                state["trained_weights"] = trained
            if best:
                save_checkpoint(self.out / "best", self.fam.model, config)
            save_checkpoint(self.out / "last", self.fam.model, config, train_state=state)
        self._plot()

    def _averaged(self):
        """The model holds the weight average inside this context (RunConfig.ema), else its trained weights; it
        yields a copy of the trained weights when averaging, else None."""
        return self.average.swapped() if self.average is not None else nullcontext()

    def _plot(self) -> None:
        fam = self.fam
        plot_learning_curve(self.log, self.out / CURVE, f"{fam.name} on snapshot {self.snap.content_hash[:10]}, "
                            f"step {self.step}", fam.panels, hlines=getattr(fam, "hlines", lambda: {})(),
                            best_step=self.best.get("step"), log_y=getattr(fam, "log_panels", ()))

    # -- the loop --------------------------------------------------------------------------------------------------
    def _elapsed(self) -> float:
        return self.elapsed0 + time.monotonic() - self._t0

    def _validate(self, split: str) -> dict[str, float]:
        with torch.no_grad(), autocast(self.device, self.precision):
            return {k: float(v) for k, v in self.fam.validate(split).items()}

    def _evaluate(self) -> bool:
        """Validation on rank 0; True if it beat the best so far."""
        fam = self.fam
        val = self._validate("val")
        fam.model.train()
        self.last_val = val
        value = val.get(fam.select, float("nan"))
        if _better(value, self.best.get("value"), fam.select_mode):
            self.best = {"step": self.step, "value": value, "metric": f"val_{fam.select}", "val": val}
            return True
        return False

    def _row(self, evaluate: bool) -> bool:
        row = {"step": self.step, "examples": self.step * self.fam.examples_per_step,
               "elapsed_s": round(self._elapsed(), 1)}
        row.update({k: _fmt(float(np.mean(v))) for k, v in self.running.items() if v})
        self.running = {}
        improved = False
        if evaluate:
            with self._averaged():
                improved = self._evaluate()
                row.update({f"val_{k}": _fmt(v) for k, v in self.last_val.items()})
                extra = getattr(self.fam, "extra_eval", None)
                if extra:
                    with torch.no_grad(), autocast(self.device, self.precision):
                        row.update({k: _fmt(float(v)) for k, v in extra().items()})
                    self.fam.model.train()
        self.log.append(row)
        return improved

    def _train_step(self, rng: StepRNG, *batch) -> dict:
        """One family step; under compile=auto a failure of torch.compile itself falls back to eager mode."""
        try:
            return self.fam.train_step(self.net, self.step, rng, *batch)
        except Exception as exc:  # noqa: BLE001 - only compiler failures are handled; others re-raise
            from_compiler = type(exc).__module__.startswith(("torch._dynamo", "torch._inductor"))
            if not (self.compiled and self.cfg.compile == "auto" and from_compiler):
                raise
            print(f"torch.compile failed ({type(exc).__name__}: {str(exc).splitlines()[0][:200]}); training on "
                  "in eager mode (--compile off skips it)")
            self.net, self.compiled = self.eager, False
            torch.manual_seed(rng.seed)
            return self.fam.train_step(self.net, self.step, rng, *batch)

    def run(self, keep_model: bool) -> dict:
        cfg, fam, info = self.cfg, self.fam, self.info
        self._t0 = time.monotonic()
        started, start = time.monotonic(), self.step
        every = cfg.eval_every
        log_every, ckpt_every = cfg.log_every or every, cfg.ckpt_every or every
        bar = tqdm(total=cfg.steps, initial=self.step, desc=fam.name, unit="step",
                   disable=not (cfg.progress and info.is_main))
        stopped = "steps"
        fam.model.train()
        fetch = getattr(fam, "fetch", None)
        self.prefetching = bool(fetch and cfg.prefetch and prefetch_pays(self.device))
        pool = ThreadPoolExecutor(1, thread_name_prefix="prefetch") if self.prefetching else None
        ahead: dict[int, Any] = {}  # step -> (rng, future) of the batch being prepared

        def prepare(k: int):
            s = step_seed(cfg.seed, k, info.rank)
            r = StepRNG.of(s)
            return r, (pool.submit(fetch, k, r) if pool else None)

        try:
            while self.step < cfg.steps:
                seed = step_seed(cfg.seed, self.step, info.rank)
                torch.manual_seed(seed)
                if fetch is None:
                    rng = StepRNG.of(seed)
                    metrics = self._train_step(rng)
                else:
                    rng, fut = ahead.pop(self.step, None) or prepare(self.step)
                    batch = fut.result() if fut is not None else fetch(self.step, rng)
                    if pool and self.step + 1 < cfg.steps:
                        ahead[self.step + 1] = prepare(self.step + 1)
                    metrics = self._train_step(rng, batch)
                if self.average is not None:
                    self.average.update(self.step + 1)
                for k, v in metrics.items():
                    if not math.isfinite(v):
                        raise TrainingError(f"{fam.name}: {k} became {v} at step {self.step}; lower --lr")
                    self.running.setdefault(k, []).append(float(v))
                self.step += 1
                bar.update(1)
                if metrics:
                    k0 = next(iter(metrics))
                    bar.set_postfix({k0: f"{metrics[k0]:.4g}"}, refresh=False)
                timed_out = cfg.max_minutes > 0 and time.monotonic() - started > cfg.max_minutes * 60
                stop = any_rank(timed_out or (cfg.stop_after > 0 and self.step - start >= cfg.stop_after),
                                info, self.device)
                done = self.step >= cfg.steps or stop
                improved = False
                if info.is_main and (self.step % log_every == 0 or self.step % every == 0 or done):
                    improved = self._row(self.step % every == 0 or done)
                if self.step % ckpt_every == 0 or done or improved:
                    self._save(best=improved)
                if info.distributed and (self.step % ckpt_every == 0 or self.step % every == 0 or done):
                    dist.barrier()
                if stop and self.step < cfg.steps:
                    stopped = "time" if timed_out else "stop_after"
                    break
        except KeyboardInterrupt:
            if not info.distributed and self.step > start:  # keep the work: --resume continues from here
                bar.close()
                print(f"interrupted at step {self.step}; saving {self.out / 'last'}")
                self._save(best=False)
            raise
        finally:
            bar.close()
            if pool:
                pool.shutdown(wait=True, cancel_futures=True)
        if info.is_main and not has_checkpoint(self.out, "last"):
            self._row(evaluate=bool(len(self.split.val)))  # steps=0: an untrained checkpoint, a sanity baseline
            self._save(best=True)
        summary = {"out": str(self.out), "family": fam.name, "step": self.step, "steps": cfg.steps,
                   "stopped": stopped, "stopped_early": stopped != "steps",
                   "elapsed_s": round(self._elapsed(), 1), "world_size": info.world, "device": self.device.type,
                   "arithmetic": {**describe_precision(self.device, self.precision),
                                  "channels_last": cfg.channels_last, "fast_conv_backward": cfg.fast_conv_backward,
                                  "fused_optimizer": bool(fam.opt.param_groups[0].get("fused")),
                                  "prefetch": self.prefetching, "compiled": self.compiled,
                                  "threads": torch.get_num_threads()},
                   "ema": cfg.ema,
                   "val": self.last_val, "best": self.best}
        if info.distributed:
            summary["ddp"] = replica_check(fam.model)
        if "left_prior" in (self.best.get("val") or {}):  # a classifier says whether best/ beat the class prior
            summary["left_prior"] = bool(self.best["val"]["left_prior"])
        if info.is_main:
            summary.update(self._test_figures())
            summary.update(getattr(fam, "summary", lambda: {})())
            atomic_write_text(self.out / "summary.json", _json(summary))
        if keep_model:  # in the layout a reloaded checkpoint has, so both compute alike
            if self.average is not None:  # the weights the checkpoints hold
                self.average.load_into_model()
            summary["model"] = fam.model.to(memory_format=torch.contiguous_format).eval()
        return summary

    def _test_figures(self) -> dict:
        """The best/ checkpoint on the test split: the held-out figures to report (not used for selection)."""
        if not len(self.split.test) or not has_checkpoint(self.out, "best"):
            return {}
        fam = self.fam
        folder = find_checkpoint(self.out, "best")
        current = {k: v.detach().clone() for k, v in fam.model.state_dict().items()}
        fam.model.load_state_dict(read_weights(folder, read_config(folder)))
        try:
            test = self._validate("test")
        finally:
            fam.model.load_state_dict(current)
            fam.model.train()
        return {"test": test, "test_step": self.best.get("step")}


def _json(obj) -> str:
    import json

    return json.dumps(obj, indent=2, default=lambda o: float(o) if isinstance(o, (np.floating, float)) else str(o))
