"""LorelTabletop-v0: Sawyer, drawer, faucet and two mugs (FACTS.md, "Simulated tabletop")."""

from __future__ import annotations

import atexit
import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from .scene import load_model  # noqa: E402

HAND_LOW = np.array([-0.3, 0.4, 0.0])
HAND_HIGH = np.array([0.3, 0.8, 0.15])
ACTION_SCALE = 1.0 / 5.0
FRAME_SKIP = 5
HORIZON = 20
SETTLE_STEPS = 50
HAND_QUAT = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2.0)

# qpos layout (15 values), fixed by the scene's joint order.
QPOS_WHITE_MUG = slice(9, 11)
QPOS_BLACK_MUG = slice(11, 13)
QPOS_FAUCET = 13
QPOS_DRAWER = 14
STATE_DIM = 15
STATE_NAMES = [f"arm_j{i}" for i in range(7)] + [
    "finger_r", "finger_l", "white_mug_x", "white_mug_y", "black_mug_x", "black_mug_y",
    "faucet_angle", "drawer_slide",
]

MUG_CENTER = np.array([-0.2, 0.65])


@dataclass(frozen=True)
class SceneLayout:
    """Positions of the movable parts, set before the scene settles."""

    hand: np.ndarray
    white_mug: np.ndarray
    black_mug: np.ndarray
    faucet: float
    drawer: float


def random_layout(rng: np.random.Generator) -> SceneLayout:
    """The data-collection reset distribution of FACTS.md."""
    if rng.random() < 0.5:
        hand = np.array([0.0, 0.5, 0.07])
    else:
        hand = np.array([-0.2, 0.65, 0.07]) + np.r_[rng.uniform(-0.05, 0.05, 2), 0.0]
    return SceneLayout(
        hand=hand,
        white_mug=MUG_CENTER + rng.uniform(-0.1, 0.1, 2),
        black_mug=MUG_CENTER + rng.uniform(-0.1, 0.1, 2),
        faucet=float(rng.uniform(-np.pi / 4, np.pi / 4)),
        drawer=float(rng.uniform(-0.09, 0.0)),
    )


class Renderer:
    """One offscreen MuJoCo renderer for a list of cameras."""

    def __init__(self, model, size: int = 64, cameras: tuple[str, ...] = ("lorel_front",)):
        for cam in cameras:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0:
                raise ValueError(f"unknown camera {cam!r}")
        self.cameras = tuple(cameras)
        self.size = size
        self._r = mujoco.Renderer(model, size, size)
        # Free the GL context before interpreter shutdown tears EGL down
        # (otherwise MuJoCo's destructor prints EGL errors at exit).
        atexit.register(self.close)

    def render(self, data) -> np.ndarray:
        """(V, H, W, 3) uint8, one upright image per camera."""
        out = np.empty((len(self.cameras), self.size, self.size, 3), np.uint8)
        for i, cam in enumerate(self.cameras):
            self._r.update_scene(data, camera=cam)
            out[i] = self._r.render()
        return out

    def close(self):
        if self._r is not None:
            self._r.close()
            self._r = None
        atexit.unregister(self.close)


