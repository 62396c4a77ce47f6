"""`flowpolicies-policy-server`: LeRobot's async-inference policy server, serving 3dfdp, 3dfa and h3dp too.

It runs LeRobot's own `serve` and `PolicyServer` (same flags: --host, --port, --fps,
--inference_latency, --obs_queue_timeout) after its patch (`install_policy_server_patch` below;
FLOWPOLICIES_DISABLE_POLICY_SERVER_PATCH=1 runs the stock server) has added our types to the server's
list and made `serve` build `FlowPolicyServer`. Its overrides call LeRobot's methods and act only
for our types (nothing changes for act, diffusion, ...), where:

- policy instructions: the checkpoint and the robot's features are checked before loading, and a
  misfit is answered with a gRPC error naming the key, what is expected and what was found;
- observations: checked against the robot's features (same), and kept for the observation history;
- chunks: depth goes to the checkpoint's preprocessor as float, the history of the previous
  `n_obs_steps - 1` timesteps is stacked as the policy was trained (see deploy/chunks.py); optionally
  seeded (--inference_seed) and temporally ensembled (--temporal_ensemble_coeff, 3dfa);
- an error while predicting goes back to the client as the status of its GetActions call (LeRobot
  logs it and answers an empty message, so the robot would just wait).

See docs/deployment.md for the commands and what the options mean.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import pickle  # nosec: LeRobot's wire format
import threading
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import torch
from lerobot.async_inference import policy_server as lerobot_server
from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig
from lerobot.transport import services_pb2  # type: ignore

from lerobot_flowpolicies.deploy.chunks import ObservationHistory, TimestepEnsembler
from lerobot_flowpolicies.deploy.robot_io import (
    FLOW_POLICY_TYPES,
    RobotInputError,
    check_robot_observation,
    depth_for_checkpoint,
    served_robot_features,
)
from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import ACTION_PER_ARM

log = logging.getLogger("flowpolicies_policy_server")


@dataclass
class FlowPolicyServerConfig(PolicyServerConfig):
    """LeRobot's PolicyServerConfig plus three options for our policies."""

    # Robot keys -> checkpoint keys, for clients that send none (LeRobot's robot_client never does),
    # e.g. '{"observation.state": "observation.ee_pose"}' for a 3dfa checkpoint on a robot whose
    # floats are its end-effector pose.
    rename_map: dict[str, str] = field(default_factory=dict)
    # Seed torch before every chunk, so a chunk depends only on its observations (reproducible runs,
    # comparing against offline inference). None: the sampling noise runs on.
    inference_seed: int | None = None
    # 3dfa end-effector checkpoints: ACT temporal ensembling across the chunks sent to a client, by
    # absolute timestep (weights exp(-coeff * i), i = 0 the oldest). Pair with the client's
    # --aggregate_fn_name=latest_only, or its own blending averages the averages. None: off.
    temporal_ensemble_coeff: float | None = None

    def __post_init__(self):
        super().__post_init__()
        coeff = self.temporal_ensemble_coeff
        if coeff is not None and not (math.isfinite(coeff) and coeff >= 0):
            raise ValueError(
                f"temporal_ensemble_coeff must be a finite number >= 0 or null (off), got {coeff}"
            )


class CheckpointError(ValueError):
    """The checkpoint a client names cannot be served (missing, other type, options that do not apply)."""

    def __init__(self, message: str, code: grpc.StatusCode = grpc.StatusCode.INVALID_ARGUMENT):
        super().__init__(message)
        self.code = code


def _abort(context, code: grpc.StatusCode, message: str):
    log.error("%s: %s", code.name, message)
    context.abort(code, message)  # raises: gRPC ends the call with this status


