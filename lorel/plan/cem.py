"""Cross-entropy method over action sequences (docs/protocol.md, "Planner").

Candidates are the first tensor dimension: one call of ``score`` rates all M
sequences, elites come from ``topk``; the only Python loop is over the (three)
iterations.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Callable

import torch
from torch import Tensor

from ..core.precision import PRECISIONS


HAND_FROM = ("observation", "image")  # where a hand_walk dynamics model's walk starts (CEMConfig.hand_from)


@dataclass(frozen=True)
class CEMConfig:
    samples: int = 200  # M
    horizon: int = 20  # H
    iterations: int = 3
    elite_frac: float = 0.1
    action_dim: int = 5
    uniform_first: bool = True  # first iteration uniform in [low, high], as the paper
    low: float = -1.0
    high: float = 1.0
    min_std: float = 1e-3
    # MPC use of the plan: execute this many actions, then plan again (None: the whole sequence)
    replan_every: int | None = None
    episode_steps: int = 20
    fix_s0: bool = True  # R(s0, s, l) keeps the episode's first frame as s0 when replanning
    # arithmetic of the rollouts and the cost's networks (lorel.core.precision): "auto" is bf16 autocast
    # where the hardware has bf16 matrix units, fp32 elsewhere; scores are returned as fp32 either way
    precision: str = "auto"
    # a stochastic dynamics model (latent code z): prior draws of z per candidate, their scores averaged, so CEM
    # ranks the expected cost over the futures the model cannot tell apart (1: one draw)
    latent_samples: int = 1
    # a hand_walk dynamics model: start the hand's walk at the observation's measured hand position when it has
    # one ("observation"), or always at the model's estimate from the image ("image")
    hand_from: str = "observation"

    @property
    def elites(self) -> int:
        return max(2, min(self.samples, int(math.ceil(self.samples * self.elite_frac))))

    def validate(self) -> "CEMConfig":
        problems = []
        if self.samples < 2:
            problems.append(f"samples must be >= 2, got {self.samples}")
        if not 1 <= self.horizon <= 200:
            problems.append(f"horizon must be in 1..200, got {self.horizon}")
        if not 1 <= self.iterations <= 50:
            problems.append(f"iterations must be in 1..50, got {self.iterations}")
        if not 0.0 < self.elite_frac <= 1.0:
            problems.append(f"elite_frac must be in (0, 1], got {self.elite_frac}")
        if self.replan_every is not None and not 1 <= self.replan_every <= self.horizon:
            problems.append(f"replan_every must be in 1..horizon ({self.horizon}), got {self.replan_every}")
        if self.low >= self.high:
            problems.append("low must be below high")
        if not 1 <= self.latent_samples <= 64:
            problems.append(f"latent_samples must be in 1..64, got {self.latent_samples}")
        if self.hand_from not in HAND_FROM:
            problems.append(f"hand_from must be one of {', '.join(HAND_FROM)}, got {self.hand_from!r}")
        if self.precision not in PRECISIONS:
            problems.append(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def to_dict(self) -> dict:
        return asdict(self)

    def with_options(self, **kw) -> "CEMConfig":
        unknown = set(kw) - set(self.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown planner options: {sorted(unknown)}")
        return replace(self, **kw).validate()


PRESETS: dict[str, CEMConfig] = {
    # simulation: one 20-step plan executed open-loop
    "sim": CEMConfig(),
    # real robot: 5-action plans, 48 samples, replan every 5 steps for 30 steps, s0 fixed
    "robot": CEMConfig(samples=48, horizon=5, replan_every=5, episode_steps=30, fix_s0=True),
}


@dataclass
class CEMResult:
    actions: Tensor  # (H, A), the best sequence scored
    score: float  # its score
    mean: Tensor  # (H, A) final sampling distribution
    std: Tensor
    iteration_best: list[float]  # best score per iteration
    iteration_elite_mean: list[float]  # mean elite score per iteration
    evaluations: int


def cem(score: Callable[[Tensor], Tensor], cfg: CEMConfig, generator: torch.Generator | None = None,
        device: torch.device | str = "cpu") -> CEMResult:
    """Maximise score(actions (M, H, A)) -> (M,). Returns the best sequence seen in any iteration."""
    m, h, a, k = cfg.samples, cfg.horizon, cfg.action_dim, cfg.elites
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    mean = torch.zeros(h, a)
    std = torch.full((h, a), (cfg.high - cfg.low) / 2)
    best_a, best_s = None, -math.inf
    bests, elite_means = [], []
    for it in range(cfg.iterations):
        if it == 0 and cfg.uniform_first:
            cand = cfg.low + (cfg.high - cfg.low) * torch.rand(m, h, a, generator=g)
        else:
            cand = (mean + std * torch.randn(m, h, a, generator=g)).clamp(cfg.low, cfg.high)
        s = score(cand.to(device)).float().cpu()
        if s.shape != (m,):
            raise ValueError(f"cost returned shape {tuple(s.shape)}, expected ({m},)")
        top_s, top_i = s.topk(k)
        elites = cand[top_i]
        mean, std = elites.mean(0), elites.std(0).clamp_min(cfg.min_std)
        bests.append(float(top_s[0]))
        elite_means.append(float(top_s.mean()))
        if top_s[0] > best_s:
            best_s, best_a = float(top_s[0]), elites[0].clone()
    return CEMResult(best_a, best_s, mean, std, bests, elite_means, m * cfg.iterations)
