"""Bad input gets a clear error naming the key, what was expected and what was found.

One place for the cases the per-module tests do not already cover (the bad-input table of docs/errors.md
lists both). Each policy's depth checks run through its own preprocessor (the shared
DepthToMetresStep / PointCloudFromDepthStep / CalibrationCheckStep are built into all of them), on
tiny configs: the whole file runs in well under a minute on one CPU core.
"""

from __future__ import annotations

import copy
import json
import logging
import re

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

import lerobot_flowpolicies  # noqa: F401  (registers policies, envs and processor steps)
from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.integration.processor_steps import DepthInputError, PointCloudFromDepthStep
from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import (
    FlowMatchActorInputError,
)
from lerobot_flowpolicies.spatial.calibration import CalibrationError, load_calibration_file
from tests.policies import test_flow_diffusion as fdp_t
from tests.policies import test_flowmatch_actor as fa_t
from tests.policies import test_h3dp as h3_t

torch.set_num_threads(1)
FDP_CAM, FDP_HW = "cam", 16


# ---------------------------------------------------------------------------------------------
# each policy's preprocessor on one valid observation (depth in millimetres, as LeRobot returns it)
# ---------------------------------------------------------------------------------------------
def _fdp_features(calibration: bool = True) -> dict:
    h = w = FDP_HW
    feats = {
        keys.OBS_STATE: PolicyFeature(FeatureType.STATE, (4,)),
        keys.depth_key(FDP_CAM): PolicyFeature(FeatureType.VISUAL, (1, h, w)),
    }
    if calibration:
        feats[keys.intrinsics_key(FDP_CAM)] = PolicyFeature(FeatureType.STATE, (3, 3))
        feats[keys.extrinsics_key(FDP_CAM)] = PolicyFeature(FeatureType.STATE, (4, 4))
    return feats


def _fdp_config(**kw):
    """3dfdp without a recorded cloud: camera at the origin looking down +z at a plane 1 m away."""
    args = dict(
        input_features=_fdp_features(),
        num_points=fdp_t.N_POINTS,
        point_cloud_bounds_min=[-5.0, -5.0, 0.5],
        point_cloud_bounds_max=[5.0, 5.0, 1.5],
    )
    args.update(kw)
    cfg = fdp_t.small_config(**args)
    cfg.validate_features()
    return cfg


def _fdp_obs(calibration: bool = True) -> dict:
    k = torch.tensor([[10.0, 0, 7.5], [0, 10.0, 7.5], [0, 0, 1]])
    obs = {
        keys.OBS_STATE: torch.zeros(1, 4),
        keys.depth_key(FDP_CAM): torch.full((1, 1, FDP_HW, FDP_HW), 1000.0),
    }
    if calibration:
        obs[keys.intrinsics_key(FDP_CAM)] = k[None]
        obs[keys.extrinsics_key(FDP_CAM)] = torch.eye(4)[None]
    return obs


def _fdp_pre(cfg=None):
    from lerobot_flowpolicies.policies.flow_diffusion.processor_flow_diffusion import (
        make_3dfdp_pre_post_processors,
    )

    return make_3dfdp_pre_post_processors(cfg or _fdp_config(), fdp_t._stats())[0]


def _fa_pre(**kw):
    from lerobot_flowpolicies.policies.flowmatch_actor.processor_flowmatch_actor import (
        make_3dfa_pre_post_processors,
    )

    cfg = fa_t.small_config(**kw)
    cfg.validate_features()
    return make_3dfa_pre_post_processors(cfg, dataset_stats=fa_t.action_stats(4))[0]


def _fa_obs() -> dict:
    obs = {k: v[0, -1] for k, v in fa_t.synthetic_batch(("front",)).items() if k.startswith("observation.")}
    obs[keys.depth_key("front")] = obs[keys.depth_key("front")] * 1000.0  # 0.5..1.5 m in millimetres
    return obs


