"""aloha_3d: observations, calibration, control modes and the scripted experts."""

import numpy as np
import pytest

from lerobot_flowpolicies.envs.configs import Aloha3DEnvConfig

SMALL = dict(image_height=48, image_width=64, num_points=128)


@pytest.fixture(scope="module")
def joint_env():
    return Aloha3DEnvConfig(
        task="AlohaTransferCube-v0", cameras=["top", "left_wrist"], **SMALL
    ).make_single_env(segmentation=True)


def test_observation_keys_shapes_dtypes(joint_env):
    obs, info = joint_env.reset(seed=0)
    assert info["is_success"] is False
    assert set(obs) == {
        "pixels",
        "agent_pos",
        "point_cloud",
        "ee_pose",
        *(f"{k}.{c}" for k in ("depth", "intrinsics", "extrinsics") for c in ("top", "left_wrist")),
    }
    assert joint_env.observation_space.contains(obs)
    for cam in ("top", "left_wrist"):
        assert obs["pixels"][cam].shape == (48, 64, 3) and obs["pixels"][cam].dtype == np.uint8
        assert obs[f"depth.{cam}"].shape == (48, 64, 1) and obs[f"depth.{cam}"].dtype == np.float32
        assert obs[f"intrinsics.{cam}"].shape == (3, 3) and obs[f"extrinsics.{cam}"].shape == (4, 4)
    assert obs["agent_pos"].shape == (14,) and obs["agent_pos"].dtype == np.float64
    # gym-aloha's start pose; grippers as normalized finger positions
    np.testing.assert_allclose(obs["agent_pos"][:6], [0, -0.96, 1.16, 0, -0.3, 0], atol=1e-9)
    assert obs["point_cloud"].shape == (128, 6) and obs["point_cloud"].dtype == np.float32
    assert obs["ee_pose"].shape == (16,) and obs["ee_pose"].dtype == np.float32
    for arm in range(2):
        np.testing.assert_allclose(np.linalg.norm(obs["ee_pose"][8 * arm + 3 : 8 * arm + 7]), 1.0, atol=1e-5)
        assert 0.0 <= obs["ee_pose"][8 * arm + 7] <= 1.0
    # the two arms start mirrored about x = 0
    np.testing.assert_allclose(obs["ee_pose"][0], -obs["ee_pose"][8], atol=1e-4)
    assert joint_env.action_space.shape == (14,)
    assert joint_env.body_poses().shape == (joint_env.model.nbody, 12)
    ids = joint_env.last_point_body_ids
    assert ids.shape == (128,) and ids.dtype == np.int64
    assert joint_env.model.body("box").id in set(ids.tolist())  # the cube is in the cropped cloud
    np.testing.assert_array_equal(
        joint_env.render(), obs["pixels"]["top"]
    )  # eval videos: the policy's frames
    assert "cube" in joint_env.task_description


def test_depth_of_table_pixels_unprojects_to_table_plane(joint_env):
    """Hand unprojection: p_cam = d * ((u - cx) / f, (v - cy) / f, 1); p_world = R p_cam + t."""
    joint_env.reset(seed=1)
    frame = joint_env.last_frames["top"]
    table_geom = joint_env.model.geom("table").id
    vs, us = np.nonzero(frame.segmentation == table_geom)
    assert len(vs) > 100
    pick = np.linspace(0, len(vs) - 1, 25).astype(int)
    k, ext = frame.intrinsics, frame.extrinsics
    for v, u in zip(vs[pick], us[pick], strict=True):
        d = float(frame.depth[v, u])
        p_cam = np.array([(u - k[0, 2]) / k[0, 0] * d, (v - k[1, 2]) / k[1, 1] * d, d])
        p_world = ext[:3, :3] @ p_cam + ext[:3, 3]
        assert abs(p_world[2]) < 2e-3, (u, v, p_world)
        assert -1.0 < p_world[0] < 1.0 and 0.0 < p_world[1] < 1.3


def test_wrist_extrinsics_follow_the_arm(joint_env):
    obs, _ = joint_env.reset(seed=0)
    before_wrist, before_top = obs["extrinsics.left_wrist"].copy(), obs["extrinsics.top"].copy()
    action = obs["agent_pos"].copy()
    action[0] += 0.3  # left waist
    for _ in range(5):
        obs, *_ = joint_env.step(action)
    assert np.abs(obs["extrinsics.left_wrist"] - before_wrist).max() > 1e-2
    np.testing.assert_array_equal(obs["extrinsics.top"], before_top)


def test_ee_control_tracks_a_target():
    env = Aloha3DEnvConfig(task="AlohaInsertion-v0", control="ee", **SMALL).make_single_env()
    obs, _ = env.reset(seed=0)
    assert env.action_space.shape == (16,)
    target = obs["ee_pose"].astype(np.float64).copy()
    # in the arms' vertical planes (sideways targets also need the waist to turn: slower)
    target[0:3] += [0.04, 0.0, -0.05]
    target[8:11] += [-0.03, 0.0, 0.03]
    target[7] = target[15] = 1.0  # open both grippers
    for _ in range(30):
        obs, *_ = env.step(target)
    for arm in range(2):
        err = np.linalg.norm(obs["ee_pose"][8 * arm : 8 * arm + 3] - target[8 * arm : 8 * arm + 3])
        assert err < 0.005, (arm, err)  # from 4-6 cm away
        assert (
            abs(np.dot(obs["ee_pose"][8 * arm + 3 : 8 * arm + 7], target[8 * arm + 3 : 8 * arm + 7])) > 0.999
        )
        assert obs["ee_pose"][8 * arm + 7] > 0.8  # opened


