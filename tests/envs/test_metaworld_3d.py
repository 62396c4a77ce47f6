"""metaworld_3d: observation contract, calibration geometry, seeding and LeRobot integration."""

import numpy as np
import pytest

from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig
from lerobot_flowpolicies.envs.tasks import expand_metaworld_tasks, metaworld_task_tables


def test_all_50_tasks_and_difficulty_groups():
    tables = metaworld_task_tables()
    assert len(tables.descriptions) == 50
    sizes = {g: len(expand_metaworld_tasks(g)) for g in ("easy", "medium", "hard", "very_hard")}
    assert sizes == {"easy": 28, "medium": 11, "hard": 6, "very_hard": 5}
    assert expand_metaworld_tasks("metaworld-reach-v3,drawer-open-v3") == ["reach-v3", "drawer-open-v3"]
    with pytest.raises(ValueError, match="unknown Meta-World task or group 'reach-v2'"):
        expand_metaworld_tasks("reach-v2")


@pytest.fixture(scope="module")
def env():
    return MetaWorld3DEnvConfig(
        task="drawer-open-v3", image_height=64, image_width=64, num_points=256
    ).make_single_env()


def test_observation_contract(env):
    obs, info = env.reset(seed=3)
    assert info["is_success"] is False
    assert obs["pixels"]["corner2"].shape == (64, 64, 3) and obs["pixels"]["corner2"].dtype == np.uint8
    assert obs["depth.corner2"].shape == (64, 64, 1) and obs["depth.corner2"].dtype == np.float32
    assert obs["point_cloud"].shape == (256, 6)
    assert obs["ee_pose"].shape == (8,) and obs["agent_pos"].shape == (4,)
    for key, space in env.observation_space.items():
        if key != "pixels":
            assert space.shape == obs[key].shape, key
    lo, hi = env.bounds
    assert (obs["point_cloud"][:, :3] >= np.array(lo) - 1e-6).all()
    assert (obs["point_cloud"][:, :3] <= np.array(hi) + 1e-6).all()
    np.testing.assert_array_equal(env.render(), obs["pixels"]["corner2"])  # eval videos: the policy's frames
    assert env.task_description == metaworld_task_tables().descriptions["drawer-open-v3"]


def test_video_frames_from_a_second_render_pass_leave_observations_alone():
    """video_frames="render" draws eval-video frames at the visualization size in their own pass; the
    observations stay byte-identical to the default's, so switching the option cannot move a success rate."""
    kwargs = dict(task="drawer-open-v3", image_height=32, image_width=32, num_points=64)
    plain = MetaWorld3DEnvConfig(**kwargs).make_single_env()
    drawn = MetaWorld3DEnvConfig(
        **kwargs, video_frames="render", visualization_height=48, visualization_width=40
    ).make_single_env()
    a, _ = plain.reset(seed=5)
    b, _ = drawn.reset(seed=5)
    action = np.array([0.3, -0.2, 0.1, 0.5], dtype=np.float32)
    for _ in range(3):
        assert plain.render().shape == (32, 32, 3) and drawn.render().shape == (48, 40, 3)
        for key in ("point_cloud", "depth.corner2", "agent_pos"):
            np.testing.assert_array_equal(a[key], b[key])
        np.testing.assert_array_equal(a["pixels"]["corner2"], b["pixels"]["corner2"])
        a, *_ = plain.step(action)
        b, *_ = drawn.step(action)
    with pytest.raises(
        ValueError,
        match=r"metaworld_3d --env.video_frames: expected one of \('observation', "
        r"'render'\), got 'rgb'",
    ):
        MetaWorld3DEnvConfig(task="drawer-open-v3", video_frames="rgb")


def test_hand_projects_onto_its_pixels(env):
    """The calibration is right: the tcp projects inside the image where depth matches its distance."""
    obs, _ = env.reset(seed=0)
    k, ext = obs["intrinsics.corner2"], obs["extrinsics.corner2"]
    tcp = obs["ee_pose"][:3].astype(np.float64)
    cam = np.linalg.inv(ext) @ np.append(tcp, 1.0)
    u, v = (k @ (cam[:3] / cam[2]))[:2]
    assert 0 <= u < 64 and 0 <= v < 64
    depth = obs["depth.corner2"][..., 0]
    window = depth[max(int(v) - 3, 0) : int(v) + 4, max(int(u) - 3, 0) : int(u) + 4]
    assert np.abs(window - cam[2]).min() < 0.05  # some pixel near the tcp sees the gripper at that depth


def test_seeded_resets_randomize_and_repeat(env):
    a, _ = env.reset(seed=1)
    b, _ = env.reset(seed=2)
    c, _ = env.reset(seed=1)
    np.testing.assert_array_equal(a["point_cloud"], c["point_cloud"])
    assert not np.array_equal(env.reset_physics(1)[4:7], env.reset_physics(2)[4:7])  # object position moved
    assert not np.array_equal(a["point_cloud"], b["point_cloud"])


def test_wrong_action_shape_is_a_clear_error(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"expects a \(4,\) delta action .* got shape \(7,\)"):
        env.step(np.zeros(7))


def test_config_features_and_vector_env():
    cfg = MetaWorld3DEnvConfig(
        task="reach-v3", image_height=32, image_width=32, num_points=64, episode_length=5
    )
    assert cfg.features_map["depth/corner2"] == "observation.images.corner2_depth"
    envs = cfg.create_envs(n_envs=1)
    vec = envs["reach-v3"][0]
    obs, _ = vec.reset(seed=[0])
    assert obs["point_cloud"].shape == (1, 64, 6)
    vec.close()


def test_first_frame_after_reset_shows_the_new_episode(env):
    """Reset must run forward kinematics: otherwise frame 0 (and its flow labels) shows the last episode."""
    env.reset(seed=0)
    env.reset(seed=1)
    before = env.body_poses()[:, :3].copy()
    env.step_physics(np.zeros(4, dtype=np.float32))
    assert np.abs(env.body_poses()[:, :3] - before).max() < 0.01
