"""How LCBC and LCRL plug into the shared training loop (lorel.core.loop).

An algorithm (lcbc.LCBC, lcrl.LCRL) supplies the model, its optimiser, ``train_step``,
``validate(split)``, reference levels and any extra state to save (LCRL's target
network); ``BaselineFamily`` adds the labelled data and what config.json records.
"""

from __future__ import annotations

from ..core.loop import RunContext, run_training
from .common import BaselineError, CommonConfig, LabelledTransitions


def _family(algo_cls, text_encoder):
    def make(ctx: RunContext):
        cfg: CommonConfig = ctx.cfg
        enc = text_encoder
        if enc is None:
            from ..text import load_text_encoder

            enc = load_text_encoder(cfg.text_encoder, cfg.pooling)
        data = LabelledTransitions(ctx.snapshot, cfg, enc, ctx.split)
        algo = algo_cls(cfg, data, ctx.device)
        algo.amp = ctx.autocast
        algo.name = algo.method
        algo.examples_per_step = cfg.batch_size * ctx.info.world
        reference = algo.reference()  # constant-predictor numbers the held-out loss is read against
        algo.checkpoint_config = lambda: {"method": algo.method, "data": data.describe(), "reference": reference,
                                          "text_encoder": {**enc.describe(), "pooling": cfg.pooling}}
        algo.hlines = lambda: algo.reference_lines(reference)
        algo.summary = lambda: {"method": algo.method, "data": data.describe(), "reference": reference}
        return algo
    return make


def train_loop(cfg: CommonConfig, algo_cls, resume: bool | None = None, text_encoder=None,
               keep_model: bool = False) -> dict:
    """Train ``algo_cls`` (LCBC or LCRL) as ``cfg`` says (``resume`` overrides cfg.resume); returns the summary
    with the held-out metrics (and, with keep_model, the trained module under "model")."""
    cfg.check()
    if resume is not None:
        cfg.resume = resume
    return run_training(cfg, _family(algo_cls, text_encoder), keep_model=keep_model)


__all__ = ["BaselineError", "train_loop"]
