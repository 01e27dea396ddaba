"""LorelTabletop-v0: Sawyer, drawer, faucet and two mugs (docs/scene.md)."""

from __future__ import annotations

import atexit
import os
import warnings
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from .scene import DEFAULT_MUG_SLIDES, load_model

HAND_LOW = np.array([-0.3, 0.4, 0.0])
HAND_HIGH = np.array([0.3, 0.8, 0.15])
ACTION_SCALE = 1.0 / 5.0
FRAME_SKIP = 5
HORIZON = 20
HAND_QUAT = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2.0)
GRIPPER_OPEN = np.array([-1.0, 1.0])

# Substep counts of the original reset chains (docs/scene.md, "Reset chains").
RESET_HAND_SUBSTEPS = 500  # hand to its start, fingers open
RESET_REST_SUBSTEPS = 500  # then zero control
RESET_OBJECT_SUBSTEPS = 100  # after the objects are placed
TASK_HAND_SUBSTEPS = 500  # evaluation: hand to the task start, fingers open
TASK_SETTLE_SUBSTEPS = 50

# The 15-value state (the paper's qpos layout) and the model joint behind each value.
STATE_JOINTS = (
    ("arm_j0", "right_j0"), ("arm_j1", "right_j1"), ("arm_j2", "right_j2"), ("arm_j3", "right_j3"),
    ("arm_j4", "right_j4"), ("arm_j5", "right_j5"), ("arm_j6", "right_j6"),
    ("finger_r", "r_close"), ("finger_l", "l_close"),
    ("white_mug_x", "white_mug_x"), ("white_mug_y", "white_mug_y"),
    ("black_mug_x", "black_mug_x"), ("black_mug_y", "black_mug_y"),
    ("faucet_angle", "faucet_hinge"), ("drawer_slide", "drawer_slide"),
)
STATE_NAMES = [n for n, _ in STATE_JOINTS]
STATE_DIM = len(STATE_NAMES)
# Indices into the 15-value state (not simulator addresses: those come from joint names).
QPOS_WHITE_MUG = slice(STATE_NAMES.index("white_mug_x"), STATE_NAMES.index("white_mug_y") + 1)
QPOS_BLACK_MUG = slice(STATE_NAMES.index("black_mug_x"), STATE_NAMES.index("black_mug_y") + 1)
QPOS_FAUCET = STATE_NAMES.index("faucet_angle")
QPOS_DRAWER = STATE_NAMES.index("drawer_slide")
OBJECT_STATE = slice(QPOS_WHITE_MUG.start, STATE_DIM)  # mugs, faucet, drawer

MUG_CENTER = np.array([-0.2, 0.65])


@dataclass(frozen=True)
class TaskStart:
    """What the evaluation sets after the collection reset: the task's values and hand start.

    A field left None keeps the value the reset gave it."""

    hand: np.ndarray
    white_mug: np.ndarray | None = None
    black_mug: np.ndarray | None = None
    faucet: float | None = None
    drawer: float | None = None


@dataclass(frozen=True)
class SceneLayout:
    """The collection reset's values; with ``task``, the evaluation's start chain follows."""

    hand: np.ndarray
    white_mug: np.ndarray
    black_mug: np.ndarray
    faucet: float
    drawer: float
    task: TaskStart | None = None


def random_layout(rng: np.random.Generator) -> SceneLayout:
    """The data-collection reset distribution (docs/scene.md, "Reset chains")."""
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