@pytest.mark.parametrize("control", ["joint", "ee"])
def test_ee_frame_is_mujocos_own_quaternion_composition_to_the_bit(control):
    """ee = gripper * weld^-1, composed with MuJoCo's mju_* routines, gives the very bytes of ``ee_frame``
    (which uses spatial.rotations): the observations do not depend on whose quaternion code runs."""
    import mujoco

    env = Aloha3DEnvConfig(task="AlohaInsertion-v0", control=control, **SMALL).make_single_env()
    env.reset_physics(4)
    if control == "joint":
        action = env.qpos14() + np.array([0.3, -0.1, 0.2, 0.4, -0.3, 0.5, 0.0] * 2)
    else:
        action = env.ee_pose().astype(np.float64)
        action[[0, 2, 8, 10]] += [0.03, -0.04, -0.03, 0.03]
        action[3:7] = [0.96, 0.1, 0.2, 0.15]  # a turned, unnormalised target quaternion
    for _ in range(5):
        env.step_physics(action)
    for arm in range(2):
        b = env._gripper_body[arm]
        rel_pos, rel_quat = env._weld_rel[arm]
        conj, quat, offset = np.empty(4), np.empty(4), np.empty(3)
        mujoco.mju_negQuat(conj, rel_quat)
        mujoco.mju_mulQuat(quat, env.data.xquat[b], conj)
        mujoco.mju_rotVecQuat(offset, rel_pos, quat)
        pos, q = env.ee_frame(arm)
        assert pos.tobytes() == (env.data.xpos[b] - offset).tobytes()
        assert q.tobytes() == (quat / np.linalg.norm(quat)).tobytes()
        assert abs(q[0]) < 0.999  # a real rotation, not the identity shortcut


@pytest.mark.parametrize("markers", [True, False])
def test_mocap_markers_option_decides_whether_the_targets_are_drawn(markers):
    """Moving only the mocap targets (no physics step) changes the wrist view exactly when markers are drawn."""
    import mujoco

    env = Aloha3DEnvConfig(
        task="AlohaTransferCube-v0", control="ee", cameras=["right_wrist"], mocap_markers=markers, **SMALL
    ).make_single_env()
    obs, _ = env.reset(seed=0)
    before = obs["pixels"]["right_wrist"].copy()
    np.testing.assert_array_equal(
        env._rig.render(env.data)["right_wrist"].rgb, before
    )  # re-rendering is exact
    env.data.mocap_pos[:] += [0.0, 0.0, 0.03]
    mujoco.mj_forward(env.model, env.data)
    after = env._rig.render(env.data)["right_wrist"].rgb
    changed = int((np.abs(after.astype(int) - before.astype(int)).max(axis=-1) > 0).sum())
    if markers:
        assert changed > 20  # the red cross 13 cm ahead of the gripper moved in the view
    else:
        assert changed == 0


def test_top_fovy_magnifies_the_cube_and_calibration_follows():
    """A narrower top view draws the cube larger; its pixels still lift to the cube's true top face."""
    sizes = {}
    for fovy in (None, 40.0):
        env = Aloha3DEnvConfig(
            task="AlohaTransferCube-v0",
            control="ee",
            image_height=120,
            image_width=160,
            mocap_markers=False,
            top_fovy=fovy,
        ).make_single_env()
        obs, _ = env.reset(seed=0)
        rgb, depth, k, ext = (
            obs["pixels"]["top"],
            obs["depth.top"][..., 0],
            obs["intrinsics.top"],
            obs["extrinsics.top"],
        )
        red = (rgb[..., 0] > 150) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
        v, u = np.nonzero(red)
        z = depth[v, u]
        cam = np.stack([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z, np.ones_like(z)], axis=1)
        world = (cam @ ext.T)[:, :3]
        cube = env.data.qpos[env._obj_joints[0] : env._obj_joints[0] + 3]
        np.testing.assert_allclose(world[:, :2].mean(axis=0), cube[:2], atol=0.006)  # within a 4 cm face
        np.testing.assert_allclose(world[:, 2], cube[2] + 0.02, atol=1e-3)  # the top face
        expected_f = 60.0 / np.tan(np.deg2rad(fovy or 78.0) / 2)
        assert k[0, 0] == pytest.approx(expected_f, rel=1e-5)
        sizes[fovy] = int(red.sum())
    # linear magnification tan(39 deg) / tan(20 deg) = 2.22, so ~4.9x the pixels
    assert 3.5 * sizes[None] < sizes[40.0] < 6.5 * sizes[None], sizes