def _h3_pre(**kw):
    from lerobot_flowpolicies.policies.h3dp.processor_h3dp import make_h3dp_pre_post_processors

    cfg = h3_t.small_config(**kw)
    cfg.validate_features()
    stats = {
        keys.OBS_STATE: {"min": torch.full((4,), -1.0), "max": torch.ones(4)},
        "action": {"min": torch.full((4,), -1.0), "max": torch.ones(4)},
    }
    return make_h3dp_pre_post_processors(cfg, stats)[0]


def _h3_obs() -> dict:
    return {
        h3_t.RGB: torch.rand(3, h3_t.H, h3_t.W),
        h3_t.DEPTH: torch.full((1, h3_t.H, h3_t.W), 1234.0),
        keys.OBS_STATE: torch.zeros(4),
    }


POLICIES = {
    # name: (preprocessor factory taking config overrides, valid observation, depth key)
    "3dfdp": (lambda **kw: _fdp_pre(_fdp_config(**kw)), _fdp_obs, keys.depth_key(FDP_CAM)),
    "3dfa": (_fa_pre, _fa_obs, keys.depth_key("front")),
    "h3dp": (_h3_pre, _h3_obs, h3_t.DEPTH),
}


def _with_depth(obs: dict, key: str, edit) -> dict:
    out = dict(obs)
    out[key] = obs[key].clone()
    edit(out[key])
    return out


def _set_pixel(value):
    def edit(d):
        d[..., 3, 3] = value

    return edit


def _fill(value):
    def edit(d):
        d.fill_(value)

    return edit


# case: (depth_unit of the policy, edit of the valid depth, expected message after "<key>: ")
DEPTH_CASES = {
    "nan": (
        "mm",
        _set_pixel(float("nan")),
        "depth must be finite (0 marks a missing measurement), found 1 NaN/inf values",
    ),
    "inf": (
        "mm",
        _set_pixel(float("inf")),
        "depth must be finite (0 marks a missing measurement), found 1 NaN/inf values",
    ),
    "negative": ("mm", _set_pixel(-5.0), "depth must be >= 0, found minimum -5 mm"),
    "all_zero": (
        "mm",
        _fill(0.0),
        "expected at least one pixel > 0 per depth map (0 marks a missing measurement), found 1 of 1 maps "
        "all zero",
    ),
    "metres_as_mm": (
        "mm",
        _fill(1.2),
        "expected a median depth >= 0.02 m, found 1.2 mm = 0.0012 m; the values look "
        "like metres read as mm: set depth_unit='m'",
    ),
    "mm_as_metres": (
        "m",
        _fill(1234.0),
        "expected depth <= 20.0 m (a table-top scene), found up to 1234 m; the values "
        "look like millimetres read as metres: set depth_unit='mm'",
    ),
}
# h3dp + NaN is tests/policies/test_h3dp.py::test_preprocessor_converts_depth_and_rejects_bad_depth.
DEPTH_PARAMS = [(p, c) for p in POLICIES for c in DEPTH_CASES if (p, c) != ("h3dp", "nan")]


@pytest.mark.parametrize("policy", list(POLICIES))
def test_valid_depth_with_holes_passes_each_preprocessor(policy):
    """The control for the cases below: holes (0) are fine and stay 0; depth comes out in metres."""
    make_pre, make_obs, key = POLICIES[policy]
    obs = _with_depth(make_obs(), key, lambda d: d[..., :2, :].zero_())
    out = make_pre()(obs)
    depth = out[key]
    assert float(depth[..., :2, :].abs().max()) == 0.0
    assert float(depth[depth > 0].min()) >= 0.5 and float(depth.max()) <= 1.5


@pytest.mark.parametrize("policy, case", DEPTH_PARAMS)
def test_bad_depth_is_rejected_by_each_policys_preprocessor(policy, case):
    make_pre, make_obs, key = POLICIES[policy]
    unit, edit, message = DEPTH_CASES[case]
    pre = make_pre(depth_unit=unit)
    with pytest.raises(DepthInputError, match=re.escape(f"{key}: {message}")):
        pre(_with_depth(make_obs(), key, edit))


