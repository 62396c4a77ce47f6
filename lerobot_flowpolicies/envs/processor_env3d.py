"""Env-side processor: turns our envs' raw 3D observations into the policy-side keys (docs/usage.md)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry

from lerobot_flowpolicies.integration.keys import DEPTH_UNIT_SCALE, depth_key, env_observation_depth_key


@dataclass
@ProcessorStepRegistry.register(name="flowpolicies_env_3d")
class Env3DObservationStep(ObservationProcessorStep):
    """`observation.depth.<cam>` (B, H, W, 1) metres -> `observation.images.<cam>_depth` (B, 1, H, W).

    The depth is emitted in ``depth_unit`` so that eval observations match what a LeRobotDataset
    returns for training (``--dataset.depth_output_unit``, millimetres by default).
    """

    cameras: list[str] = field(default_factory=list)
    depth_unit: str = "mm"

    def __post_init__(self):
        if self.depth_unit not in DEPTH_UNIT_SCALE:
            raise ValueError(f"depth_unit must be one of {sorted(DEPTH_UNIT_SCALE)}, got {self.depth_unit!r}")

    def observation(self, observation):
        out = dict(observation)
        for cam in self.cameras:
            raw_key = env_observation_depth_key(cam)
            if raw_key not in out:
                raise KeyError(
                    f"env observation lacks {raw_key!r} (depth for camera {cam!r}); keys: {sorted(out)}"
                )
            depth = torch.as_tensor(out.pop(raw_key)).float()
            if depth.dim() == 3:  # unbatched (H, W, 1)
                depth = depth[None]
            out[depth_key(cam)] = depth.permute(0, 3, 1, 2).contiguous() / DEPTH_UNIT_SCALE[self.depth_unit]
        return out

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]):
        return features

    def get_config(self):
        return {"cameras": list(self.cameras), "depth_unit": self.depth_unit}
