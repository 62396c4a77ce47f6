"""The harness evaluates checkpoints that read no RGB with `--env.observe_rgb=false` (no RGB pass)."""

from __future__ import annotations

import json

import pytest

from lerobot_flowpolicies.bench.runner import Bench, checkpoint_reads_rgb, is_rgb_feature, plan_runs
from tests.bench.test_harness import _cfg as harness_cfg


def _feature(kind: str, *shape: int) -> dict:
    return {"type": kind, "shape": list(shape)}


# Hand-written after the config.json files lerobot-train writes for each preset (input features as saved).
FDP_XYZ = {
    "type": "3dfdp",
    "use_point_cloud_rgb": False,
    "input_features": {
        "observation.state": _feature("STATE", 4),
        "observation.point_cloud": _feature("ENV", 512, 6),
    },
}
FDP_RGB = {**FDP_XYZ, "use_point_cloud_rgb": True}
FDP_FROM_DEPTH = {  # clouds built from depth + calibration: depth images are not RGB
    "type": "3dfdp",
    "input_features": {
        "observation.state": _feature("STATE", 4),
        "observation.images.corner2_depth": _feature("VISUAL", 1, 128, 128),
        "observation.intrinsics.corner2": _feature("ENV", 3, 3),
        "observation.extrinsics.corner2": _feature("ENV", 4, 4),
    },
}
FDP_FROM_DEPTH_RGB = {
    **FDP_FROM_DEPTH,
    "use_point_cloud_rgb": True,
    "input_features": {
        **FDP_FROM_DEPTH["input_features"],
        "observation.images.corner2": _feature("VISUAL", 3, 128, 128),
    },
}
FA = {
    "type": "3dfa",
    "input_features": {
        "observation.ee_pose": _feature("STATE", 8),
        "observation.images.corner2": _feature("VISUAL", 3, 128, 128),
        "observation.images.corner2_depth": _feature("VISUAL", 1, 128, 128),
        "observation.intrinsics.corner2": _feature("STATE", 3, 3),
        "observation.extrinsics.corner2": _feature("STATE", 4, 4),
    },
}
H3DP = {
    "type": "h3dp",
    "camera": "corner2",
    "input_features": {
        "observation.images.corner2": _feature("VISUAL", 3, 128, 128),
        "observation.images.corner2_depth": _feature("VISUAL", 1, 128, 128),
        "observation.state": _feature("STATE", 4),
    },
}
DIFFUSION = {
    "type": "diffusion",
    "input_features": {
        "observation.state": _feature("STATE", 4),
        "observation.images.corner2": _feature("VISUAL", 3, 128, 128),
    },
}
DIFFUSION_SINGLE_IMAGE = {
    "type": "diffusion",
    "input_features": {
        "observation.state": _feature("STATE", 2),
        "observation.image": _feature("VISUAL", 3, 96, 96),
    },
}


@pytest.mark.parametrize(
    "config, reads",
    [
        (FDP_XYZ, False),
        ({**FDP_XYZ, "use_point_cloud_rgb": None}, False),
        ({k: v for k, v in FDP_XYZ.items() if k != "use_point_cloud_rgb"}, False),
        (FDP_FROM_DEPTH, False),
        (FDP_RGB, True),
        (FDP_FROM_DEPTH_RGB, True),
        (FA, True),
        (H3DP, True),
        (DIFFUSION, True),
        (DIFFUSION_SINGLE_IMAGE, True),
        ({"type": "diffusion"}, True),  # no input features: LeRobot takes them from the env, images included
        ({"type": "act", "input_features": {"observation.state": _feature("STATE", 4)}}, False),
    ],
    ids=lambda v: v if isinstance(v, bool) else None,
)
def test_checkpoint_reads_rgb(config, reads):
    assert checkpoint_reads_rgb(config) is reads


def test_depth_keys_are_not_rgb():
    assert is_rgb_feature("observation.images.corner2")
    assert is_rgb_feature("observation.images.front_depthcam")  # a camera named so, not a depth key
    assert is_rgb_feature("observation.image")
    assert not is_rgb_feature("observation.images.corner2_depth")
    assert not is_rgb_feature("observation.point_cloud")
    assert not is_rgb_feature("observation.state")


def _bench(tmp_path, **kw) -> Bench:
    cfg = harness_cfg(tmp_path, policies=["3dfdp_cpu"], tasks=["drawer-open-v3"], **kw)
    return Bench(cfg, show_progress=False)


def _checkpoint(tmp_path, config: dict):
    path = tmp_path / "pretrained_model"
    path.mkdir(exist_ok=True)
    (path / "config.json").write_text(json.dumps(config))
    return path


def _observe_flags(cmd: list[str]) -> list[str]:
    return [a for a in cmd if a.startswith("--env.observe_rgb")]


@pytest.mark.parametrize(
    "config, flags",
    [(FDP_XYZ, ["--env.observe_rgb=false"]), (FDP_RGB, []), (FA, []), (H3DP, []), (DIFFUSION, [])],
)
def test_eval_command_skips_the_rgb_pass_for_checkpoints_without_rgb(tmp_path, config, flags):
    bench = _bench(tmp_path)
    run = plan_runs(bench.cfg)[0]
    cmd = bench.eval_command(run, _checkpoint(tmp_path, config), tmp_path / "eval", 2)
    assert _observe_flags(cmd) == flags
    if flags:  # among the env flags, before the protocol's eval_args
        assert cmd.index("--env.task=drawer-open-v3") < cmd.index(flags[0]) < cmd.index("--eval.n_episodes=2")


def test_a_protocols_own_flag_wins(tmp_path):
    ckpt = _checkpoint(tmp_path, FDP_XYZ)
    for kw, expected in (
        ({"eval_args": ["--env.observe_rgb=true"]}, ["--env.observe_rgb=true"]),
        ({"env_args": ["--env.observe_rgb=true"]}, ["--env.observe_rgb=true"]),
        ({"env_args": ["--env.observe_rgb", "true"]}, ["--env.observe_rgb"]),
        ({"eval_args": ["--env.observe_rgb=false"]}, ["--env.observe_rgb=false"]),
    ):
        bench = _bench(tmp_path, **kw)
        cmd = bench.eval_command(plan_runs(bench.cfg)[0], ckpt, tmp_path / "eval", 2)
        assert _observe_flags(cmd) == expected, kw


def test_no_flag_without_a_readable_config_or_for_envs_without_the_option(tmp_path):
    bench = _bench(tmp_path)
    run = plan_runs(bench.cfg)[0]
    assert _observe_flags(bench.eval_command(run, tmp_path / "missing", tmp_path / "eval", 2)) == []
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    assert _observe_flags(bench.eval_command(run, broken, tmp_path / "eval", 2)) == []
    run.env = "pusht"  # LeRobot's own envs have no such option
    assert _observe_flags(bench.eval_command(run, _checkpoint(tmp_path, FDP_XYZ), tmp_path / "eval", 2)) == []
