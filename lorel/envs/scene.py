"""The LOReL tabletop scene, composed from the assets Meta-World installs.

Nothing is vendored: the XML below references the installed ``metaworld``
package's meshes, textures and include files by absolute path and adds the
parts no single Meta-World task has together (a drawer, a faucet and two mugs
that slide on the table, the goal block, the cameras). Where Meta-World 3's
files differ from the scene the paper used, the model spec is edited after
loading (``_to_original``); docs/scene.md lists every number and why.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

# World frame, metres (docs/scene.md, "Objects").
DRAWER_POS = (0.3, 0.6, 0.0)
DRAWER_QUAT = (0.7071068, 0.0, 0.0, -0.7071068)  # turned -90 deg about z: opens toward -x
FAUCET_POS = (-0.05, 0.8, 0.0)
GOAL_BLOCK_POS = (-0.1, 0.6, -0.02)  # flush with the table top; the camera's target
SAWYER_BASE_POS = (0.0, -0.2, -0.3)
HAND_OFFSET = 0.05  # hand body from the wrist (Meta-World 3 uses 0.12)
PAD_SOLIMP = (0.9, 0.9, 0.01, 0.5, 2.0)
DRAWER_DAMPING = 20.0

# Mugs: bodies at the world origin, so each mug stands at its (x, y) qpos.
MUG_DAMPING = 200.0
MUG_BODY_MASS = 10.0
MUG_HANDLE_MASS = 1.0
MUG_COLORS = {"white": ".85 .85 .85 1", "black": ".2 .2 .2 1"}
# The two readings of the released mug joints (docs/scene.md, "Mug slides").
MUG_SLIDES = ("limited", "unlimited")
DEFAULT_MUG_SLIDES = "limited"
MUG_LIMIT_CENTER = (0.0, 0.5)
MUG_LIMIT_HALF = 0.1

# The paper's camera: front-left, above, aimed near the mugs, fovy 45.
CAMERA_POS = np.array([-0.45, 0.95, 0.45])
CAMERA_TARGET = np.array([-0.1, 0.6, 0.0])
CAMERA_FOVY = 45.0


def metaworld_assets() -> Path:
    try:
        import metaworld
    except ImportError as exc:  # pragma: no cover - metaworld is a hard dependency
        raise RuntimeError("the 'metaworld' package is required for the LOReL scene assets") from exc
    root = Path(metaworld.__file__).resolve().parent / "assets"
    if not (root / "objects" / "assets" / "drawer.xml").is_file():
        raise RuntimeError(f"metaworld assets not found under {root}")
    return root


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> str:
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.6f}" for v in (*right, *up))


def _vec(v) -> str:
    return " ".join(str(float(x)) for x in v)


def _mug_body(name: str, mug_slides: str) -> str:
    # x and y slides only: the state records each mug as an (x, y) pair. The
    # joints carry their own attributes (the released file declared them
    # outside the mug's default class).
    if mug_slides == "limited":
        cx, cy = MUG_LIMIT_CENTER
        h = MUG_LIMIT_HALF
        lim_x = f'limited="true" range="{cx - h} {cx + h}"'
        lim_y = f'limited="true" range="{cy - h} {cy + h}"'
    else:
        lim_x = lim_y = 'limited="false"'
    col = 'class="cm_col" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.99 0.99 0.01"'
    return f"""
        <body name="{name}_mug" pos="0 0 0" childclass="cm_base">
            <joint name="{name}_mug_x" type="slide" axis="1 0 0" {lim_x} damping="{MUG_DAMPING}" armature="0"/>
            <joint name="{name}_mug_y" type="slide" axis="0 1 0" {lim_y} damping="{MUG_DAMPING}" armature="0"/>
            <geom mesh="mug" pos="0 0 0.034" rgba="{MUG_COLORS[name]}" class="cm_viz"
                  contype="0" conaffinity="0" group="1"/>
            <geom mesh="handle" euler="1.571 0 0" pos="0.039 0 0.047" rgba="{MUG_COLORS[name]}"
                  contype="0" conaffinity="0" group="1"/>
            <geom {col} name="{name}_mug_col" pos="0 0 0.035" size="0.028 0.032" type="cylinder"
                  mass="{MUG_BODY_MASS}"/>
            <geom {col} name="{name}_mug_handle_col" pos="0.034 0 0.042" size="0.02 0.005" type="cylinder"
                  mass="{MUG_HANDLE_MASS}"/>
        </body>"""


def scene_xml(mug_slides: str = DEFAULT_MUG_SLIDES) -> str:
    if mug_slides not in MUG_SLIDES:
        raise ValueError(f"unknown mug_slides {mug_slides!r}; choose from {MUG_SLIDES}")
    a = metaworld_assets()
    sx = a / "sawyer_xyz"
    inc = lambda rel: f'<include file="{(sx / rel).resolve()}"/>'  # noqa: E731
    return f"""<mujoco model="lorel_tabletop">
    <compiler meshdir="{sx}" texturedir="{sx}"/>
    {inc("../scene/basic_scene.xml")}
    {inc("../objects/assets/drawer_dependencies.xml")}
    {inc("../objects/assets/faucet_dependencies.xml")}
    {inc("../objects/assets/coffeemachine_dependencies.xml")}
    {inc("../objects/assets/xyz_base_dependencies.xml")}
    <worldbody>
        {inc("../objects/assets/xyz_base.xml")}
        <camera name="lorel_front" mode="fixed" pos="{_vec(CAMERA_POS)}"
                xyaxes="{_look_at_xyaxes(CAMERA_POS, CAMERA_TARGET)}" fovy="{CAMERA_FOVY}"/>
        <camera name="lorel_top" mode="fixed" pos="0 0.65 1.1" xyaxes="1 0 0 0 1 0" fovy="45"/>
        <camera name="lorel_side" mode="fixed" pos="0.75 0.6 0.45" xyaxes="0 1 0 -0.45 0 0.9" fovy="50"/>
        <camera name="lorel_right" mode="fixed" pos="0.45 0.95 0.45"
                xyaxes="{_look_at_xyaxes(np.array([0.45, 0.95, 0.45]), np.array([0.1, 0.6, 0.0]))}" fovy="45"/>
        {_mug_body("white", mug_slides)}
        {_mug_body("black", mug_slides)}
        <body name="faucetBase" pos="{_vec(FAUCET_POS)}">
            {inc("../objects/assets/faucet.xml")}
        </body>
        <body name="drawer" pos="{_vec(DRAWER_POS)}" quat="{_vec(DRAWER_QUAT)}">
            {inc("../objects/assets/drawer.xml")}
        </body>
        <body name="goal" pos="{_vec(GOAL_BLOCK_POS)}">
            <geom name="goal_block" type="box" size="0.02 0.02 0.02" rgba="1 0 0 1" contype="1" conaffinity="1"/>
        </body>
    </worldbody>
    <actuator>
        <position ctrllimited="true" ctrlrange="-1 1" joint="r_close" kp="400" user="1"/>
        <position ctrllimited="true" ctrlrange="-1 1" joint="l_close" kp="400" user="1"/>
    </actuator>
    <equality>
        <weld body1="mocap" body2="hand" solref="0.02 1" relpose="0 0 0 1 0 0 0" torquescale="1"/>
    </equality>
