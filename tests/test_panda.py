"""Scene MJCF: Menagerie kinematic chain, joint ranges, collision filtering, cameras."""

import mujoco
import numpy as np
import pytest

from envs_mjx import panda


@pytest.fixture(scope="module")
def model():
    return panda.load_model()


def test_chain_matches_menagerie_at_zero(model):
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    want = {
        "link1": (0, 0, 0.333),
        "link3": (0, 0, 0.649),
        "link4": (0.0825, 0, 0.649),
        "link5": (0, 0, 1.033),
        "link7": (0.088, 0, 1.033),
        "hand": (0.088, 0, 0.926),
    }
    for body, pos in want.items():
        np.testing.assert_allclose(d.body(body).xpos, pos, atol=1e-6, err_msg=body)
    # hand rotated -45 deg about z relative to link7 (which points down at q = 0)
    want_q = np.zeros(4)
    mujoco.mju_mulQuat(want_q, d.body("link7").xquat, np.array([0.9238795, 0, 0, -0.3826834]))
    np.testing.assert_allclose(d.body("hand").xquat, want_q, atol=1e-6)
    np.testing.assert_allclose(d.body("link7").xmat.reshape(3, 3)[:, 2], [0, 0, -1], atol=1e-6)


def test_home_posture_gripper_down(model):
    d = mujoco.MjData(model)
    d.qpos[:] = panda.HOME_QPOS
    mujoco.mj_forward(model, d)
    z = d.site_xmat[0].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(z, [0, 0, -1], atol=1e-3)


def test_joint_ranges_and_actuators(model):
    rng = {n: model.joint(n).range for n in panda.ARM_JOINTS + panda.FINGER_JOINTS}
    np.testing.assert_allclose(rng["joint2"], [-1.7628, 1.7628])
    np.testing.assert_allclose(rng["joint4"], [-3.0718, -0.0698])
    np.testing.assert_allclose(rng["joint6"], [-0.0175, 3.7525])
    np.testing.assert_allclose(rng["finger_joint1"], [0, 0.04])
    assert model.nu == 8 and model.neq == 1
    assert np.all(model.actuator_forcelimited[:7]) and model.actuator_forcerange[0, 1] == 87


def test_only_hand_and_pads_collide(model):
    colliding = {model.geom(i).name for i in range(model.ngeom) if model.geom_contype[i] or model.geom_conaffinity[i]}
    assert colliding == {"hand_c", "left_pad", "right_pad", "table_plane"}
    assert mujoco.mjtGeom.mjGEOM_MESH not in set(model.geom_type)


def test_cameras_share_fovy(model):
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in ("front", "wrist")]
    assert min(ids) >= 0
    assert model.cam_fovy[ids[0]] == model.cam_fovy[ids[1]]


def test_bad_fragment_is_a_clear_error():
    with pytest.raises(ValueError, match="scene_xml"):
        panda.build_scene_xml("<body name='x'>")