# ---------------------------------------------------------------------------------------------
# point clouds: empty after cropping, fewer points than requested
# ---------------------------------------------------------------------------------------------
def test_empty_point_cloud_after_cropping_3dfdp():
    pre = _fdp_pre(
        _fdp_config(point_cloud_bounds_min=[5.0, 5.0, 5.0], point_cloud_bounds_max=[6.0, 6.0, 6.0])
    )
    with pytest.raises(
        DepthInputError,
        match=re.escape(
            "observation.point_cloud: expected >= 1 point(s) inside the crop box [5.0, 5.0, 5.0] .. [6.0, 6.0, 6.0], "
            "found 0 from cameras ['cam']: check the crop bounds (point_cloud_bounds_min/max)"
        ),
    ):
        pre(_fdp_obs())


def test_empty_scene_after_cropping_3dfa():
    from lerobot_flowpolicies.policies.flowmatch_actor.modeling_flowmatch_actor import FlowMatchActor3DPolicy

    policy = FlowMatchActor3DPolicy(
        fa_t.small_config(scene_bounds_min=[5.0, 5.0, 5.0], scene_bounds_max=[6.0, 6.0, 6.0]),
        dataset_stats=fa_t.action_stats(4),
    )
    with pytest.raises(
        FlowMatchActorInputError,
        match=re.escape(
            "['observation.images.front_depth']: expected >= 1 scene token with a valid 3D point per sample, found 0 "
            "in sample(s) [0, 1] (depth all zero, or every point outside scene_bounds [5.0, 5.0, 5.0]..[6.0, 6.0, 6.0])"
        ),
    ):
        policy.forward(fa_t.synthetic_batch(("front",)))


def test_empty_point_cloud_after_cropping_in_the_env():
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    env = MetaWorld3DEnvConfig(
        task="reach-v3",
        image_height=32,
        image_width=32,
        num_points=64,
        point_cloud_bounds_min=[5.0, 5.0, 5.0],
        point_cloud_bounds_max=[6.0, 6.0, 6.0],
    ).make_single_env()
    with pytest.raises(
        ValueError,
        match=re.escape(
            "point_cloud: expected >= 1 depth point of cameras ['corner2'] inside the crop box [5.0, 5.0, 5.0] .. "
            "[6.0, 6.0, 6.0], found 0; check --env.point_cloud_bounds_min/max"
        ),
    ):
        env.reset(seed=0)
    env.close()


def test_fewer_points_than_requested_pads_with_one_warning_and_min_points_is_an_error(caplog):
    h = w = 8  # 64 pixels for 128 requested points
    cfg = _fdp_config(
        input_features={
            **_fdp_features(),
            keys.depth_key(FDP_CAM): PolicyFeature(FeatureType.VISUAL, (1, h, w)),
        }
    )
    pre = _fdp_pre(cfg)
    obs = {**_fdp_obs(), keys.depth_key(FDP_CAM): torch.full((1, 1, h, w), 1000.0)}
    with caplog.at_level(logging.WARNING, logger="lerobot_flowpolicies.integration.processor_steps"):
        out = pre(dict(obs))
        pre(dict(obs))
    warnings = [r.getMessage() for r in caplog.records if "num_points" in r.getMessage()]
    assert warnings == [
        "observation.point_cloud: expected 128 points (num_points), found only 64 inside the crop box "
        "from cameras ['cam']; padding repeats the first point (harmless for max-pooling; lower "
        "num_points or widen the bounds)"
    ]
    cloud = out[keys.OBS_POINT_CLOUD]
    assert cloud.shape == (1, 128, 6) and len(torch.unique(cloud[0, :, :3], dim=0)) == 64
    step = PointCloudFromDepthStep(cameras=[FDP_CAM], num_points=128, use_rgb=False, min_points=100)
    with pytest.raises(
        DepthInputError,
        match=re.escape(
            "observation.point_cloud: expected >= 100 point(s) inside the crop box None .. None, found 64"
        ),
    ):
        step.observation(dict(obs))