class LorelTabletopEnv(gym.Env):
    """Observations: dict(image=(V, H, W, 3) uint8, state=(15,) float32)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / (0.0025 * FRAME_SKIP)))}

    def __init__(
        self,
        image_size: int = 64,
        cameras: tuple[str, ...] | list[str] = ("lorel_front",),
        fast_render: bool = True,
        render: bool = True,
        max_episode_steps: int = HORIZON,
    ):
        self.model = load_model(fast_render=fast_render, size=image_size)
        self.data = mujoco.MjData(self.model)
        self.image_size = image_size
        self.cameras = tuple(cameras)
        self.max_episode_steps = max_episode_steps
        self._renderer = Renderer(self.model, image_size, self.cameras) if render else None
        self.action_space = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
        self.observation_space = gym.spaces.Dict(
            image=gym.spaces.Box(0, 255, (len(self.cameras), image_size, image_size, 3), np.uint8),
            state=gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
        )
        self._hand_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self._steps = 0
        self.render_mode = "rgb_array"

    # -- state ---------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Full simulator state (physics, mocap target, controls, time)."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        out = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, out, spec)
        return np.concatenate([out, [self._steps]])

    def set_state(self, state: np.ndarray) -> None:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(self.model, self.data, np.asarray(state[:-1], np.float64), spec)
        self._steps = int(state[-1])
        mujoco.mj_forward(self.model, self.data)

    @property
    def qpos_state(self) -> np.ndarray:
        return self.data.qpos[:STATE_DIM].astype(np.float32)

    @property
    def drawer(self) -> float:
        return float(self.data.qpos[QPOS_DRAWER])

    @property
    def faucet(self) -> float:
        return float(self.data.qpos[QPOS_FAUCET])

    @property
    def white_mug(self) -> np.ndarray:
        return self.data.qpos[QPOS_WHITE_MUG].copy()

    @property
    def black_mug(self) -> np.ndarray:
        return self.data.qpos[QPOS_BLACK_MUG].copy()

    @property
    def hand(self) -> np.ndarray:
        return self.data.xpos[self._hand_id].copy()

    # -- episode -------------------------------------------------------------
    def apply_layout(self, layout: SceneLayout) -> None:
        """Place objects and hand, then let the scene settle with the hand held."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[QPOS_WHITE_MUG] = layout.white_mug
        self.data.qpos[QPOS_BLACK_MUG] = layout.black_mug
        self.data.qpos[QPOS_FAUCET] = layout.faucet
        self.data.qpos[QPOS_DRAWER] = layout.drawer
        mujoco.mj_forward(self.model, self.data)
        # Bring the arm to the hand position first with the objects pinned, so
        # a long arm swing through the scene does not shove them.
        pinned = self.data.qpos[9:15].copy()
        for _ in range(SETTLE_STEPS):
            self.data.mocap_pos[0] = layout.hand
            self.data.mocap_quat[0] = HAND_QUAT
            self.data.ctrl[:] = [-1.0, 1.0]
            mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
            self.data.qpos[9:15] = pinned
            self.data.qvel[9:15] = 0.0
        mujoco.mj_forward(self.model, self.data)
        for _ in range(10):  # free settle
            mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        self.data.mocap_pos[0] = layout.hand
        mujoco.mj_forward(self.model, self.data)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        layout = options.get("layout")
        if layout is None:
            layout = random_layout(self.np_random)
        self.apply_layout(layout)
        return self._obs(), self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(5), -1.0, 1.0)
        target = self.data.mocap_pos[0] + a[:3] * ACTION_SCALE
        self.data.mocap_pos[0] = np.clip(target, HAND_LOW, HAND_HIGH)
        self.data.mocap_quat[0] = HAND_QUAT
        self.data.ctrl[:] = [a[4], -a[4]]
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        # mj_step leaves positions of the last substep's start in xpos; bring
        # them up to date so the image and the state describe the same instant.
        mujoco.mj_forward(self.model, self.data)
        self._steps += 1
        truncated = self._steps >= self.max_episode_steps
        return self._obs(), 0.0, False, truncated, self._info()

    def render_images(self) -> np.ndarray:
        if self._renderer is None:
            raise RuntimeError("environment was created with render=False")
        return self._renderer.render(self.data)

    def render(self):
        return self.render_images()[0]

    def _obs(self):
        image = self.render_images() if self._renderer is not None else np.zeros(
            self.observation_space["image"].shape, np.uint8)
        return {"image": image, "state": self.qpos_state}

    def _info(self):
        return {"state": self.qpos_state, "hand": self.hand, "mocap": self.data.mocap_pos[0].copy(),
                "step": self._steps}

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
