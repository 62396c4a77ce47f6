"""`lerobot-train --resume=true` continues a run exactly: the resumed steps' losses and weights are the
uninterrupted run's, bit for bit, for all three policies.

Two things broke that before, both checked fast here and end to end below: LeRobot re-seeding the
random stream one draw off (fixed by `install_resume_rng_patch`), and 3dfdp's point cloud being
min-max scaled by the normalizer that lerobot-train rebuilds on resume (fixed by typing it ENV).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

import lerobot_flowpolicies  # noqa: F401  (registers the policies and installs the patches)
from lerobot_flowpolicies.integration.keys import (
    OBS_POINT_CLOUD,
    OBS_STATE,
    depth_key,
    extrinsics_key,
    intrinsics_key,
)
from tests.conftest import run_cli
from tests.production.record_train import read_step_log

RECORDER = Path(__file__).with_name("record_train.py")
POLICIES = ["3dfdp", "3dfa", "h3dp"]


def recorded_train(args: list[str], log_base: Path, env: dict | None = None) -> dict[int, dict]:
    """Run lerobot-train (through the step recorder) and return {step: {"loss", "state_sha256", ...}}."""
    run_cli(
        ["python", str(RECORDER), *args],
        timeout=600,
        env={"FLOWPOLICIES_STEP_LOG": str(log_base), **(env or {})},
    )
    return read_step_log(log_base)


# ---------------------------------------------------------------------------------------------
# fast: the two mechanisms
# ---------------------------------------------------------------------------------------------
def test_first_batch_after_a_resume_does_not_shift_the_random_stream(tmp_path):
    from lerobot.common import train_utils
    from lerobot.utils import utils
    from lerobot.utils.random_utils import save_rng_state

    from lerobot_flowpolicies.integration.lerobot_patches import install_resume_rng_patch

    assert install_resume_rng_patch()
    loader = torch.utils.data.DataLoader(list(range(6)), batch_size=2)
    torch.manual_seed(0)
    save_rng_state(tmp_path)  # what a checkpoint stores after its step
    expected = torch.rand(3)  # what the uninterrupted run draws next

    # Not resuming, `cycle` is LeRobot's: the loader's first batch draws its base seed from the global RNG.
    torch.manual_seed(0)
    batches = utils.cycle(loader)
    assert next(batches).tolist() == [0, 1]
    assert not torch.equal(torch.rand(3), expected)

    # Resuming: whatever drew numbers between loading the state and the first batch is undone, once.
    torch.manual_seed(123)
    train_utils.load_rng_state(tmp_path)
    torch.rand(7)
    batches = utils.cycle(loader)
    assert next(batches).tolist() == [0, 1]
    assert torch.equal(torch.rand(3), expected)
    state = torch.get_rng_state()
    assert next(batches).tolist() == [2, 3]
    assert torch.equal(torch.get_rng_state(), state)  # later batches leave the stream alone


@pytest.mark.parametrize("from_depth", [False, True])
def test_3dfdp_metric_inputs_stay_metric_in_the_normalizer_lerobot_rebuilds_on_resume(tmp_path, from_depth):
    """lerobot-train overrides the saved normalizer with all input features and normalization_mapping."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.processor.converters import batch_to_transition, transition_to_batch

    from lerobot_flowpolicies.policies.flow_diffusion.configuration_flow_diffusion import (
        FlowDiffusion3DConfig,
    )
    from lerobot_flowpolicies.policies.flow_diffusion.processor_flow_diffusion import (
        make_3dfdp_pre_post_processors,
    )

    cam = "corner2"
    # as make_policy types them from a dataset: every non-image observation is STATE
    feats = {OBS_STATE: PolicyFeature(FeatureType.STATE, (4,))}
    if from_depth:
        feats |= {
            depth_key(cam): PolicyFeature(FeatureType.VISUAL, (1, 8, 8)),
            intrinsics_key(cam): PolicyFeature(FeatureType.STATE, (3, 3)),
            extrinsics_key(cam): PolicyFeature(FeatureType.STATE, (4, 4)),
        }
    else:
        feats[OBS_POINT_CLOUD] = PolicyFeature(FeatureType.STATE, (64, 6))
    cfg = FlowDiffusion3DConfig(
        device="cpu",
        push_to_hub=False,
        input_features=feats,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )
    cfg.validate_features()
    for key, ft in cfg.input_features.items():
        expected = (
            FeatureType.STATE
            if key == OBS_STATE
            else (FeatureType.VISUAL if key == depth_key(cam) else FeatureType.ENV)
        )
        assert ft.type is expected, key

    def span(shape, lo, hi):
        return {"min": torch.full(shape, lo), "max": torch.full(shape, hi)}

    stats = {
        OBS_STATE: span((4,), -2.0, 2.0),
        "action": span((4,), -1.0, 1.0),
        OBS_POINT_CLOUD: span((6,), 0.0, 0.1),
        intrinsics_key(cam): span((3,), 0.0, 10.0),
        extrinsics_key(cam): span((4,), -3.0, 3.0),
    }
    pre, post = make_3dfdp_pre_post_processors(cfg, dataset_stats=stats)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    # lerobot_train.py's preprocessor_overrides when resuming (stats come from the checkpoint)
    overrides = {
        "device_processor": {"device": "cpu"},
        "normalizer_processor": {
            "features": {**cfg.input_features, **cfg.output_features},
            "norm_map": cfg.normalization_mapping,
        },
        "rename_observations_processor": {"rename_map": {}},
    }
    resumed, _ = make_pre_post_processors(
        cfg, pretrained_path=str(tmp_path), preprocessor_overrides=overrides
    )
    normalizer = next(s for s in resumed.steps if type(s).__name__ == "NormalizerProcessorStep")
    batch = {OBS_STATE: torch.full((1, 4), 1.0), "action": torch.zeros(1, 4)}
    metric = {
        OBS_POINT_CLOUD: torch.rand(1, 64, 6),
        intrinsics_key(cam): torch.rand(1, 3, 3),
        extrinsics_key(cam): torch.rand(1, 4, 4),
    }
    out = transition_to_batch(normalizer(batch_to_transition({**batch, **metric})))
    assert torch.allclose(out[OBS_STATE], torch.full((1, 4), 0.5))  # min-max [-2, 2] -> [-1, 1]
    for key, value in metric.items():
        assert torch.equal(out[key], value), f"{key} was normalized"