class FlowPolicyServer(lerobot_server.PolicyServer):
    """LeRobot's PolicyServer; the overrides below call it and change only what our types need."""

    def __init__(self, config: PolicyServerConfig):
        super().__init__(config)
        self._history: ObservationHistory | None = None
        self._ensembler: TimestepEnsembler | None = None
        self._history_keys: tuple[str, ...] | None = None
        self._rename_map: dict[str, str] = {}
        self._current = None  # the observation of the chunk being predicted (depth as float)
        self._failure = threading.local()  # an error of _predict_action_chunk, for GetActions' status

    def _serving_ours(self) -> bool:
        return self.policy is not None and self.policy_type in FLOW_POLICY_TYPES

    @property
    def policy_image_features(self):
        """Keyed by the robot's names: LeRobot's server looks frames up before the preprocessor renames."""
        features = super().policy_image_features
        if not self._serving_ours() or not self._rename_map:
            return features
        robot_key = {target: source for source, target in self._rename_map.items()}
        return {robot_key.get(k, k): v for k, v in features.items()}

    def _reset_server(self) -> None:
        super()._reset_server()
        for state in (self._history, self._ensembler):
            if state is not None:
                state.reset()

    def _unload(self) -> None:
        """A failed setup must not leave the previous client's policy serving the next observations."""
        self.policy = self.preprocessor = self.postprocessor = None
        self.policy_type = self.lerobot_features = None
        self._history = self._ensembler = self._history_keys = None
        self._rename_map = {}

    # -- policy instructions -----------------------------------------------------------------
    def SendPolicyInstructions(self, request, context):  # noqa: N802
        try:
            specs = pickle.loads(request.data)  # nosec: LeRobot's wire format
        except Exception:  # noqa: BLE001  (LeRobot's own call below reports it)
            specs = None
        ours = isinstance(specs, RemotePolicyConfig) and specs.policy_type in FLOW_POLICY_TYPES
        if not ours or not self.running:
            return super().SendPolicyInstructions(request, context)
        self._unload()
        try:
            specs = self._checked_instructions(specs)
        except ValueError as e:  # CheckpointError, RobotInputError, a config that cannot resolve
            _abort(context, getattr(e, "code", grpc.StatusCode.INVALID_ARGUMENT), str(e))
        failure = None
        setup = services_pb2.PolicySetup(data=pickle.dumps(specs))
        try:
            result = super().SendPolicyInstructions(setup, context)
        except Exception as e:  # noqa: BLE001
            failure = (
                f"could not load the {specs.policy_type} checkpoint "
                f"{specs.pretrained_name_or_path!r}: {type(e).__name__}: {e}"
            )
        if failure is not None:
            self._unload()
            _abort(context, grpc.StatusCode.INVALID_ARGUMENT, failure)
        self._prepare_serving(specs)
        return result

    def _checked_instructions(self, specs: RemotePolicyConfig) -> RemotePolicyConfig:
        """The instructions to load, with the server's rename map filled in and only the features used."""
        cfg = _checkpoint_config(specs.policy_type, specs.pretrained_name_or_path)
        if not isinstance(specs.lerobot_features, dict):
            raise RobotInputError(
                f"lerobot_features: expected the robot's features as a dict (hw_to_dataset_features), "
                f"found {type(specs.lerobot_features).__name__}"
            )
        if not isinstance(specs.actions_per_chunk, int) or specs.actions_per_chunk < 1:
            raise RobotInputError(
                f"actions_per_chunk: expected an integer >= 1, found {specs.actions_per_chunk!r}"
            )
        coeff = getattr(self.config, "temporal_ensemble_coeff", None)
        if coeff is not None and (specs.policy_type != "3dfa" or cfg.resolved_action_mode() == "delta_xyz"):
            what = "3dfa delta_xyz" if specs.policy_type == "3dfa" else specs.policy_type
            raise CheckpointError(
                f"--temporal_ensemble_coeff={coeff}: expected a 3dfa checkpoint with end-effector pose "
                f"actions (ee_quat / ee_6d), found a {what} checkpoint ({specs.pretrained_name_or_path}); "
                "restart the server without it",
                grpc.StatusCode.FAILED_PRECONDITION,
            )
        rename = dict(specs.rename_map or getattr(self.config, "rename_map", None) or {})
        features = served_robot_features(
            specs.policy_type, cfg.input_features, specs.lerobot_features, rename
        )
        return dataclasses.replace(specs, lerobot_features=features, rename_map=rename)

    def _prepare_serving(self, specs: RemotePolicyConfig) -> None:
        cfg = self.policy.config
        self._rename_map = dict(specs.rename_map)
        self._history = ObservationHistory(cfg.n_obs_steps)
        self._history_keys = getattr(cfg, "observation_history_keys", None)
        coeff = getattr(self.config, "temporal_ensemble_coeff", None)
        if coeff is not None:
            mode = self.policy.model.mode
            self._ensembler = TimestepEnsembler(coeff, ACTION_PER_ARM[mode], quaternions=mode == "ee_quat")
        for option in ("temporal_ensemble_coeff", "action_smoothing"):
            if getattr(cfg, option, None) is not None:
                log.warning(
                    "the checkpoint sets %s=%s, which select_action applies; the server predicts whole "
                    "chunks and does not (ensembling: --temporal_ensemble_coeff; docs/deployment.md)",
                    option,
                    getattr(cfg, option),
                )

    # -- observations ------------------------------------------------------------------------
    def SendObservations(self, request_iterator, context):  # noqa: N802
        try:
            return super().SendObservations(request_iterator, context)
        except RobotInputError as e:
            message = str(e)
        _abort(context, grpc.StatusCode.INVALID_ARGUMENT, message)

    def _enqueue_observation(self, obs) -> bool:
        if self.policy is None:
            raise RobotInputError(
                "no policy is loaded: send the policy instructions first (the last ones failed, or none "
                "were sent)"
            )
        if self._serving_ours():
            check_robot_observation(obs.get_observation(), self.lerobot_features)
            self._history.record(obs)  # before LeRobot's filter: a skipped observation is still history
        return super()._enqueue_observation(obs)

    # -- chunks ------------------------------------------------------------------------------
    def GetActions(self, request, context):  # noqa: N802
        self._failure.error = None
        actions = super().GetActions(request, context)
        error = self._failure.error
        if error is not None:
            exception, message = error
            bad_input = isinstance(exception, (ValueError, KeyError))  # what the preprocessors raise
            code = grpc.StatusCode.INVALID_ARGUMENT if bad_input else grpc.StatusCode.INTERNAL
            _abort(context, code, message)
        return actions

    def _model_ready(self, timed_observation):
        raw = depth_for_checkpoint(
            timed_observation.get_observation(), self.lerobot_features, self.policy.config.depth_unit
        )
        return dataclasses.replace(timed_observation, observation=raw)

    def _predict_action_chunk(self, observation_t):
        if not self._serving_ours():
            return super()._predict_action_chunk(observation_t)
        try:
            seed = getattr(self.config, "inference_seed", None)
            if seed is not None:
                torch.manual_seed(seed)
            self._current = self._model_ready(observation_t)
            chunk = super()._predict_action_chunk(self._current)
            return chunk if self._ensembler is None else self._ensembler(chunk)
        except Exception as e:
            message = (
                f"observation #{observation_t.get_timestep()} could not be served by the "
                f"{self.policy_type} checkpoint: {type(e).__name__}: {e}"
            )
            self._failure.error = (e, message)
            raise

    def _get_action_chunk(self, observation: dict[str, torch.Tensor]) -> torch.Tensor:
        if self._serving_ours() and self.policy.config.n_obs_steps > 1:
            observation = self._with_history(observation)
        return super()._get_action_chunk(observation)

    def _with_history(self, observation: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The preprocessed current frame with the history keys stacked (B, n_obs_steps, ...) over time."""
        processed: dict[int, dict] = {id(self._current): observation}
        frames = []
        for timed in self._history.previous(self._current):
            if id(timed) not in processed:
                raw = self._model_ready(timed).get_observation()
                frame = lerobot_server.raw_observation_to_observation(
                    raw, self.lerobot_features, self.policy_image_features
                )
                processed[id(timed)] = self.preprocessor(frame)
            frames.append(processed[id(timed)])
        frames.append(observation)
        names = self._history_keys or [
            k for k, v in observation.items() if k.startswith("observation.") and isinstance(v, torch.Tensor)
        ]
        stacked = dict(observation)
        for k in names:
            stacked[k] = torch.stack([f[k] for f in frames], dim=1)
        return stacked


def _checkpoint_config(policy_type: str, path: str):
    """The checkpoint's config, or a CheckpointError saying what is missing where."""
    from lerobot.configs.policies import PreTrainedConfig

    local = Path(path)
    if local.is_file():
        raise CheckpointError(
            f"checkpoint {path!r}: expected a checkpoint directory (config.json, model.safetensors, "
            "policy_preprocessor.json), found a file",
            grpc.StatusCode.NOT_FOUND,
        )
    try:
        cfg = PreTrainedConfig.from_pretrained(path)
    except Exception as e:  # noqa: BLE001  (missing, offline Hub, unreadable config.json)
        where = (
            "the directory exists but its config.json could not be read"
            if local.is_dir()
            else "no such directory on the server (the path is the server's, not the robot's), and not "
            "loadable as a Hub repo id"
        )
        raise CheckpointError(
            f"checkpoint {path!r} not found: expected a checkpoint directory with config.json; {where} "
            f"({type(e).__name__}: {e})",
            grpc.StatusCode.NOT_FOUND,
        ) from e
    if cfg.type != policy_type:
        raise CheckpointError(
            f"checkpoint {path!r}: the client asked for policy_type={policy_type!r}, found a {cfg.type!r} "
            "checkpoint (config.json 'type')"
        )
    return cfg


# --- the patch: LeRobot's policy server, serving our types too ------------------------------------
# LeRobot 0.6.1's policy server refuses every policy type outside `async_inference.constants.
# SUPPORTED_POLICIES`, and, unlike its robot_client, never loads plugins. The patch adds our types to
# that list (the server reads it on every SendPolicyInstructions) and has `policy_server.serve` build
# `FlowPolicyServer`, whose overrides call LeRobot's methods and act for our types only (robot inputs
# checked, observation history, errors sent back to the client). Installed by `main` (the
# `flowpolicies-policy-server` console script), not on plugin import: it needs gRPC.
def install_policy_server_patch() -> bool:
    """Idempotent; returns whether the patch is active.

    FLOWPOLICIES_DISABLE_POLICY_SERVER_PATCH=1 keeps LeRobot's server as it is (it refuses our types).
    """
    if os.environ.get("FLOWPOLICIES_DISABLE_POLICY_SERVER_PATCH") == "1":
        return False
    from lerobot.async_inference import constants

    for policy_type in FLOW_POLICY_TYPES:
        if policy_type not in constants.SUPPORTED_POLICIES:  # the very list policy_server imported
            constants.SUPPORTED_POLICIES.append(policy_type)
    lerobot_server.PolicyServer = FlowPolicyServer
    return True


def main() -> None:
    import draccus
    from lerobot.utils.import_utils import register_third_party_plugins

    # Our policy types and processor steps are registered: importing this module ran the package's
    # registration (lerobot_flowpolicies/__init__.py).
    register_third_party_plugins()  # as LeRobot's robot_client does: other plugins' policies too
    if not install_policy_server_patch():
        log.warning(
            "FLOWPOLICIES_DISABLE_POLICY_SERVER_PATCH=1: running LeRobot's stock policy server, "
            "which refuses %s",
            ", ".join(FLOW_POLICY_TYPES),
        )
    cfg = draccus.parse(FlowPolicyServerConfig)
    lerobot_server.serve.__wrapped__(cfg)  # LeRobot's serve itself (the draccus wrapper parses its own class)


if __name__ == "__main__":
    main()
