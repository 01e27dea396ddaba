"""The scene against the original's numbers (docs/scene.md), its reset chains and goal images."""

import mujoco
import numpy as np
import pytest

from lorel.envs import TASKS, LorelTabletopEnv
from lorel.envs.scene import load_model
from lorel.envs.tabletop import (QPOS_BLACK_MUG, QPOS_DRAWER, QPOS_FAUCET, QPOS_WHITE_MUG, RESET_HAND_SUBSTEPS,
                                 RESET_OBJECT_SUBSTEPS, RESET_REST_SUBSTEPS, STATE_JOINTS, TASK_HAND_SUBSTEPS,
                                 TASK_SETTLE_SUBSTEPS)


@pytest.fixture(scope="module")
def model():
    return load_model()


def _jnt(model, name):
    return model.joint(name)


def test_solver_table_wall_and_goal_block(model):
    o = model.opt
    assert o.timestep == 0.0025 and o.solver == mujoco.mjtSolver.mjSOL_NEWTON and o.iterations == 50
    assert o.tolerance == 1e-10 and o.jacobian == mujoco.mjtJacobian.mjJAC_DENSE
    assert o.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    names = {model.body(i).name for i in range(model.nbody)}
    assert "RetainingWall" not in names
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    np.testing.assert_allclose(d.body("tablelink").xpos, [0, 0.6, 0])
    block = model.geom("goal_block")
    np.testing.assert_allclose(d.geom("goal_block").xpos, [-0.1, 0.6, -0.02])
    np.testing.assert_allclose(block.size, [0.02, 0.02, 0.02])
    assert block.contype[0] and block.conaffinity[0] and block.rgba[0] == 1 and block.rgba[1] == 0
    cam = model.camera("lorel_front")
    assert cam.fovy[0] == 45


def test_sawyer_numbers(model):
    np.testing.assert_allclose(model.body("base").pos, [0, -0.2, -0.3])
    np.testing.assert_allclose(model.body("hand").pos, [0, 0, 0.05])
    for pad in ("rightpad_geom", "leftpad_geom"):
        np.testing.assert_allclose(model.geom(pad).solimp[:3], [0.9, 0.9, 0.01])
    weld = model.eq_data[0]
    np.testing.assert_allclose(weld[3:10], [0, 0, 0, 1, 0, 0, 0])  # zero relative pose
    assert weld[10] == 1.0  # torque scale
    np.testing.assert_allclose(model.eq_solref[0], [0.02, 1])
    for a in range(model.nu):
        assert model.actuator_gainprm[a, 0] == 400 and list(model.actuator_ctrlrange[a]) == [-1, 1]


def test_faucet_numbers(model):
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    j = _jnt(model, "faucet_hinge")
    assert j.type[0] == mujoco.mjtJoint.mjJNT_HINGE and j.limited[0]
    np.testing.assert_allclose(j.range, [-1.57, 1.57])
    np.testing.assert_allclose(model.dof_damping[j.dofadr[0]], 2)
    np.testing.assert_allclose(model.dof_armature[j.dofadr[0]], 0.001)
    np.testing.assert_allclose(d.body("faucetBase").xpos, [-0.05, 0.8, 0])
    np.testing.assert_allclose(d.xanchor[j.id], [-0.05, 0.8, 0.124], atol=1e-9)
    np.testing.assert_allclose(d.xaxis[j.id], [0, 0, 1], atol=1e-9)
    # The handle's tip: the capsule's far end, 0.192 m from the axis toward -y at angle 0.
    tip = [g for g in range(model.ngeom) if model.geom_bodyid[g] == j.bodyid[0]
           and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE and model.geom_contype[g]][0]
    far = d.geom_xpos[tip] + d.geom_xmat[tip].reshape(3, 3)[:, 2] * model.geom_size[tip, 1]
    far_y = min(far[1], (d.geom_xpos[tip] - d.geom_xmat[tip].reshape(3, 3)[:, 2] * model.geom_size[tip, 1])[1])
    assert abs(d.geom_xpos[tip][0] + 0.05) < 1e-6
    assert far_y - model.geom_size[tip, 0] == pytest.approx(0.608, abs=1e-3)


def test_drawer_numbers(env):
    m = env.model
    j = _jnt(m, "drawer_slide")
    assert j.limited[0]
    np.testing.assert_allclose(j.range, [-0.16, 0])
    np.testing.assert_allclose(m.dof_damping[j.dofadr[0]], 20)
    np.testing.assert_allclose(m.dof_armature[j.dofadr[0]], 0.001)
    np.testing.assert_allclose(m.body("drawer").quat, [0.7071068, 0, 0, -0.7071068], atol=1e-6)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.body("drawer").xpos, [0.3, 0.6, 0])
    # The handle bar: the capsule across the drawer's front, near (0.14, 0.6, 0.09) when closed.
    bar = [g for g in range(m.ngeom) if m.geom_bodyid[g] == j.bodyid[0]
           and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE and abs(m.geom_pos[g, 1] + 0.15) < 1e-9][0]
    handle = d.geom_xpos[bar].copy()
    np.testing.assert_allclose(handle, [0.14, 0.6, 0.09], atol=1e-6)
    # Opening (negative slide) moves the drawer toward -x.
    d.qpos[j.qposadr[0]] = -0.1
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.geom_xpos[bar] - handle, [-0.1, 0, 0], atol=1e-9)


