"""What the planner rolls candidates through: the learned video model or the true simulator.

A model is bound to the current observation once per plan, giving a function
actions (M, H, A) -> Rollout; costs say whether they need final frames, final
simulator states, or both, so the simulator renders only when a cost looks at
images.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
import torch
from torch import Tensor

from ..core.images import to_float_images
from .cem import HAND_FROM


@dataclass
class Observation:
    """The current view: images (V, H, W, 3) uint8; for the simulator model and the oracle cost also
    the full simulator state (LorelTabletopEnv.get_state()) and the qpos vector; ``hand``, the hand's measured
    world position (3,) in metres, where known (the simulator's, or a robot's end effector): a hand_walk dynamics
    model starts its walk there rather than at its estimate from the image."""

    images: np.ndarray
    sim_state: np.ndarray | None = None
    qpos: np.ndarray | None = None
    hand: np.ndarray | None = None


@dataclass
class Rollout:
    frames: Tensor | None = None  # (M, V, 3, H, W) float in [0, 1]: the predicted last frame
    states: Tensor | None = None  # (M, S) float: the last qpos (simulator model only)


RolloutFn = Callable[[Tensor], Rollout]


class RolloutModel(Protocol):
    name: str
    version: str
    views: int
    image_size: int

    def bind(self, obs: Observation, need_frames: bool = True, need_states: bool = False) -> RolloutFn: ...


def images_to_tensor(images: np.ndarray | Tensor, device="cpu") -> Tensor:
    """(V, H, W, 3) or (B, V, H, W, 3) uint8 -> float (B, V, 3, H, W) in [0, 1]."""
    t = torch.as_tensor(np.ascontiguousarray(images)) if isinstance(images, np.ndarray) else images
    if t.dim() == 4:
        t = t.unsqueeze(0)
    if t.dim() != 5 or t.shape[-1] != 3 or t.dtype != torch.uint8:
        raise ValueError(f"images must be uint8 (V, H, W, 3), got {tuple(t.shape)} {t.dtype}")
    return to_float_images(t, device)


class LearnedDynamics:
    """The trained video predictor: context encoded once, candidates rolled in latent space,
    only the final frame decoded, in chunks so memory stays flat for large M."""

    name = "learned"

    def __init__(self, loaded, device="cpu", chunk: int = 256, content_hash: str = "", compile: bool = False):
        self.loaded = loaded
        self.model = loaded.model.to(device).eval()
        self.device = torch.device(device)
        self.content_hash = content_hash
        # the step and snapshot say where the model came from; the hash tells two retrainings apart
        self.version = loaded.version + (f"/sha:{content_hash[:12]}" if content_hash else "")
        self.views = self.model.cfg.views
        self.image_size = self.model.cfg.image_size
        self.action_dim = self.model.cfg.action_dim
        self.chunk = chunk
        # torch.compile (inductor, weights frozen as constants) fuses the decoder's elementwise work into its
        # convolutions; it costs tens of seconds per candidate count and precision before the first plan
        # (benchmarks/plan_latency.py prints both), so it is asked for, not the default
        self.compiled = compile
        self._predict = torch.compile(self.model.predict_final, options={"freezing": True}) if compile \
            else self.model.predict_final
        self.latent_dim = getattr(self.model, "latent_dim", 0)
        self.hand_walk = bool(getattr(self.model.cfg, "hand_walk", False))

    @staticmethod
    def latent_for(actions: Tensor, dim: int, draws: int = 1) -> Tensor:
        """A stochastic model's z for each candidate: ``draws`` draws from N(0, I) seeded by a hash of the
        candidate's actions and the draw's index, (M * draws, dim), a candidate's draws adjacent (draw 0 is
        the one-draw z). Why a hash: the same candidate gets the same future however the planner splits the
        batch across threads, and in the winner's final rollout; yet z is no smooth function of the actions
        that CEM could steer toward a lucky draw (a new candidate is a new draw)."""
        rows = actions.detach().to("cpu", torch.float32).contiguous().numpy()
        z = np.empty((rows.shape[0] * draws, dim), np.float32)
        for i, row in enumerate(rows):
            key = row.tobytes()
            for j in range(draws):
                digest = hashlib.blake2b(key + (j.to_bytes(4, "little") if j else b""), digest_size=8).digest()
                z[i * draws + j] = np.random.default_rng(int.from_bytes(digest, "little")).standard_normal(dim)
        return torch.from_numpy(z)

    @property
    def thread_safe(self) -> bool:
        """Rollouts may run from several threads at once (Planner splits candidates): the eager model
        only reads its weights and the bound context; a compiled one is left to one thread."""
        return not self.compiled

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device="cpu", compile: bool = False) -> "LearnedDynamics":
        from ..dynamics import load_dynamics
        from .factory import checkpoint_hash

        loaded = load_dynamics(path, device)
        return cls(loaded, device, content_hash=checkpoint_hash(getattr(loaded, "path", path)), compile=compile)

    def bind(self, obs: Observation, need_frames: bool = True, need_states: bool = False,
             latent_samples: int = 1, hand_from: str = "observation") -> RolloutFn:
        """``latent_samples`` > 1 (a stochastic model only): that many frames per candidate, one per draw of z,
        a candidate's adjacent (M * latent_samples frames). A hand_walk model starts its walk at ``obs.hand``
        when it is given and ``hand_from`` is "observation", else ("image", or no hand) at its estimate from
        the image (CEMConfig.hand_from)."""
        if need_states:
            raise ValueError("the learned dynamics model predicts images only; this cost needs simulator states "
                             "(use the simulator model)")
        if latent_samples > 1 and not self.latent_dim:
            raise ValueError("latent_samples > 1 needs a stochastic dynamics model")
        x = images_to_tensor(obs.images, self.device)
        if x.shape[1:] != (self.views, 3, self.image_size, self.image_size):
            raise ValueError(f"dynamics model expects {self.views} view(s) of {self.image_size}x{self.image_size}, "
                             f"got {x.shape[1]} of {x.shape[3]}x{x.shape[4]}")
        if hand_from not in HAND_FROM:
            raise ValueError(f"hand_from must be one of {', '.join(HAND_FROM)}, got {hand_from!r}")
        hand = None
        if self.hand_walk and hand_from == "observation" and obs.hand is not None:
            hand = torch.as_tensor(np.asarray(obs.hand, np.float32)).reshape(1, -1)
        with torch.no_grad():
            ctx = self.model.encode(x, hand)

        def rollout(actions: Tensor) -> Rollout:
            actions = actions.to(self.device)
            # one candidate (the winner's frame) runs eagerly: compiling that shape too costs more than it saves
            predict = self._predict if actions.shape[0] > 1 else self.model.predict_final
            z = None
            if self.latent_dim:  # a stochastic model: each candidate's draws of z, a candidate's rows adjacent
                z = self.latent_for(actions, self.latent_dim, latent_samples).to(self.device)
                actions = actions.repeat_interleave(latent_samples, 0) if latent_samples > 1 else actions
            with torch.no_grad():
                frames = torch.cat([predict(ctx, actions[i:i + self.chunk], None if z is None else z[i:i + self.chunk])
                                    for i in range(0, actions.shape[0], self.chunk)])
            return Rollout(frames=frames)

        return rollout


class SimulatorModel:
    """The true simulator as the model (diagnostics): each candidate is rolled from the saved state
    with rendering off, and only its final frame is rendered."""

    name = "simulator"
    thread_safe = False  # one MuJoCo state, stepped candidate by candidate

    def __init__(self, image_size: int = 64, cameras=("lorel_front",), mug_slides: str | None = None):
        from ..envs import DEFAULT_MUG_SLIDES, LorelTabletopEnv
        from ..envs.tabletop import Renderer

        self.env = LorelTabletopEnv(image_size=image_size, cameras=tuple(cameras), render=False,
                                    max_episode_steps=10**9, mug_slides=mug_slides or DEFAULT_MUG_SLIDES)
        self.renderer = Renderer(self.env.model, image_size, tuple(cameras))
        self.views = len(cameras)
        self.image_size = image_size
        self.action_dim = 5
        self.version = "mujoco-" + __import__("mujoco").__version__

    def bind(self, obs: Observation, need_frames: bool = True, need_states: bool = False) -> RolloutFn:
        if obs.sim_state is None:
            raise ValueError("the simulator model needs the simulator state (Observation.sim_state)")
        state = np.asarray(obs.sim_state, np.float64)

        def rollout(actions: Tensor) -> Rollout:
            acts = actions.detach().cpu().numpy()
            m = acts.shape[0]
            frames = np.empty((m, self.views, self.image_size, self.image_size, 3), np.uint8) if need_frames else None
            states = np.empty((m, 15), np.float32) if need_states else None
            for i in range(m):
                self.env.set_state(state)
                for a in acts[i]:
                    self.env.step(a)
                if need_frames:
                    frames[i] = self.renderer.render(self.env.data)
                if need_states:
                    states[i] = self.env.qpos_state
            return Rollout(frames=images_to_tensor(frames) if need_frames else None,
                           states=torch.from_numpy(states) if need_states else None)

        return rollout

    def close(self):
        self.renderer.close()
        self.env.close()