def hand_positions(states, mug_slides: str = DEFAULT_MUG_SLIDES) -> np.ndarray:
    """The hand's world position, (N, 3), for 15-value states (N, 15) (the paper's qpos layout): forward
    kinematics of the arm's joints, so episodes that logged only the state still say where the hand was.
    The hand trails the action's target (lorel.envs.tabletop step): about 2 cm an axis at rest at a reset."""
    states = np.asarray(states, np.float64)
    if states.ndim != 2 or states.shape[1] != STATE_DIM:
        raise ValueError(f"states must be (N, {STATE_DIM}), got {states.shape}")
    model = load_model(mug_slides=mug_slides)
    data = mujoco.MjData(model)
    qadr = np.array([model.jnt_qposadr[model.joint(j).id] for _, j in STATE_JOINTS])
    hand_id = model.body("hand").id
    out = np.empty((len(states), 3))
    for i, s in enumerate(states):
        data.qpos[qadr] = s
        mujoco.mj_kinematics(model, data)
        out[i] = data.xpos[hand_id]
    return out


class RendererError(RuntimeError):
    """MuJoCo could not open an OpenGL context for offscreen rendering."""


def _open_renderer(model, size: int):
    # A half-built mujoco.Renderer prints an AttributeError from __del__ when
    # its constructor fails; pre-setting the two contexts keeps that quiet, so
    # the one error below is all a user sees.
    r = mujoco.Renderer.__new__(mujoco.Renderer)
    r._gl_context = r._mjr_context = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            mujoco.Renderer.__init__(r, model, size, size)
        except Exception as exc:  # mujoco.FatalError, GLFW/EGL errors: all mean no GL context
            backend = os.environ.get("MUJOCO_GL")
            detail = "; ".join(dict.fromkeys([str(w.message) for w in caught] + [f"{type(exc).__name__}: {exc}"]))
            raise RendererError(
                f"MuJoCo could not start its offscreen renderer with MUJOCO_GL={backend!r} ({detail}). "
                "Set MUJOCO_GL=egl (or MUJOCO_GL=osmesa where EGL is missing) in the environment, "
                "e.g. `MUJOCO_GL=egl lorel collect ...`") from None
    return r