# ---------------------------------------------------------------------------------------------
# calibration: missing, malformed (file and per frame), file without the camera
# ---------------------------------------------------------------------------------------------
def test_missing_calibration_3dfdp_config_and_preprocessor():
    with pytest.raises(
        ValueError,
        match=re.escape(
            "camera 'cam': no 'observation.intrinsics.cam' / 'observation.extrinsics.cam' in the features and no "
            "calibration_file; the point cloud cannot be built from depth"
        ),
    ):
        fdp_t.small_config(input_features=_fdp_features(calibration=False)).validate_features()
    pre = _fdp_pre()  # built for a dataset with calibration, fed a frame without it
    with pytest.raises(
        CalibrationError,
        match=re.escape(
            "camera 'cam' has no calibration: expected 'observation.intrinsics.cam' (3x3) and 'observation.extrinsics.cam' "
            "(4x4 world-from-camera) in the observation, or a policy calibration / calibration_file entry for it"
        ),
    ):
        pre(_fdp_obs(calibration=False))


def _cal(**cam) -> dict:
    base = {
        "intrinsics": [[10.0, 0, 7.5], [0, 10.0, 7.5], [0, 0, 1]],
        "world_from_camera": np.eye(4).tolist(),
    }
    base.update(cam)
    return {"convention": "opencv", "cameras": {"front": base}}