</mujoco>
"""


def _to_original(spec) -> None:
    """Edit the Meta-World 3 parts that differ from the paper's scene (docs/scene.md)."""
    # Meta-World 3 walls the table in; the paper's table has no wall.
    spec.detach_body(spec.body("RetainingWall"))
    spec.body("base").pos = SAWYER_BASE_POS
    spec.body("hand").pos = (0.0, 0.0, HAND_OFFSET)
    for pad in ("rightpad_geom", "leftpad_geom"):
        spec.geom(pad).solimp = PAD_SOLIMP
    drawer = spec.joint("goal_slidey")
    drawer.name = "drawer_slide"
    drawer.damping = DRAWER_DAMPING
    spec.joint("knob_Joint_1").name = "faucet_hinge"
    # The paper's faucet handle is white (Meta-World 3 paints it red).
    for g in spec.geoms:
        if g.material == "faucet_red":
            g.material = "faucet_white"


@functools.lru_cache(maxsize=None)
def _xml_path(mug_slides: str) -> str:
    # MuJoCo resolves include files against the main file's folder, so the
    # composed XML is written once per process to a private temp file.
    import tempfile

    fd, path = tempfile.mkstemp(prefix=f"lorel_scene_{mug_slides}_", suffix=".xml")
    with os.fdopen(fd, "w") as f:
        f.write(scene_xml(mug_slides))
    return path


def load_model(fast_render: bool = True, size: int = 64, mug_slides: str = DEFAULT_MUG_SLIDES):
    import mujoco

    if mug_slides not in MUG_SLIDES:
        raise ValueError(f"unknown mug_slides {mug_slides!r}; choose from {MUG_SLIDES}")
    spec = mujoco.MjSpec.from_file(_xml_path(mug_slides))
    _to_original(spec)
    model = spec.compile()
    if fast_render:
        # Shadows, multisampling and a large offscreen buffer dominate CPU
        # (llvmpipe) render time at 64x64; none of them shows at this size.
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = size
        model.vis.global_.offheight = size
    else:
        model.vis.global_.offwidth = max(size, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(size, model.vis.global_.offheight)
    return model