class Renderer:
    """One offscreen MuJoCo renderer for a list of cameras."""

    def __init__(self, model, size: int = 64, cameras: tuple[str, ...] = ("lorel_front",)):
        for cam in cameras:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0:
                raise ValueError(f"unknown camera {cam!r}")
        self.cameras = tuple(cameras)
        self.size = size
        self._r = None
        self._r = _open_renderer(model, size)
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
    """Observations: dict(image=(V, H, W, 3) uint8, state=(15,) float32).

    ``mug_slides`` picks the scene variant ("limited" or "unlimited", docs/scene.md)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / (0.0025 * FRAME_SKIP)))}

    def __init__(
        self,
        image_size: int = 64,
        cameras: tuple[str, ...] | list[str] = ("lorel_front",),
        fast_render: bool = True,
        render: bool = True,
        max_episode_steps: int = HORIZON,
        mug_slides: str = DEFAULT_MUG_SLIDES,
    ):
        self.model = load_model(fast_render=fast_render, size=image_size, mug_slides=mug_slides)
        self.data = mujoco.MjData(self.model)
        self.mug_slides = mug_slides
        self.image_size = image_size
        self.cameras = tuple(cameras)
        self.max_episode_steps = max_episode_steps
        self.action_space = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
        self.observation_space = gym.spaces.Dict(
            image=gym.spaces.Box(0, 255, (len(self.cameras), image_size, image_size, 3), np.uint8),
            state=gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
        )
        # Simulator addresses of the 15 state values, looked up by joint name.
        joints = [self.model.joint(j) for _, j in STATE_JOINTS]
        self._qadr = np.array([self.model.jnt_qposadr[j.id] for j in joints])
        self._vadr = np.array([self.model.jnt_dofadr[j.id] for j in joints])
        self._hand_id = self.model.body("hand").id
        self._renderer = Renderer(self.model, image_size, self.cameras) if render else None
        self._steps = 0
        self._pre_s0: np.ndarray | None = None  # evaluation: the state the goal image is made from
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
        return self.data.qpos[self._qadr].astype(np.float32)

    def _set_values(self, index, values) -> None:
        """Write entries of the 15-value state into qpos (velocities untouched)."""
        self.data.qpos[self._qadr[index]] = values

    @property
    def drawer(self) -> float:
        return float(self.data.qpos[self._qadr[QPOS_DRAWER]])

    @property
    def faucet(self) -> float:
        return float(self.data.qpos[self._qadr[QPOS_FAUCET]])

    @property
    def white_mug(self) -> np.ndarray:
        return self.data.qpos[self._qadr[QPOS_WHITE_MUG]].copy()

    @property
    def black_mug(self) -> np.ndarray:
        return self.data.qpos[self._qadr[QPOS_BLACK_MUG]].copy()

    @property
    def hand(self) -> np.ndarray:
        return self.data.xpos[self._hand_id].copy()

    # -- episode -------------------------------------------------------------
    def _run(self, substeps: int, hand=None, ctrl=None) -> None:
        if hand is not None:
            self.data.mocap_pos[0] = hand
            self.data.mocap_quat[0] = HAND_QUAT
        if ctrl is not None:
            self.data.ctrl[:] = ctrl
        mujoco.mj_step(self.model, self.data, nstep=substeps)

    def apply_layout(self, layout: SceneLayout) -> None:
        """The original reset chain, then (with ``layout.task``) the evaluation's start chain.

        Collection reset: hand to its start for 500 substeps with the fingers
        open, 500 with zero control, then the objects placed (velocities kept)
        and 100 substeps. Evaluation: the task's values set, the hand moved to
        the task start for 500 substeps with the fingers open (it may drag
        objects, as in the original), 50 substeps, velocities zeroed, 1
        substep; the goal image is made from that state; 1 substep gives s0.
        """
        mujoco.mj_resetData(self.model, self.data)
        self._pre_s0 = None
        self._run(RESET_HAND_SUBSTEPS, hand=layout.hand, ctrl=GRIPPER_OPEN)
        self._run(RESET_REST_SUBSTEPS, ctrl=(0.0, 0.0))
        self._set_values(QPOS_WHITE_MUG, layout.white_mug)
        self._set_values(QPOS_BLACK_MUG, layout.black_mug)
        self._set_values(QPOS_FAUCET, layout.faucet)
        self._set_values(QPOS_DRAWER, layout.drawer)
        self._run(RESET_OBJECT_SUBSTEPS)
        t = layout.task
        if t is not None:
            for index, value in ((QPOS_WHITE_MUG, t.white_mug), (QPOS_BLACK_MUG, t.black_mug),
                                 (QPOS_FAUCET, t.faucet), (QPOS_DRAWER, t.drawer)):
                if value is not None:
                    self._set_values(index, value)
            self._run(TASK_HAND_SUBSTEPS, hand=t.hand, ctrl=GRIPPER_OPEN)
            self._run(TASK_SETTLE_SUBSTEPS)
            self.data.qvel[:] = 0.0
            self._run(1)
            self._steps = 0
            self._pre_s0 = self.get_state()
            self._run(1)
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

    def goal_state(self, goal) -> np.ndarray:
        """The simulator state of the goal image: ``goal`` (15-value state -> goal state)
        applied to the state the evaluation chain made the goal from."""
        if self._pre_s0 is None:
            raise RuntimeError("no task start: reset with a task's layout (Task.start) before asking for its goal")
        saved = self.get_state()
        try:
            self.set_state(self._pre_s0)
            g = np.asarray(goal(self.data.qpos[self._qadr].copy()), np.float64)
            self._set_values(OBJECT_STATE, g[OBJECT_STATE])
            out = self.get_state()
        finally:
            self.set_state(saved)
        return out

    def render_goal(self, task) -> np.ndarray:
        """(V, H, W, 3) goal image of ``task`` for this trial (the current state is kept)."""
        saved = self.get_state()
        try:
            self.set_state(self.goal_state(task.goal))
            return self.render_images()
        finally:
            self.set_state(saved)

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