def test_bad_action_shape_and_unknown_task_messages(joint_env):
    joint_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"control='joint' expects a \(14,\) action"):
        joint_env.step(np.zeros(16))
    with pytest.raises(ValueError, match="valid tasks: AlohaTransferCube-v0, AlohaInsertion-v0"):
        Aloha3DEnvConfig(task="AlohaPour-v0")
    from lerobot_flowpolicies.envs.aloha_3d import Aloha3DEnv

    with pytest.raises(ValueError, match="unknown ALOHA task 'transfer_cube'"):
        Aloha3DEnv("transfer_cube")
    with pytest.raises(ValueError, match="control must be one of"):
        Aloha3DEnvConfig(control="velocity")
    with pytest.raises(ValueError, match="unknown or empty"):
        Aloha3DEnvConfig(cameras=["wrist"])
    with pytest.raises(ValueError, match=r"top_fovy: expected degrees in \(0, 180\) or null, got 0"):
        Aloha3DEnvConfig(top_fovy=0)


def test_config_features_and_vector_env():
    cfg = Aloha3DEnvConfig(control="ee", **SMALL)
    assert cfg.features["action"].shape == (16,) and cfg.features["ee_pose"].shape == (16,)
    assert (
        cfg.features["agent_pos"].shape == (14,)
        and cfg.features_map["depth/top"] == "observation.images.top_depth"
    )
    envs = cfg.create_envs(n_envs=1)
    vec = envs["AlohaTransferCube-v0"][0]
    obs, _ = vec.reset(seed=[0])
    assert obs["point_cloud"].shape == (1, 128, 6)
    vec.close()


@pytest.mark.parametrize("task", ["AlohaTransferCube-v0", "AlohaInsertion-v0"])
def test_joint_replay_of_expert_succeeds(task):
    """Joint mode: the expert replays the joint targets of its own ee rollout with the same seed."""
    from lerobot_flowpolicies.data.experts import make_expert

    cfg = Aloha3DEnvConfig(task=task, control="joint", image_height=16, image_width=16, num_points=32)
    env = cfg.make_single_env()
    expert = make_expert(cfg)
    obs, _ = env.reset(seed=3)
    expert.reset(env, 3)
    assert expert.ee_rollout_success
    for _ in range(cfg.episode_length):
        action = expert.act(env, obs)
        assert action.shape == (14,)
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert info["is_success"] and reward == 4


def _left_arm_path(variant):
    from lerobot_flowpolicies.data.experts_aloha import TransferCubeExpert, interpolate

    expert = TransferCubeExpert("AlohaTransferCube-v0", "ee", variant)
    start = np.zeros(16)
    start[:3], start[3], start[8:11], start[11] = [-0.183, 0.5, 0.307], 1.0, [0.183, 0.5, 0.307], 1.0
    left, _ = expert.plan(start, [np.array([0.1, 0.54, 0.05])])
    return np.stack([interpolate(left, t)[:3] for t in range(261)])


def test_continuous_handover_never_stops_before_the_grasp():
    """The default script's left arm waits motionless for 120 steps; the continuous one always moves,
    at the hand-computed leg speeds: 65.9 mm / 150, 71.6 mm / 70, then 80 mm / 40 steps."""
    default_speed = np.linalg.norm(np.diff(_left_arm_path("default"), axis=0), axis=1)
    assert np.all(default_speed[100:220] == 0.0)
    speed = np.linalg.norm(np.diff(_left_arm_path("continuous"), axis=0), axis=1) * 1000  # mm per step
    np.testing.assert_allclose(speed[:150], 65.9 / 150, rtol=2e-3)
    np.testing.assert_allclose(speed[150:220], 71.6 / 70, rtol=2e-3)
    np.testing.assert_allclose(speed[220:260], 2.0, rtol=1e-6)


def test_continuous_handover_succeeds_in_physics():
    from lerobot_flowpolicies.data.experts import make_expert

    cfg = Aloha3DEnvConfig(task="AlohaTransferCube-v0", control="ee", image_height=8, image_width=8)
    env, expert = cfg.make_single_env(), make_expert(cfg, "continuous")
    for seed in (0, 1):
        env.reset_physics(seed)
        expert.reset(env, seed)
        rewards = [env.step_physics(expert.act(env, None)) for _ in range(cfg.episode_length)]
        assert max(rewards) == 4, (seed, max(rewards))


def test_unknown_expert_variant_names_the_scripts():
    from lerobot_flowpolicies.data.experts import make_expert
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    with pytest.raises(
        ValueError,
        match=r"expert_variant='contnuous' is not a AlohaTransferCube-v0 script; "
        r"available: \['default', 'continuous'\]",
    ):
        make_expert(Aloha3DEnvConfig(task="AlohaTransferCube-v0", control="ee", **SMALL), "contnuous")
    with pytest.raises(ValueError, match=r"available: \['default'\]"):
        make_expert(Aloha3DEnvConfig(task="AlohaInsertion-v0", control="ee", **SMALL), "continuous")
    with pytest.raises(
        ValueError, match=r"expert_variant='continuous' is not a Meta-World script; available: \['default'\]"
    ):
        make_expert(MetaWorld3DEnvConfig(task="drawer-open-v3"), "continuous")
