import numpy as np
import pytest

from lorel.envs import ENV_ID, TASKS, LorelTabletopEnv, SceneLayout
from lorel.envs.tabletop import HAND_HIGH, HAND_LOW, QPOS_BLACK_MUG, QPOS_DRAWER, QPOS_FAUCET, QPOS_WHITE_MUG


def _rollout(env, seed):
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    ims, sts = [obs["image"]], [obs["state"]]
    for _ in range(20):
        obs, *_ = env.step(rng.uniform(-1, 1, 5))
        ims.append(obs["image"])
        sts.append(obs["state"])
    return np.stack(ims), np.stack(sts)


def test_same_seed_same_episode_bit_for_bit(env):
    a_im, a_st = _rollout(env, 7)
    b_im, b_st = _rollout(env, 7)
    assert np.array_equal(a_im, b_im) and np.array_equal(a_st, b_st)
    c_im, c_st = _rollout(env, 8)
    assert not np.array_equal(a_st, c_st)


def test_gym_registration_and_spaces():
    import gymnasium as gym

    e = gym.make(ENV_ID)
    obs, info = e.reset(seed=0)
    assert obs["image"].shape == (1, 64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (15,)
    assert e.action_space.shape == (5,)
    for _ in range(20):
        obs, r, term, trunc, info = e.step(e.action_space.sample())
    assert trunc  # horizon 20
    e.close()


def test_reset_distribution_matches_facts(env):
    # The draw itself (docs/scene.md, "Reset chains").
    from lorel.envs import random_layout

    draws = [random_layout(np.random.default_rng(s)) for s in range(400)]
    hands = np.array([d.hand for d in draws])
    mugs = np.array([np.r_[d.white_mug, d.black_mug] for d in draws]).reshape(-1, 2)
    assert np.all(np.abs(mugs - [-0.2, 0.65]) <= 0.1) and (np.abs(mugs - [-0.2, 0.65]) > 0.09).any(axis=0).all()
    assert all(abs(d.faucet) <= np.pi / 4 for d in draws) and all(-0.09 <= d.drawer <= 0 for d in draws)
    at_default = np.all(np.isclose(hands, [0, 0.5, 0.07]), axis=1)
    assert 0.4 < at_default.mean() < 0.6
    assert np.all(np.abs(hands[~at_default, :2] - [-0.2, 0.65]) <= 0.05 + 1e-9)
    # After the chain: the drawer stays where it was put; the default (limited) mug slides
    # hold the mugs within +-0.1 of (0, 0.5), up to the soft limits' give.
    for s in range(12):
        env.reset(seed=s)
        st = env.qpos_state
        assert -0.0905 <= st[QPOS_DRAWER] <= 0.0005
        for mug in (st[QPOS_WHITE_MUG], st[QPOS_BLACK_MUG]):
            assert np.all(np.abs(mug - [0.0, 0.5]) <= 0.1 + 0.01)
        np.testing.assert_allclose(env.data.mocap_pos[0][2], 0.07)


def test_action_clipping_and_hand_bounds(env):
    env.reset(seed=3)
    for _ in range(10):
        env.step(np.array([5.0, 5.0, 5.0, 0.0, 3.0]))  # beyond [-1, 1]
    np.testing.assert_allclose(env.data.mocap_pos[0], HAND_HIGH)
    env.reset(seed=3)
    before = env.data.mocap_pos[0].copy()
    env.step(np.array([0.3, 0.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(env.data.mocap_pos[0] - before, [0.3 / 5, 0, 0], atol=1e-12)
    for _ in range(10):
        env.step(-np.ones(5) * 10)
    np.testing.assert_allclose(env.data.mocap_pos[0], HAND_LOW)
    assert np.array_equal(env.data.ctrl, [-1.0, 1.0])  # gripper command clipped to -1


def test_get_set_state_restores_exactly(env):
    env.reset(seed=11)
    env.step(np.array([0.5, 0.2, -0.3, 0, 1]))
    saved = env.get_state()
    img_saved = env.render_images()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (5, 5))
    first = [env.step(a)[0]["state"] for a in actions]
    env.set_state(saved)
    assert np.array_equal(env.render_images(), img_saved)
    second = [env.step(a)[0]["state"] for a in actions]
    assert np.array_equal(np.stack(first), np.stack(second))


def test_rendered_frame_not_blank_and_changes_when_object_moves(env):
    # Positions inside the default (limited) mug slides, +-0.1 about (0, 0.5).
    layout = SceneLayout(hand=np.array([0.0, 0.5, 0.07]), white_mug=np.array([-0.07, 0.45]),
                         black_mug=np.array([0.07, 0.55]), faucet=0.0, drawer=-0.05)
    env.reset(options={"layout": layout})
    img = env.render_images()[0].astype(int)
    assert img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 100
    env.reset(options={"layout": SceneLayout(**{**layout.__dict__, "white_mug": np.array([-0.07, 0.58])})})
    moved = env.render_images()[0].astype(int)
    changed = np.abs(moved - img).sum(-1) > 30
    assert changed.sum() > 20  # the mug moved in the picture
    env.reset(options={"layout": SceneLayout(**{**layout.__dict__, "drawer": -0.15})})
    assert (np.abs(env.render_images()[0].astype(int) - img).sum(-1) > 30).sum() > 20


def test_multi_camera_rendering():
    e = LorelTabletopEnv(cameras=("lorel_front", "lorel_top", "lorel_side"))
    obs, _ = e.reset(seed=0)
    assert obs["image"].shape == (3, 64, 64, 3)
    assert not np.array_equal(obs["image"][0], obs["image"][1])
    e.close()
    with pytest.raises(ValueError, match="unknown camera"):
        LorelTabletopEnv(cameras=("nope",))


def _state(**kw):
    s = np.zeros(15, np.float32)
    s[QPOS_WHITE_MUG] = kw.get("white", (-0.2, 0.65))
    s[QPOS_BLACK_MUG] = kw.get("black", (-0.2, 0.65))
    s[QPOS_FAUCET] = kw.get("faucet", 0.0)
    s[QPOS_DRAWER] = kw.get("drawer", -0.05)
    return s


@pytest.mark.parametrize(
    "task,after,done",
    [
        ("close_drawer", dict(drawer=-0.025), True), ("close_drawer", dict(drawer=-0.035), False),
        ("close_drawer", dict(drawer=-0.1), False),
        ("open_drawer", dict(drawer=-0.075), True), ("open_drawer", dict(drawer=-0.065), False),
        ("open_drawer", dict(drawer=0.0), False),
        ("turn_faucet_left", dict(faucet=0.33), True), ("turn_faucet_left", dict(faucet=0.3), False),
        ("turn_faucet_left", dict(faucet=-0.5), False),
        ("turn_faucet_right", dict(faucet=-0.33), True), ("turn_faucet_right", dict(faucet=0.5), False),
        ("move_black_mug_right", dict(black=(-0.225, 0.65)), True),
        ("move_black_mug_right", dict(black=(-0.215, 0.65)), False),
        ("move_black_mug_right", dict(black=(-0.1, 0.65)), False),
        ("move_black_mug_right", dict(white=(-0.3, 0.65)), False),  # the other mug does not count
        ("move_white_mug_down", dict(white=(-0.2, 0.675)), True),
        ("move_white_mug_down", dict(white=(-0.2, 0.665)), False),
        ("move_white_mug_down", dict(white=(-0.2, 0.6)), False),
    ],
)
def test_success_checks(task, after, done):
    assert TASKS[task].success(_state(), _state(**after)) is done


def test_task_start_states():
    rng = np.random.default_rng(0)
    for _ in range(30):
        l = TASKS["open_drawer"].start(rng)
        assert -0.05 <= l.task.drawer <= 0 and np.allclose(l.task.hand, [0, 0.45, 0.1])
        assert l.task.faucet is None and abs(l.faucet) <= np.pi / 4  # the rest from the collection draw
        l = TASKS["close_drawer"].start(rng)
        assert -0.15 <= l.task.drawer <= -0.05
        l = TASKS["turn_faucet_left"].start(rng)
        assert abs(l.task.faucet) <= np.pi / 5
        l = TASKS["move_black_mug_right"].start(rng)
        assert np.all(np.abs(l.task.black_mug - [-0.2, 0.65]) <= 0.05) and np.allclose(l.task.hand, [-0.1, 0.55, 0.1])
        l = TASKS["move_white_mug_down"].start(rng)
        assert np.all(np.abs(l.task.white_mug - [-0.2, 0.65]) <= 0.05)


def test_goal_states_drawer_absolute_faucet_and_mugs_relative():
    s0 = _state(white=(-0.05, 0.55), black=(0.02, 0.48), faucet=0.3, drawer=-0.07)
    g = {name: t.goal(s0) for name, t in TASKS.items()}
    assert g["close_drawer"][QPOS_DRAWER] == 0.0 and g["open_drawer"][QPOS_DRAWER] == pytest.approx(-0.15)
    assert g["turn_faucet_left"][QPOS_FAUCET] == pytest.approx(0.3 + np.pi / 5)
    assert g["turn_faucet_right"][QPOS_FAUCET] == pytest.approx(0.3 - np.pi / 5)
    np.testing.assert_allclose(g["move_black_mug_right"][QPOS_BLACK_MUG], [0.02 - 0.1, 0.48])
    np.testing.assert_allclose(g["move_white_mug_down"][QPOS_WHITE_MUG], [-0.05, 0.55 + 0.1])
    for name, t in TASKS.items():  # only the task's value moves, and the goal is a success
        changed = np.flatnonzero(~np.isclose(g[name], s0))
        assert list(changed) == [t.value] and t.success(s0, g[name])