NOT_ROTATION = np.diag([2.0, 1.0, 1.0, 1.0]).tolist()
CALIBRATION_FILE_CASES = {
    "not_json": (
        "{oops",
        "calibration file {path!r} is not valid JSON: Expecting property name enclosed in double quotes",
    ),
    "top_level_list": ([1, 2], "{path}: expected a JSON object with a 'cameras' mapping, found list"),
    "no_cameras": (
        {"front": {}},
        "{path}: expected a non-empty 'cameras' mapping of camera name -> intrinsics / "
        "world_from_camera, found NoneType (top-level keys ['front'])",
    ),
    "wrong_convention": (
        {**_cal(), "convention": "opengl"},
        "{path}: only the 'opencv' convention is supported, got 'opengl'",
    ),
    "camera_lacks_extrinsics": (
        {"cameras": {"front": {"intrinsics": np.eye(3).tolist()}}},
        "{path}: camera 'front' needs 'world_from_camera', found ['intrinsics']",
    ),
    "intrinsics_shape": (
        _cal(intrinsics=[[1.0, 0, 0], [0, 1.0, 0]]),
        "{path}: camera 'front': intrinsics must be 3x3, got shape (2, 3)",
    ),
    "intrinsics_ragged": (
        _cal(intrinsics=[[1.0, 0], [0]]),
        "{path}: camera 'front': intrinsics must be a matrix of numbers, found [[1.0, 0], [0]]",
    ),
    "intrinsics_nan": (
        _cal(intrinsics=[[float("nan"), 0, 7.5], [0, 10.0, 7.5], [0, 0, 1]]),
        "{path}: camera 'front': intrinsics must be finite, found 1 NaN/inf values",
    ),
    "focal_not_positive": (
        _cal(intrinsics=[[-10.0, 0, 7.5], [0, 10.0, 7.5], [0, 0, 1]]),
        "{path}: camera 'front': focal lengths fx, fy must be > 0, got -10.0, 10.0",
    ),
    "extrinsics_shape": (
        _cal(world_from_camera=np.eye(4)[:3].tolist()),
        "{path}: camera 'front': world_from_camera must be 4x4, got shape (3, 4)",
    ),
    "extrinsics_inf": (
        _cal(world_from_camera=[[1, 0, 0, float("inf")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        "{path}: camera 'front': world_from_camera must be finite, found 1 NaN/inf values",
    ),
    "extrinsics_last_row": (
        _cal(world_from_camera=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]),
        "{path}: camera 'front': world_from_camera last row must be [0, 0, 0, 1], got [0. 0. 1. 1.]",
    ),
    "extrinsics_not_rigid": (
        _cal(world_from_camera=NOT_ROTATION),
        "{path}: camera 'front': world_from_camera rotation must be orthonormal (R^T R = I), found "
        "max |R^T R - I| = 3",
    ),
}


@pytest.mark.parametrize("case", list(CALIBRATION_FILE_CASES))
def test_malformed_calibration_file_is_named(tmp_path, case):
    content, message = CALIBRATION_FILE_CASES[case]
    path = tmp_path / "calib.json"
    # json.dumps writes NaN/Infinity, which Python's json (and so the loader) reads back
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(CalibrationError, match=re.escape(message.format(path=str(path)))):
        load_calibration_file(path)


def test_missing_calibration_file_is_named(tmp_path):
    path = tmp_path / "nope.json"
    with pytest.raises(CalibrationError, match=re.escape(f"calibration file {str(path)!r} does not exist")):
        load_calibration_file(path)


def test_calibration_file_without_the_camera_3dfa_and_3dfdp(tmp_path):
    from lerobot_flowpolicies.policies.flowmatch_actor.modeling_flowmatch_actor import FlowMatchActor3DPolicy

    path = tmp_path / "calib.json"
    cal = _cal()
    cal["cameras"] = {"back": cal["cameras"]["front"]}
    path.write_text(json.dumps(cal))
    with pytest.raises(
        FlowMatchActorInputError,
        match=re.escape(f"{path}: no calibration for camera(s) ['front']; it has ['back']"),
    ):
        FlowMatchActor3DPolicy(
            fa_t.small_config(calibration=False, calibration_file=str(path)),
            dataset_stats=fa_t.action_stats(4),
        )
    cfg = _fdp_config(input_features=_fdp_features(calibration=False), calibration_file=str(path))
    with pytest.raises(
        CalibrationError,
        match=re.escape(
            f"{path}: expected an entry for camera 'cam' (the observation has no 'observation.intrinsics.cam' / "
            "'observation.extrinsics.cam'), found cameras ['back']"
        ),
    ):
        _fdp_pre(cfg)(_fdp_obs(calibration=False))


def _set_k(value):
    def edit(obs, cam):
        obs[keys.intrinsics_key(cam)] = value

    return edit


def _set_e(value):
    def edit(obs, cam):
        obs[keys.extrinsics_key(cam)] = value

    return edit


K_NAN = torch.tensor([[[10.0, 0, 7.5], [0, float("nan"), 7.5], [0, 0, 1]]])
FRAME_CALIBRATION_CASES = {
    "intrinsics_shape": (_set_k(torch.zeros(1, 3, 4)), "{k}: intrinsics must be 3x3, got shape (1, 3, 4)"),
    "intrinsics_nan": (_set_k(K_NAN), "{k}: intrinsics must be finite, found 1 NaN/inf values"),
    "extrinsics_not_rigid": (
        _set_e(torch.tensor(NOT_ROTATION)[None]),
        "{e}: world_from_camera rotation must be orthonormal (R^T R = I), found max |R^T R - I| = 3",
    ),
}
FRAME_POLICIES = {"3dfdp": (_fdp_pre, _fdp_obs, FDP_CAM), "3dfa": (_fa_pre, _fa_obs, "front")}


@pytest.mark.parametrize("policy", list(FRAME_POLICIES))
@pytest.mark.parametrize("case", list(FRAME_CALIBRATION_CASES))
def test_malformed_per_frame_calibration_is_rejected_by_the_preprocessor(policy, case):
    make_pre, make_obs, cam = FRAME_POLICIES[policy]
    edit, message = FRAME_CALIBRATION_CASES[case]
    obs = make_obs()
    edit(obs, cam)
    with pytest.raises(
        CalibrationError,
        match=re.escape(message.format(k=keys.intrinsics_key(cam), e=keys.extrinsics_key(cam))),
    ):
        make_pre()(obs)


# ---------------------------------------------------------------------------------------------
# camera names that the dataset / env does not have
# ---------------------------------------------------------------------------------------------
def test_configured_camera_absent_from_the_dataset_each_policy():
    with pytest.raises(
        FlowMatchActorInputError,
        match=re.escape("camera 'wrist': missing input feature 'observation.images.wrist'"),
    ):
        fa_t.small_config(cameras=["wrist"]).validate_features()
    with pytest.raises(
        ValueError,
        match=re.escape(
            "point_cloud_cameras lists 'wrist' but 'observation.images.wrist_depth' is not an input feature"
        ),
    ):
        fdp_t.small_config(input_features=_fdp_features(), point_cloud_cameras=["wrist"]).validate_features()
    with pytest.raises(
        ValueError,
        match=re.escape(
            "h3dp needs input feature 'observation.images.wrist' (camera 'wrist'); input features are "
            "['observation.images.corner2', 'observation.images.corner2_depth', 'observation.point_cloud', "
            "'observation.state']"
        ),
    ):
        h3_t.small_config(camera="wrist").validate_features()


WRIST_IN_METAWORLD = (
    "cameras ['wrist'] are not in this scene; available cameras: ['topview', 'corner', 'corner2', 'corner3', "
    "'behindGripper', 'gripperPOV']"
)


def test_camera_absent_from_the_env_and_the_recorder_writes_nothing(tmp_path):
    from lerobot_flowpolicies.data.record import RecordConfig, record
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    env_cfg = MetaWorld3DEnvConfig(
        task="reach-v3", cameras=["wrist"], image_height=32, image_width=32, num_points=64
    )
    with pytest.raises(ValueError, match=re.escape(WRIST_IN_METAWORLD)):
        env_cfg.make_single_env().reset(seed=0)
    cfg = RecordConfig(env=env_cfg, num_episodes=1, scene_flow=False)
    cfg.dataset.root = str(tmp_path / "ds")
    with pytest.raises(ValueError, match=re.escape(WRIST_IN_METAWORLD)):
        record(cfg)
    assert not (tmp_path / "ds").exists()


# ---------------------------------------------------------------------------------------------
# action dimension: a checkpoint run in an env (or fine-tuned on a dataset) with other actions
# ---------------------------------------------------------------------------------------------
def _saved_policy(policy: str, path, fa_camera: str = "corner2"):
    if policy == "3dfdp":
        from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import FlowDiffusion3DPolicy

        model = FlowDiffusion3DPolicy(fdp_t.small_config())
    elif policy == "3dfa":
        from lerobot_flowpolicies.policies.flowmatch_actor.modeling_flowmatch_actor import (
            FlowMatchActor3DPolicy,
        )

        model = FlowMatchActor3DPolicy(fa_t.small_config((fa_camera,)), dataset_stats=fa_t.action_stats(4))
    else:
        from lerobot_flowpolicies.policies.h3dp.modeling_h3dp import H3DPPolicy

        model = H3DPPolicy(h3_t.small_config())
    model.save_pretrained(path)


@pytest.mark.parametrize("policy", ["3dfdp", "3dfa", "h3dp"])
def test_env_action_dim_differs_from_the_checkpoint(policy, tmp_path):
    """What lerobot-eval does (make_policy with the env's features): a 4-D checkpoint in aloha_3d's 14-D joints."""
    from lerobot_flowpolicies.envs.configs import Aloha3DEnvConfig, MetaWorld3DEnvConfig

    _saved_policy(policy, tmp_path)
    assert _eval_load(tmp_path, MetaWorld3DEnvConfig(task="reach-v3")).config.output_features[
        "action"
    ].shape == (4,)
    with pytest.raises(
        ValueError,
        match=re.escape(
            f"'action': the checkpoint {str(tmp_path)!r} predicts actions of shape (4,), but the env or dataset in use has "
            "actions of shape (14,)"
        ),
    ):
        _eval_load(tmp_path, Aloha3DEnvConfig())


def _eval_load(path, env_cfg):
    """The policy as lerobot-eval builds it: the checkpoint's config, the env's features."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy

    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.pretrained_path = path
    cfg.device = "cpu"
    return make_policy(cfg, env_cfg=env_cfg)


def test_env_lacks_the_policys_camera(tmp_path):
    """LeRobot's own make_policy check (no code of ours): a 3dfa trained on camera 'front', Meta-World has corner2."""
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    _saved_policy("3dfa", tmp_path, fa_camera="front")
    with pytest.raises(
        ValueError,
        match=re.escape(
            "Feature mismatch between dataset/environment and policy config.\n"
            "- Missing features: ['observation.images.front', 'observation.images.front_depth']\n"
            "- Extra features: ['observation.images.corner2', 'observation.images.corner2_depth']"
        ),
    ):
        _eval_load(tmp_path, MetaWorld3DEnvConfig(task="reach-v3"))


# ---------------------------------------------------------------------------------------------
# unknown task names
# ---------------------------------------------------------------------------------------------
def test_unknown_metaworld_task_fails_in_the_env_config():
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    with pytest.raises(
        ValueError,
        match=re.escape(
            "unknown Meta-World task or group 'drawer-opne-v3'; groups: "
            "['easy', 'hard', 'medium', 'very_hard'], tasks: assembly-v3,"
        ),
    ):
        MetaWorld3DEnvConfig(task="drawer-opne-v3")
    assert MetaWorld3DEnvConfig(task="easy").task == "easy"  # groups stay valid


def test_unknown_aloha_task_fails_in_the_harness_plan():
    from lerobot_flowpolicies.bench.configs import RunConfig
    from lerobot_flowpolicies.bench.runner import expand_tasks, plan_runs

    with pytest.raises(
        ValueError,
        match=re.escape(
            "unknown ALOHA task 'AlohaPour-v0'; valid tasks: AlohaTransferCube-v0, AlohaInsertion-v0"
        ),
    ):
        plan_runs(
            RunConfig(env="aloha_3d", policies=["diffusion_cpu"], tasks=["AlohaTransferCube-v0,AlohaPour-v0"])
        )
    assert expand_tasks("aloha_3d", ["gym_aloha/AlohaInsertion-v0"]) == ["AlohaInsertion-v0"]


# ---------------------------------------------------------------------------------------------
# the recorder loses nothing on a bad frame
# ---------------------------------------------------------------------------------------------
def test_recorder_bad_frame_stops_with_finished_episodes_intact(tmp_path, monkeypatch):
    """A NaN depth pixel in the 2nd episode: nothing of it is written, the 1st episode and its seed are kept."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.data import record as rec
    from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig

    real = rec.run_episode
    calls = []

    def corrupt_second(seed):
        """Episode 1 as simulated; episode 2 = a copy of it (saves a simulation) with one NaN depth pixel."""
        if calls:
            result = copy.deepcopy(calls[0][1])
            result["seed"] = seed
            result["frames"][3][keys.depth_key("corner2")][5, 5, 0] = np.nan
        else:
            result = real(seed)
        if result["success"]:
            calls.append((seed, result))
        return result

    monkeypatch.setattr(rec, "run_episode", corrupt_second)
    root = tmp_path / "ds"
    cfg = rec.RecordConfig(
        env=MetaWorld3DEnvConfig(
            task="reach-v3", image_height=32, image_width=32, num_points=64, episode_length=100
        ),
        num_episodes=2,
        scene_flow=False,
    )
    cfg.dataset.repo_id, cfg.dataset.root = "local/bad_frame", str(root)
    with pytest.raises(DepthInputError) as err:
        rec.record(cfg)
    calls = [seed for seed, _ in calls]
    assert str(err.value) == (
        f"episode seed {calls[1]}, frame 3: observation.images.corner2_depth: depth must be finite (0 marks a missing "
        "measurement), found 1 NaN/inf values of 1024"
    )
    ds = LeRobotDataset("local/bad_frame", root=root)
    assert ds.num_episodes == 1 and int(ds[0]["episode_seed"]) == calls[0]
    meta = rec.load_recording_meta(root)
    assert meta["episode_seeds"] == [calls[0]]
