"""The LOReL tabletop scene, composed from the assets Meta-World installs.

Nothing is vendored: the XML below references the installed ``metaworld``
package's meshes, textures and include files by absolute path, and only adds
the parts the LOReL scene needs that no single Meta-World task has together
(a drawer, a faucet and two mugs that slide on the table, plus the camera).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

# Where the objects stand on the table (world frame, metres). The mugs' start
# region comes from FACTS.md; the drawer and faucet sit behind it, within the
# hand's reach (hand target y <= 0.8, z <= 0.15).
DRAWER_POS = (0.18, 0.8, 0.0)
FAUCET_POS = (0.0, 0.64, 0.0)

# The paper's camera: front-left, above, aimed near the mugs, fovy 45.
CAMERA_POS = np.array([-0.45, 0.95, 0.45])
CAMERA_TARGET = np.array([-0.1, 0.6, 0.0])
CAMERA_FOVY = 45.0

MUG_COLORS = {"white": ".85 .85 .85 1", "black": ".12 .12 .12 1"}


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


def _mug_body(name: str) -> str:
    # Two slide joints (x, y) per mug: the state records mug positions as
    # (x, y) pairs, and mugs on a table never need to tip over.
    return f"""
        <body name="{name}_mug" pos="0 0 0" childclass="cm_base">
            <joint name="{name}_mug_x" type="slide" axis="1 0 0" range="-0.5 0.5" damping="4" limited="false"/>
            <joint name="{name}_mug_y" type="slide" axis="0 1 0" range="0 1.2" damping="4" limited="false"/>
            <geom mesh="mug" pos="0 0 0.034" rgba="{MUG_COLORS[name]}" class="cm_viz"
                  contype="0" conaffinity="0" group="1"/>
            <geom mesh="handle" euler="1.571 0 0" pos="0.039 0 0.047" rgba="{MUG_COLORS[name]}"
                  contype="0" conaffinity="0" group="1"/>
            <geom class="cm_col" name="{name}_mug_col" pos="0 0 0.035" size="0.028 0.033" type="cylinder"
                  mass="0.1" friction="0.5 0.005 0.0001"/>
            <geom class="cm_col" pos="0.034 0 0.042" euler="1.57 0 0" size="0.02 0.005" type="cylinder"
                  mass="0.01"/>
        </body>"""


def scene_xml() -> str:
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
        <camera name="lorel_front" mode="fixed" pos="{' '.join(map(str, CAMERA_POS))}"
                xyaxes="{_look_at_xyaxes(CAMERA_POS, CAMERA_TARGET)}" fovy="{CAMERA_FOVY}"/>
        <camera name="lorel_top" mode="fixed" pos="0 0.65 1.1" xyaxes="1 0 0 0 1 0" fovy="45"/>
        <camera name="lorel_side" mode="fixed" pos="0.75 0.6 0.45" xyaxes="0 1 0 -0.45 0 0.9" fovy="50"/>
        <camera name="lorel_right" mode="fixed" pos="0.45 0.95 0.45"
                xyaxes="{_look_at_xyaxes(np.array([0.45, 0.95, 0.45]), np.array([0.1, 0.6, 0.0]))}" fovy="45"/>
        {_mug_body("white")}
        {_mug_body("black")}
        <body name="faucetBase" pos="{' '.join(map(str, FAUCET_POS))}">
            {inc("../objects/assets/faucet.xml")}
        </body>
        <body name="drawer" pos="{' '.join(map(str, DRAWER_POS))}">
            {inc("../objects/assets/drawer.xml")}
        </body>
    </worldbody>
    <actuator>
        <position ctrllimited="true" ctrlrange="-1 1" joint="r_close" kp="400" user="1"/>
        <position ctrllimited="true" ctrlrange="-1 1" joint="l_close" kp="400" user="1"/>
    </actuator>
    <equality>
        <weld body1="mocap" body2="hand" solref="0.02 1"/>
    </equality>
</mujoco>
"""


@functools.lru_cache(maxsize=1)
def _xml_path() -> str:
    # MuJoCo resolves include files against the main file's folder, so the
    # composed XML is written once per process to a private temp file.
    import tempfile

    fd, path = tempfile.mkstemp(prefix="lorel_scene_", suffix=".xml")
    with os.fdopen(fd, "w") as f:
        f.write(scene_xml())
    return path


def load_model(fast_render: bool = True, size: int = 64):
    import mujoco

    path = _xml_path()
    model = mujoco.MjModel.from_xml_path(path)
    # The weld ties the hand to the mocap target with no offset (otherwise
    # MuJoCo keeps the offset of the compile-time pose), as Meta-World does.
    for i in range(model.neq):
        if model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            model.eq_data[i, :11] = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 5]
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
