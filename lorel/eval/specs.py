"""Typed descriptions of the evaluated methods and trials (picklable: they travel to workers).

A method's fingerprint covers its settings and the content hash of every model file it uses, so a
trial run with a retrained model, other planner settings or another LPIPS network never passes for
an old one (runner.py refuses such rows of trials.jsonl).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from typing import Literal, Union

from ..plan.cem import PRESETS, CEMConfig


@dataclass(frozen=True)
class RandomSpec:
    """Uniform actions in [-1, 1]."""

    name: str = "random"
    kind: Literal["random"] = "random"


@dataclass(frozen=True)
class PlannerSpec:
    """CEM over a rollout model ('learned' dynamics or the true 'simulator') and a cost ('lorel' reward,
    'oracle' task progress, 'pixel' or 'lpips' distance to a goal image), run through the MPC loop of
    lorel/plan/planner.py: open-loop unless ``cem.replan_every`` is set."""

    name: str
    model: Literal["learned", "simulator"]
    cost: Literal["lorel", "oracle", "pixel", "lpips"]
    dynamics: str | None = None
    reward: str | None = None
    # further reward checkpoints: the cost is then the mean probability of all of them and ``reward``
    # (lorel.plan.costs.EnsembleRewardCost; not the paper's method)
    reward_ensemble: tuple[str, ...] = ()
    lpips_weights: str | None = None
    cem: CEMConfig = field(default_factory=lambda: PRESETS["sim"])
    device: str = "cpu"
    kind: Literal["planner"] = "planner"

    def __post_init__(self):
        from ..plan.factory import COST_KINDS, MODEL_KINDS

        if self.model not in MODEL_KINDS:
            raise ValueError(f"{self.name}: unknown rollout model {self.model!r}; choose from {list(MODEL_KINDS)}")
        if self.cost not in COST_KINDS:
            raise ValueError(f"{self.name}: unknown cost {self.cost!r}; choose from {list(COST_KINDS)}")
        if self.model == "learned" and not self.dynamics:
            raise ValueError(f"{self.name}: the learned-dynamics planner needs a dynamics checkpoint")
        if self.cost == "lorel" and not self.reward:
            raise ValueError(f"{self.name}: the LOReL cost needs a reward checkpoint")
        if self.reward_ensemble and self.cost != "lorel":
            raise ValueError(f"{self.name}: a reward ensemble is for the LOReL cost only")
        if self.cost == "oracle" and self.model != "simulator":
            raise ValueError(f"{self.name}: the oracle cost reads simulator states; use model='simulator'")
        self.cem.validate()

    @property
    def slow(self) -> bool:
        """The true simulator renders every candidate: the slowest methods by far."""
        return self.model == "simulator"


@dataclass(frozen=True)
class PolicySpec:
    """A learned language-conditioned policy (LCBC, LCRL) acting from (s0, s, l)."""

    name: str
    checkpoint: str
    device: str = "cpu"
    kind: Literal["policy"] = "policy"


MethodSpec = Union[RandomSpec, PlannerSpec, PolicySpec]

# Trials in this scene variant keep the keys they had before the variant became part of a trial's identity.
KEYLESS_SCENE = "limited"

# The options that change what a method does (device does not), and the model files it reads.
_FILES = {"dynamics", "reward", "lpips_weights", "checkpoint"}
_NOT_IDENTITY = {"device", "name"}


def _hand_walk(dynamics: str | None) -> bool:
    """Whether a dynamics checkpoint reads the hand's walk (DynamicsConfig.hand_walk); False if it cannot be read
    (loading it later says why)."""
    from ..core.checkpoint import CheckpointError, find_checkpoint, read_config

    if not dynamics:
        return False
    try:
        return bool(read_config(find_checkpoint(dynamics, "best"))["model"].get("hand_walk"))
    except (CheckpointError, KeyError, TypeError, OSError):
        return False


def _cem_identity(spec: PlannerSpec, cem: CEMConfig) -> dict:
    """The planner settings as the fingerprint sees them: the precision as it resolves on the spec's device
    ("auto" is bf16 on one machine and fp32 on another), so bf16 and fp32 trials never pass for each other.
    An fp32 run, or a method with no network (simulator with the oracle or pixel cost), leaves the settings as
    they were before the precision switch existed, so trials run then (all fp32) keep their fingerprints."""
    from ..core.precision import resolve_precision

    d = asdict(cem)
    if d["latent_samples"] == 1:  # one draw (the only choice before the field existed): fingerprints as before
        d.pop("latent_samples")
    hand_from = d.pop("hand_from")
    if spec.model == "learned" and _hand_walk(spec.dynamics):  # the only models it changes; others as before
        d["hand_from"] = hand_from
    precision = resolve_precision(d.pop("precision"), spec.device)
    networks = spec.model == "learned" or spec.cost in ("lorel", "lpips")
    if networks and precision != "fp32":
        d["precision"] = precision
    return d


def method_fingerprint(spec: MethodSpec) -> str:
    """sha256 (16 hex digits) over the method's settings and the content of its model files."""
    from ..plan.factory import checkpoint_hash

    ident = {}
    for f in fields(spec):
        if f.name in _NOT_IDENTITY:
            continue
        v = getattr(spec, f.name)
        if f.name == "reward_ensemble":
            if not v:  # no ensemble: the fingerprint of every spec made before the field existed
                continue
            v = [checkpoint_hash(p) for p in v]
        elif f.name in _FILES:
            v = checkpoint_hash(v) if v else None
        elif isinstance(v, CEMConfig):
            v = _cem_identity(spec, v)
        ident[f.name] = v
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class TrialSpec:
    experiment: str
    method: MethodSpec
    task: str
    seed: int
    trial: int
    instruction: str
    category: str = "original"
    fingerprint: str = ""  # method_fingerprint(method), computed once by whoever plans the trials
    scene: str = KEYLESS_SCENE  # the mug-slide variant the trial runs in (lorel.envs.MUG_SLIDES, docs/scene.md)

    @property
    def base_key(self) -> str:
        """Which trial this is, whatever models ran it. The scene is part of it, except the one every trial ran in
        before the variants existed, so those rows keep their keys."""
        parts = [self.experiment, self.method.name, self.task, self.category, self.instruction, self.seed, self.trial]
        if self.scene != KEYLESS_SCENE:
            parts.append(f"scene={self.scene}")
        return "|".join(str(x) for x in parts)

    @property
    def key(self) -> str:
        return f"{self.base_key}|{self.fingerprint}"