# ---------------------------------------------------------------------------------------------
# slow: the real lerobot-train, interrupted and resumed
# ---------------------------------------------------------------------------------------------
def resume_args(straight_dir: Path, out: Path) -> list[str]:
    config = straight_dir / "checkpoints" / "000002" / "pretrained_model" / "train_config.json"
    # the straight run pushed to a captured Hub (tiny_training); the resumed one only trains
    return [f"--config_path={config}", "--resume=true", f"--output_dir={out}", "--policy.push_to_hub=false"]


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", POLICIES)
def test_resumed_run_continues_the_uninterrupted_run_exactly(policy_type, tiny_training, tmp_path):
    """The session's 4-step run (tiny_training, checkpointed at 2 and 4) against steps 3-4 resumed from 2."""
    run = tiny_training(policy_type)
    straight_dir, straight = run.output_dir, run.steps
    resumed = recorded_train(resume_args(straight_dir, tmp_path / "resumed"), tmp_path / "steps")
    assert sorted(resumed) == [3, 4]
    for step in (3, 4):
        assert resumed[step]["loss"] == pytest.approx(straight[step]["loss"], rel=1e-6, abs=0), step
        # every parameter and buffer (EMA copy, step counters, codebook use) equal, bit for bit
        assert resumed[step]["state_sha256"] == straight[step]["state_sha256"], step
    last = Path("checkpoints") / "000004" / "pretrained_model"
    assert (tmp_path / "resumed" / last / "model.safetensors").read_bytes() == (
        straight_dir / last / "model.safetensors"
    ).read_bytes()
    cfg = json.loads((tmp_path / "resumed" / last / "train_config.json").read_text())
    assert cfg["resume"] is True and cfg["steps"] == 4


@pytest.mark.slow
def test_without_the_rng_fix_the_resumed_run_drifts(tiny_training, tmp_path):
    """Shows the patch is what makes resume exact (if LeRobot fixes this upstream, drop the patch)."""
    run = tiny_training("h3dp")
    straight_dir, straight = run.output_dir, run.steps
    resumed = recorded_train(
        resume_args(straight_dir, tmp_path / "resumed"),
        tmp_path / "steps",
        env={"FLOWPOLICIES_DISABLE_RESUME_RNG_PATCH": "1"},
    )
    assert resumed[3]["loss"] != straight[3]["loss"]
    assert resumed[3]["state_sha256"] != straight[3]["state_sha256"]