@pytest.mark.parametrize("slides", ["limited", "unlimited"])
def test_mug_numbers_and_slide_variants(slides):
    m = load_model(mug_slides=slides)
    d = mujoco.MjData(m)
    for color, grey in (("white", 0.85), ("black", 0.2)):
        body = m.body(f"{color}_mug")
        np.testing.assert_allclose(body.pos, 0)  # the mug stands at its (x, y) qpos
        assert body.mass[0] == pytest.approx(11.0)
        for axis, centre in (("x", 0.0), ("y", 0.5)):
            j = m.joint(f"{color}_mug_{axis}")
            assert m.dof_damping[j.dofadr[0]] == 200 and m.dof_armature[j.dofadr[0]] == 0
            if slides == "limited":
                assert j.limited[0]
                np.testing.assert_allclose(j.range, [centre - 0.1, centre + 0.1])
            else:
                assert not j.limited[0]
        col = m.geom(f"{color}_mug_col")
        np.testing.assert_allclose(col.size[:2], [0.028, 0.032])
        assert col.friction[0] == 1 and col.solref[0] == 0.01
        np.testing.assert_allclose(col.solimp[:3], [0.99, 0.99, 0.01])
        handle = m.geom(f"{color}_mug_handle_col")
        np.testing.assert_allclose(handle.quat, [1, 0, 0, 0])  # vertical axis
        visual = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body.id and m.geom_group[g] == 1]
        np.testing.assert_allclose(m.geom_rgba[visual[0], :3], grey)
    # The mug is where its qpos says, in world x and y.
    d.qpos[m.joint("black_mug_x").qposadr[0]] = 0.05
    d.qpos[m.joint("black_mug_y").qposadr[0]] = 0.45
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.body("black_mug").xpos[:2], [0.05, 0.45])


def test_unknown_mug_slides_is_a_clear_error():
    with pytest.raises(ValueError, match="mug_slides"):
        LorelTabletopEnv(render=False, mug_slides="loose")


def test_state_comes_from_named_joints(env):
    env.reset(seed=0)
    for i, (_, joint) in enumerate(STATE_JOINTS):
        assert env.qpos_state[i] == np.float32(env.data.joint(joint).qpos[0])
    env.data.joint("drawer_slide").qpos[0] = -0.123
    env.data.joint("white_mug_y").qpos[0] = 0.432
    assert env.drawer == -0.123 and env.qpos_state[QPOS_DRAWER] == np.float32(-0.123)
    assert env.white_mug[1] == 0.432


def test_reset_chains_run_the_original_substeps(env):
    dt = env.model.opt.timestep
    env.reset(seed=5)
    collection = RESET_HAND_SUBSTEPS + RESET_REST_SUBSTEPS + RESET_OBJECT_SUBSTEPS
    assert collection == 1100 and env.data.time == pytest.approx(collection * dt)
    rng = np.random.default_rng(2)
    layout = TASKS["turn_faucet_left"].start(rng)
    env.reset(options={"layout": layout})
    evaluation = collection + TASK_HAND_SUBSTEPS + TASK_SETTLE_SUBSTEPS + 2
    assert evaluation == 1652 and env.data.time == pytest.approx(evaluation * dt)
    # The hand reached the task start; the faucet kept close to its task value unless dragged.
    np.testing.assert_allclose(env.data.mocap_pos[0], [0, 0.45, 0.1])
    assert np.linalg.norm(env.hand - [0, 0.45, 0.1]) < 0.01
    assert abs(env.faucet - layout.task.faucet) < 0.5


def test_goal_image_is_relative_to_the_trial_start_and_keeps_the_state(env):
    rng = np.random.default_rng(4)
    for name in ("turn_faucet_left", "move_black_mug_right", "open_drawer"):
        task = TASKS[name]
        env.reset(options={"layout": task.start(rng)})
        env.step(np.array([0.3, -0.2, 0.0, 0.0, 0.5]))
        before, img_before = env.get_state(), env.render_images()
        goal = env.goal_state(task.goal)
        env.set_state(env._pre_s0)
        pre = env.qpos_state.astype(np.float64)
        env.set_state(before)
        g = np.asarray([env.data.qpos[a] for a in env._qadr])  # unchanged by goal_state
        sim = LorelTabletopEnv(render=False)
        sim.set_state(goal)
        gq = sim.qpos_state.astype(np.float64)
        sim.close()
        np.testing.assert_allclose(gq, task.goal(pre), atol=1e-6)
        img = env.render_goal(task)
        # (mj_forward rewrites the solver's warm start in its last bits; positions are exact.)
        np.testing.assert_allclose(env.get_state(), before, rtol=0, atol=1e-8)
        assert np.array_equal(env.render_images(), img_before)
        assert np.array_equal(g, env.data.qpos[env._qadr])
        assert (np.abs(img.astype(int) - img_before.astype(int)).sum(-1) > 30).sum() > 10
    with pytest.raises(RuntimeError, match="task"):
        env.reset(seed=1)
        env.render_goal(TASKS["open_drawer"])


def test_goal_values_per_task(env):
    rng = np.random.default_rng(9)
    for name, task in TASKS.items():
        env.reset(options={"layout": task.start(rng)})
        env.set_state(env._pre_s0)
        pre = env.qpos_state.astype(np.float64)
        env.set_state(env.goal_state(task.goal))
        got = env.qpos_state.astype(np.float64)
        expect = {"close_drawer": 0.0, "open_drawer": -0.15,
                  "turn_faucet_left": pre[QPOS_FAUCET] + np.pi / 5, "turn_faucet_right": pre[QPOS_FAUCET] - np.pi / 5,
                  "move_black_mug_right": pre[QPOS_BLACK_MUG][0] - 0.1,
                  "move_white_mug_down": pre[QPOS_WHITE_MUG][1] + 0.1}[name]
        assert got[task.value] == pytest.approx(expect, abs=1e-6)
