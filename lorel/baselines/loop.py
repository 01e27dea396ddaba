"""The training loop both baselines share: set up, resume, step, log, evaluate, checkpoint.

An algorithm (lcbc.LCBC, lcrl.LCRL) supplies the model, its optimiser and
``train_step(step, generator) -> metrics``, ``validate() -> metrics`` and any
extra state to save (LCRL's target network); this loop owns everything else,
so the two read the same way and resume the same way.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..data.snapshot import Snapshot
from .common import (CONFIG, CURVE, METRICS, BaselineError, CommonConfig, LabelledTransitions, MetricsLog,
                     check_resumable, load_model, load_train_state, plot_curve, read_config, save_checkpoint,
                     step_generator)


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def train_loop(cfg: CommonConfig, algo_cls, resume: bool = False, text_encoder=None, keep_model: bool = False) -> dict:
    """Train ``algo_cls`` (LCBC or LCRL) as ``cfg`` says; returns a summary with the held-out metrics
    (and, with keep_model, the trained module itself under "model", for callers that go on using it)."""
    cfg.check()
    threads_before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, algo_cls, resume, text_encoder, keep_model)
    finally:
        torch.set_num_threads(threads_before)  # a library call must not leave the process single-threaded


def _train(cfg: CommonConfig, algo_cls, resume: bool, text_encoder, keep_model: bool) -> dict:
    device = torch.device(cfg.device)
    out = Path(cfg.out)
    snap = Snapshot(cfg.snapshot)
    if text_encoder is None:
        from ..text import load_text_encoder

        text_encoder = load_text_encoder(cfg.text_encoder, cfg.pooling)
    data = LabelledTransitions(snap, cfg, text_encoder)
    if len(data.train_rows) == 0:
        raise BaselineError(f"{snap.path}: no training episodes left after a {cfg.val_fraction} hold-out")

    torch.manual_seed(cfg.seed)
    algo = algo_cls(cfg, data, device)
    log = MetricsLog(out / METRICS, ["step", "examples", "elapsed_s", *algo.train_fields, *algo.val_fields])
    start, elapsed0, running = 0, 0.0, {}
    has_ckpt = (out / CONFIG).exists()
    if has_ckpt and not resume:
        raise BaselineError(f"{out}: a checkpoint exists; pass --resume to continue it or choose another --out")
    if has_ckpt:
        prev = read_config(out)
        check_resumable(prev, cfg, algo.method, snap.content_hash, out)
        state = load_train_state(out)
        model, _ = load_model(out, device)
        algo.model.load_state_dict(model.state_dict())
        algo.opt.load_state_dict(state["optimizer"])
        algo.load_extra_state(state.get("extra", {}))
        start = int(state["step"])
        elapsed0 = float(state.get("elapsed_s", 0.0))
        running = {k: list(v) for k, v in state.get("running", {}).items()}
        log.truncate(start)

    reference = algo.reference()  # constant-predictor numbers the held-out loss is read against
    meta = {
        "method": algo.method,
        "snapshot": str(snap.path), "snapshot_hash": snap.content_hash, "episodes": int(len(snap)),
        "cameras": snap.cameras, "data": data.describe(),
        "split": {"val_fraction": cfg.val_fraction, "split_seed": cfg.split_seed},
        "text_encoder": {**text_encoder.describe(), "pooling": cfg.pooling},
        "train": {k: v for k, v in cfg.to_dict().items() if k not in ("out", "progress")},
        "reference": reference,
    }
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time() - elapsed0  # elapsed_s counts every session of the run
    started = time.time()  # max_minutes limits this session
    last_val: dict = {}
    if has_ckpt:
        last_val = read_config(out).get("val") or {}

    def checkpoint(step: int) -> None:
        elapsed = time.time() - t0
        save_checkpoint(out, algo.model, {**meta, "step": step, "elapsed_s": round(elapsed, 1), "val": last_val},
                        {"optimizer": algo.opt.state_dict(), "extra": algo.extra_state(), "elapsed_s": elapsed,
                         "running": running})
        plot(step)

    def plot(step: int) -> None:
        plot_curve(log, out / CURVE, f"{algo.method.upper()} on snapshot {snap.content_hash[:10]} "
                   f"({data.describe()['train_rows']} train labels), step {step}", algo.panels, algo.hlines(reference))

    bar = tqdm(total=cfg.steps, initial=start, desc=algo.method, unit="step", disable=not cfg.progress)
    step = start
    stopped_early = False
    algo.model.train()
    while step < cfg.steps:
        metrics = algo.train_step(step, step_generator(cfg.seed, step))
        for k, v in metrics.items():
            if not math.isfinite(v):
                raise BaselineError(f"{algo.method}: {k} became {v} at step {step}; lower --lr")
            running.setdefault(k, []).append(float(v))
        step += 1
        bar.update(1)
        timeout = cfg.max_minutes > 0 and (time.time() - started) > cfg.max_minutes * 60
        done = step >= cfg.steps or timeout
        if step % cfg.log_every == 0 or done:
            row = {"step": step, "examples": step * cfg.batch_size, "elapsed_s": round(time.time() - t0, 1)}
            row.update({k: _fmt(float(np.mean(v))) for k, v in running.items() if v})
            running = {}
            if step % cfg.eval_every == 0 or done:
                if len(data.val_rows):
                    last_val = {k: float(v) for k, v in algo.validate().items()}
                    algo.model.train()
                    row.update({k: _fmt(v) for k, v in last_val.items()})
                    bar.set_postfix({k: f"{v:.4g}" for k, v in list(last_val.items())[:2]})
            log.append(row)
        if step % cfg.ckpt_every == 0 or done:
            checkpoint(step)
        if timeout and step < cfg.steps:
            stopped_early = True
            break
    bar.close()
    if start == cfg.steps and not (out / CONFIG).exists():
        checkpoint(step)  # steps=0: an untrained checkpoint (useful as a sanity baseline)
    result = {"out": str(out), "method": algo.method, "step": step, "steps": cfg.steps,
              "stopped_early": stopped_early, "elapsed_s": round(time.time() - t0, 1), "data": data.describe(),
              "val": last_val, "reference": reference}
    if keep_model:
        result["model"] = algo.model.eval()
    return result
