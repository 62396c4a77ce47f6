"""`--policy.type=3dfa`: 3D FlowMatch Actor (Gkanatsios et al., 2025, arXiv 2508.11002).

Light to import: no torchvision, diffusers or simulator here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig

from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.integration.config_presets import SharedPolicyPresets, policy_defaults
from lerobot_flowpolicies.spatial.calibration import resolve_fixed_calibration

ACTION_MODES = ("auto", "delta_xyz", "ee_quat", "ee_6d")
EE_POSE_PER_ARM = 8  # xyz (3) + quaternion wxyz (4) + gripper opening (1)
ACTION_PER_ARM = {"ee_quat": 8, "ee_6d": 10}
RELATIVE_POSITION_MODES = ("offsets", "deltas")


class FlowMatchActorInputError(ValueError):
    """A dataset/env whose inputs or actions 3DFA cannot use, with what was expected and found."""


@PreTrainedConfig.register_subclass("3dfa")
@dataclass
# The authors' optimiser (AdamW, constant LR, clip 10) and EMA (their optional --use_ema, off in all their
# scripts, warm-up power 2/3); the other shared fields (integration/config_presets.py) keep their defaults.
@policy_defaults(
    optimizer_betas=(0.9, 0.95),
    optimizer_weight_decay=1e-10,
    scheduler_name=None,
    use_ema=False,
    ema_power=2 / 3,
)
class FlowMatchActor3DConfig(SharedPolicyPresets, PreTrainedConfig):
    """3D FlowMatch Actor: flow matching over end-effector trajectories with a 3D-rotary transformer.

    Inputs (per camera ``<cam>``): ``observation.images.<cam>`` RGB, ``observation.images.<cam>_depth``
    (in ``depth_unit``, converted to metres by the preprocessor), ``observation.intrinsics.<cam>`` and
    ``observation.extrinsics.<cam>`` (world-from-camera, OpenCV) unless ``calibration_file`` gives a fixed
    calibration; ``observation.ee_pose`` (8 per arm: xyz, quaternion wxyz, gripper) for the last
    ``n_obs_steps`` (nhist, 3 in the paper) steps. ``observation.state`` is not used.

    Actions (``action_mode``; "auto" infers it from the action and ee-pose sizes):
      - ``ee_quat``: absolute end-effector pose per arm [xyz, quaternion wxyz, gripper] (ALOHA
        ``control="ee"``, 16-D bimanual). Rotations become 6D inside; outputs go back to quaternions.
      - ``ee_6d``: the same with the 6D rotation (first two matrix columns) instead of the quaternion.
      - ``delta_xyz``: Meta-World's 4-D action [dx, dy, dz, grip effort], the hand moving by
        ``delta_action_scale`` metres per unit. As in the authors' "relative" mode the model denoises the
        normalised deltas, and the trajectory tokens sit at the 3D points the deltas reach when integrated
        from the current end-effector position. These actions carry no rotation (Meta-World keeps the hand
        orientation fixed), so the rotation input, head and loss are dropped.
      With ``relative_positions`` the ``ee_*`` positions are denoised relative to each arm's current
      end-effector position instead of as world points, so the target only moves with the scene relative to
      the gripper, which is what the 3D relative attention sees. ``relative_position_mode`` says how:
        - "offsets" (ours): each step's offset p_t - p_now from the current position, normalised by
          ``relative_position_range`` metres (its ALOHA TransferCube run against world positions:
          docs/notes.md).
        - "deltas" (the authors' relative trajectories): per-step deltas p_t - p_{t-1} with p_{-1} =
          p_now, normalised by ``relative_delta_range`` metres per step; the chunk is their cumulative sum
          from the current position. The authors also make rotations relative (q_t q_{t-1}^-1); here
          rotations stay absolute in both modes.
      The dataset stats hold absolute positions, so both ranges are fixed boxes (the authors take the deltas'
      min/max over the training set); tokens and outputs are still placed at the world points.
      Joint-space actions (e.g. ALOHA's 14-D joints) are rejected: 3DFA attends in 3D from where the
      end-effector is going, so it needs end-effector trajectories (record ALOHA with ``control="ee"``).

    Gripper: predicted as a logit trained with BCE against the gripper value mapped from
    ``gripper_range`` to [0, 1] (soft targets, so continuous values are reproduced: Meta-World's effort in
    [-1, 1], ALOHA's opening in [0, 1]); the output is the sigmoid mapped back to ``gripper_range``.

    Normalisation: LeRobot's normaliser is identity for every feature (geometry must stay metric; RGB is
    normalised inside the backbone with its own statistics). Positions are normalised to [-1, 1] inside the
    model from the dataset's action min/max widened by ``workspace_margin`` metres (delta mode: widened by
    ``delta_margin_fraction`` of the range), stored as a buffer in the checkpoint; rotary encodings use
    unnormalised metres.

    Paper defaults kept here: width 120, 8 heads, 2 cross-attention + 4 self-attention layers (plus 2
    self-attention layers in each of the position and rotation heads, as in the authors' code), nhist 3,
    stride-8 feature pyramid level, density-biased sampling of 1/4 of the scene tokens (8 neighbours),
    rectified flow with logit-normal(0, 1.5) times and 5 Euler steps, loss 30 L1(pos) + 10 L1(rot) +
    BCE(gripper), AdamW lr 1e-4 betas (0.9, 0.95) weight decay 1e-10, grad clip 10, constant LR
    (``scheduler_name`` null). The paper trains 300k iterations at batch 256 (``--steps=300000
    --batch_size=256``) with frozen CLIP RN50 (``backbone=clip_rn50`` + a local ``RN50.pt`` +
    ``freeze_backbone=true``); CLIP weights are never downloaded, so the default backbone is a ResNet-50
    trained from scratch. See configs/policies/3dfa_cpu.json for a CPU-size preset; besides its sizes (a
    truncated ResNet-18 from scratch with GroupNorm) it departs from the paper in ``proprio_use_pose=true``
    and in ``augment_zoom_range=null`` (no augmentation), both kept because every 3dfa_cpu row was trained so.

    Not implemented: the keypose mode of the paper's PerAct2 / RLBench setting (predict the next keypose,
    found in the demos by a velocity / gripper-change heuristic, and let a motion planner reach it). It does
    not fit ``aloha_3d``'s end-effector control, which executes one mocap target per 20 ms step with no
    planner: a target a keypose away would make the welded arm jump, so keyposes would need an interpolating
    controller in the env, a keypose label column in the recorder and an eval loop where one prediction
    spans a variable number of env steps (LeRobot's lerobot-eval queries the policy every step). The dense
    trajectory mode here is the authors' own setting for their real ALOHA.

    Choices where the paper is silent or where LeRobot differs (documented deviations):
      - Rotary pairs are laid out per head so each head is exactly relative (see nn/rotary3d.py).
      - The flow time t in [0, 1] is embedded as a float at training and inference (the authors' sampler
        casts it to an integer at inference).
      - Scene tokens whose depth is missing, or outside ``scene_bounds_*`` when set, are masked out of
        attention and sampling.
      - ``proprio_use_pose`` (off by default = the authors' design, where proprio queries carry position only
        through the rotary encoding) adds a linear embedding of each history pose's 6D rotation + gripper
        (a departure; on in 3dfa_cpu and the presets that extend it).
      - Language (``use_language``, multi-task training on the frame's ``task`` string): the authors' two
        paths are kept, the scene tokens attending to the instruction tokens (``num_vis_instr_attn_layers``,
        before density sampling) and the trajectory tokens attending to them (one layer, before their scene
        cross-attention), but the token features come from a from-scratch encoder (language.py: CRC-32
        hashed words into ``text_vocab_size`` buckets, learned embeddings + positions, ``num_text_layers``
        transformer layers, at most ``max_instruction_tokens`` tokens) instead of the authors' frozen CLIP
        text model: no CLIP text weights are ever downloaded and this package does not depend on
        ``transformers``, so the CLIP path is not implemented. The paper conditions on language; the
        default stays off (every 3dfa row so far is single-task) until the running breadth rows are done,
        then flips to on, with the frozen presets pinning false.
      - Sampled positions (delta mode: deltas) are clamped to the normalised [-1, 1] box, i.e. the
        demonstrated range plus the margin (``clamp_to_workspace``); the authors do not clamp.
      - LeRobot gives every ``observation.*`` key the same history; ``observation_history_keys`` narrows it to
        the end-effector pose (the plugin's patch of ``resolve_delta_timestamps``, integration/lerobot_patches.py), so
        training reads one RGB-D frame per camera, the one that is encoded, as at inference.
      - Augmentation zooms each camera's RGB-D about its centre and changes its intrinsics with it
        (``augment_zoom_range``, the authors' random affine scale 0.75-1.25 with p 0.8), so a token's 3D point
        is the one its depth and the new intrinsics give; the authors warp an RGB + point map instead, and
        also apply a resized crop with p 0.1 (scale 0.95-1.05), left out here. Depth is resampled nearest
        and the border a zoomed-out view adds has no depth, so its tokens are masked (the authors reflect it).
    """

    # Observation history (nhist) and action chunking.
    n_obs_steps: int = 3
    horizon: int = 16
    n_action_steps: int = 8
    drop_n_last_frames: int | None = None  # None -> horizon - n_action_steps

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # Inputs.
    cameras: list[str] = field(default_factory=list)  # empty: every camera with RGB + depth in the features
    depth_unit: str = "mm"  # unit of observation.images.<cam>_depth (LeRobot's --dataset.depth_output_unit)
    calibration_file: str | None = None  # fixed calibration for datasets without per-frame calibration
    # The file's content, filled from calibration_file at construction and saved in config.json, so the
    # checkpoint loads where the file is absent (a robot computer); or set it directly (same JSON layout).
    calibration: dict | None = None
    resize_shape: list[int] | None = None  # resize RGB to (H, W) before the backbone; None keeps it
    scene_bounds_min: list[float] | None = None  # optional workspace crop of scene tokens (metres)
    scene_bounds_max: list[float] | None = None

    # Actions.
    action_mode: str = "auto"
    delta_action_scale: float = 0.01  # metres per delta-action unit (Meta-World mocap)
    gripper_range: list[float] | None = None  # None: [-1, 1] for delta_xyz, [0, 1] for ee_*
    workspace_margin: float = 0.04  # metres added to the action position min/max
    clamp_to_workspace: bool = True  # clamp sampled positions (deltas) to that normalised [-1, 1] box
    delta_margin_fraction: float = 0.05
    relative_positions: bool = False  # ee_* modes: denoise positions relative to the current end-effector
    relative_position_mode: str = "offsets"  # "offsets" (p_t - p_now, ours) or "deltas" (the authors' cumsum)
    relative_position_range: float = (
        0.15  # offsets: metres mapped to +-1 (ALOHA's 16-step chunks move <= 0.12 m)
    )
    # deltas: metres per step mapped to +-1. The scripted TransferCube steps move <= ~8 mm; the first delta
    # also holds the gap between the executed pose and the next target (tracking lag, a DART offset).
    relative_delta_range: float = 0.03
    # Low-pass on the executed end-effector positions (ee_* modes; not in the paper, None = off): each step
    # moves this fraction of the way from the last executed target to the predicted one, across chunk
    # boundaries. Why: on ALOHA TransferCube the predicted targets scatter from step to step and shake the
    # cube loose (docs/notes.md).
    action_smoothing: float | None = None
    # ACT's temporal ensembling (ee_* modes; not in the paper, None = off), re-planning every n_action_steps:
    # each executed step averages every chunk that predicted it, weights exp(-coeff * i), i = 0 the oldest.
    temporal_ensemble_coeff: float | None = None

    # Scene encoder.
    backbone: str = "resnet50"  # resnet18/34/50/101 or clip_rn50
    pretrained_backbone_weights: str | None = None  # None: from scratch (never a download)
    freeze_backbone: bool = False
    backbone_num_stages: int = 4  # ResNet stages kept (2 is enough for stride 8: a truncated CPU model)
    feature_stride: int = 8
    use_group_norm: bool = False
    scene_sampling: str = "density"  # "density" (keep the sparsest 1/factor in feature space) or "fps"
    scene_sampling_factor: int = 4
    density_knn: int = 8
    # Training-time augmentation: each camera's RGB-D is zoomed about its centre by a factor drawn from
    # this range, with probability augment_prob, its intrinsics changing with it (spatial/geometry.py
    # zoom_rgbd). null turns it off.
    augment_zoom_range: list[float] | None = field(default_factory=lambda: [0.75, 1.25])
    augment_prob: float = 0.8

    # Denoising transformer.
    embedding_dim: int = 120
    num_attn_heads: int = 8
    num_cross_attn_layers: int = 2
    num_self_attn_layers: int = 4
    num_head_attn_layers: int = 2
    num_proprio_attn_layers: int = 3
    dropout: float = 0.1
    # dropout of the attention weights; None = ``dropout`` (the authors'). On CPU any value > 0 forces
    # PyTorch's unfused attention, so a training step costs more (docs/notes.md).
    attention_dropout: float | None = None
    rotary_base: float = 10000.0
    # Highest rotary frequency, radians per metre (1.0 = the authors'). The frequencies per axis run
    # geometrically from it down by rotary_base.
    rotary_max_frequency: float = 1.0
    proprio_use_pose: bool = False
    # Instruction conditioning on the frame's `task` string (see the docstring; off = single-task).
    use_language: bool = False
    text_vocab_size: int = 4096  # hashed word buckets (0 padding, 1 start token)
    max_instruction_tokens: int = 32
    num_text_layers: int = 1
    num_vis_instr_attn_layers: int = 2  # scene -> instruction attention layers (the authors' 2)

    # Generative model.
    noise_model: str = "rectified_flow"  # or "ddpm" (ablation)
    num_inference_steps: int | None = None  # None: 5 for rectified_flow, num_train_timesteps for ddpm
    num_train_timesteps: int = 100  # ddpm only
    # Inference: project the scene's cross-attention keys/values once per chunk, not once per
    # denoising step (same result up to float rounding; false recomputes them every step).
    cache_scene_keys: bool = True
    logit_normal_std: float = 1.5
    position_loss_weight: float = 30.0
    rotation_loss_weight: float = 10.0
    gripper_loss_weight: float = 1.0
    mask_loss_for_padding: bool = True

    def __post_init__(self):
        super().__post_init__()
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if self.noise_model not in ("rectified_flow", "ddpm"):
            raise ValueError(f"noise_model must be 'rectified_flow' or 'ddpm', got {self.noise_model!r}")
        if self.scene_sampling not in ("density", "fps"):
            raise ValueError(f"scene_sampling must be 'density' or 'fps', got {self.scene_sampling!r}")
        if self.n_obs_steps < 1:
            raise ValueError(f"n_obs_steps (nhist) must be >= 1, got {self.n_obs_steps}")
        if not 1 <= self.n_action_steps <= self.horizon:
            raise ValueError(
                f"n_action_steps must be in [1, horizon={self.horizon}], got {self.n_action_steps}"
            )
        if self.embedding_dim % self.num_attn_heads:
            raise ValueError(
                f"embedding_dim={self.embedding_dim} must be divisible by num_attn_heads={self.num_attn_heads}"
            )
        if self.scene_sampling_factor < 1:
            raise ValueError(f"scene_sampling_factor must be >= 1, got {self.scene_sampling_factor}")
        if (self.scene_bounds_min is None) != (self.scene_bounds_max is None):
            raise ValueError("set both scene_bounds_min and scene_bounds_max, or neither")
        if self.text_vocab_size < 3 or self.max_instruction_tokens < 1 or self.num_text_layers < 0:
            raise ValueError(
                "text_vocab_size must be >= 3 (padding, start token, words), max_instruction_tokens >= 1 and "
                f"num_text_layers >= 0; got {self.text_vocab_size}, {self.max_instruction_tokens}, {self.num_text_layers}"
            )
        if self.use_language and self.num_vis_instr_attn_layers < 0:
            raise ValueError(f"num_vis_instr_attn_layers must be >= 0, got {self.num_vis_instr_attn_layers}")
        if self.depth_unit not in keys.DEPTH_UNIT_SCALE:
            raise ValueError(
                f"depth_unit must be one of {sorted(keys.DEPTH_UNIT_SCALE)}, got {self.depth_unit!r}"
            )
        if self.gripper_range is not None and (
            len(self.gripper_range) != 2 or self.gripper_range[0] >= self.gripper_range[1]
        ):
            raise ValueError(f"gripper_range must be [low, high] with low < high, got {self.gripper_range}")
        for name in ("dropout", "attention_dropout"):
            value = getattr(self, name)
            if value is not None and not 0 <= value < 1:
                raise ValueError(f"{name} must be in [0, 1), got {value}")
        if self.augment_zoom_range is not None:
            zoom = self.augment_zoom_range
            if len(zoom) != 2 or not 0 < zoom[0] <= zoom[1]:
                raise ValueError(f"augment_zoom_range must be [low, high] with 0 < low <= high, got {zoom}")
        if not 0 <= self.augment_prob <= 1:
            raise ValueError(f"augment_prob must be in [0, 1], got {self.augment_prob}")
        if self.rotary_max_frequency <= 0:
            raise ValueError(
                f"rotary_max_frequency must be > 0 radians per metre, got {self.rotary_max_frequency}"
            )
        if self.relative_position_range <= 0:
            raise ValueError(
                f"relative_position_range must be > 0 metres, got {self.relative_position_range}"
            )
        if self.relative_delta_range <= 0:
            raise ValueError(
                f"relative_delta_range must be > 0 metres per step, got {self.relative_delta_range}"
            )
        if self.relative_position_mode not in RELATIVE_POSITION_MODES:
            raise ValueError(
                f"relative_position_mode must be one of {RELATIVE_POSITION_MODES}, got {self.relative_position_mode!r}"
            )
        if self.relative_position_mode != "offsets" and not self.relative_positions:
            raise ValueError(
                f"relative_position_mode={self.relative_position_mode!r} takes effect only with relative_positions=true; "
                "set relative_positions=true, or leave relative_position_mode at 'offsets'"
            )
        if self.action_smoothing is not None and not 0 < self.action_smoothing <= 1:
            raise ValueError(
                f"action_smoothing must be in (0, 1] (1 = no smoothing) or null (off), got {self.action_smoothing}"
            )
        if self.temporal_ensemble_coeff is not None and not (
            math.isfinite(self.temporal_ensemble_coeff) and self.temporal_ensemble_coeff >= 0
        ):
            raise ValueError(
                f"temporal_ensemble_coeff must be a finite number >= 0 (0 = plain mean) or null (off), "
                f"got {self.temporal_ensemble_coeff}"
            )
        if self.drop_n_last_frames is None:
            self.drop_n_last_frames = self.horizon - self.n_action_steps

    # -- LeRobot hooks -------------------------------------------------------------------------
    @property
    def action_delta_indices(self) -> list:
        return list(range(self.horizon))

    @property
    def observation_history_keys(self) -> tuple[str, ...]:
        """Only the proprio history is used; images, depth and calibration are read for the current frame."""
        return (keys.OBS_EE_POSE,)

    @property
    def resolved_num_inference_steps(self) -> int:
        if self.num_inference_steps is not None:
            return self.num_inference_steps
        return 5 if self.noise_model == "rectified_flow" else self.num_train_timesteps

    # -- features -------------------------------------------------------------------------------
    def camera_names(self) -> list[str]:
        if self.cameras:
            return list(self.cameras)
        prefix = "observation.images."
        names = []
        for key in self.input_features:
            if key.startswith(prefix) and not key.endswith("_depth"):
                cam = key[len(prefix) :]
                if keys.depth_key(cam) in self.input_features:
                    names.append(cam)
        return names

    @property
    def num_arms(self) -> int:
        ft = self.input_features.get(keys.OBS_EE_POSE)
        return 0 if ft is None else ft.shape[-1] // EE_POSE_PER_ARM

    def resolved_action_mode(self) -> str:
        """The action layout, inferred from sizes when ``action_mode="auto"``; rejects joint-space actions."""
        action = self.output_features.get(keys.ACTION)
        if action is None:
            raise FlowMatchActorInputError(
                f"3dfa needs an {keys.ACTION!r} output feature; found {sorted(self.output_features)}"
            )
        action_dim, arms = action.shape[-1], self.num_arms
        fits = {
            "delta_xyz": arms == 1 and action_dim == 4,
            "ee_quat": action_dim == ACTION_PER_ARM["ee_quat"] * arms,
            "ee_6d": action_dim == ACTION_PER_ARM["ee_6d"] * arms,
        }
        if self.action_mode != "auto":
            if not fits[self.action_mode]:
                raise FlowMatchActorInputError(
                    f"action_mode={self.action_mode!r} expects {_expected(self.action_mode, arms)}, but 'action' has "
                    f"{action_dim} dims (with {arms} arm(s) from observation.ee_pose)"
                )
            return self.action_mode
        for mode in ("delta_xyz", "ee_quat", "ee_6d"):
            if fits[mode]:
                return mode
        raise FlowMatchActorInputError(
            f"3dfa predicts end-effector trajectories, but 'action' has {action_dim} dims, which is none of: "
            f"4 (Meta-World delta xyz + gripper), {8 * arms} ({arms} arm(s) x [xyz, quat wxyz, gripper]) or "
            f"{10 * arms} ({arms} arm(s) x [xyz, 6D rotation, gripper]). It looks like joint-space control; "
            "record the dataset with end-effector actions (ALOHA: aloha_3d control='ee')"
        )

    def validate_features(self) -> None:
        """Checks the inputs 3DFA needs and prunes ``input_features`` to exactly those."""
        self.check_action_matches_checkpoint()
        feats = self.input_features
        if keys.OBS_EE_POSE not in feats:
            raise FlowMatchActorInputError(
                f"3dfa needs {keys.OBS_EE_POSE!r} (8 per arm: xyz, quaternion wxyz, gripper) for its proprio history; "
                f"input features are {sorted(feats)}"
            )
        ee_dim = feats[keys.OBS_EE_POSE].shape[-1]
        if ee_dim % EE_POSE_PER_ARM:
            raise FlowMatchActorInputError(
                f"{keys.OBS_EE_POSE!r} must have 8 values per arm (xyz, quaternion wxyz, gripper); found {ee_dim}"
            )
        cams = self.camera_names()
        if not cams:
            raise FlowMatchActorInputError(
                "3dfa needs at least one RGB-D camera: 'observation.images.<cam>' together with "
                f"'observation.images.<cam>_depth'; input features are {sorted(feats)}"
            )
        keep = {keys.OBS_EE_POSE}
        self.calibration = resolve_fixed_calibration(self.calibration, self.calibration_file)
        for cam in cams:
            for key in (keys.rgb_key(cam), keys.depth_key(cam)):
                if key not in feats:
                    raise FlowMatchActorInputError(f"camera {cam!r}: missing input feature {key!r}")
                keep.add(key)
            calib = (keys.intrinsics_key(cam), keys.extrinsics_key(cam))
            if all(k in feats for k in calib):
                keep.update(calib)
            elif self.calibration is None:
                raise FlowMatchActorInputError(
                    f"camera {cam!r} has no calibration: expected {calib[0]!r} (3x3) and {calib[1]!r} (4x4 "
                    "world-from-camera, OpenCV) in the dataset, or --policy.calibration_file (see spatial/calibration.py)"
                )
        if self.relative_positions and self.resolved_action_mode() == "delta_xyz":
            raise FlowMatchActorInputError(
                "relative_positions=true applies to absolute end-effector actions (ee_quat / ee_6d); the 4-D "
                "delta_xyz actions found here are relative already: leave relative_positions false"
            )
        for option in ("action_smoothing", "temporal_ensemble_coeff"):
            if getattr(self, option) is not None and self.resolved_action_mode() == "delta_xyz":
                raise FlowMatchActorInputError(
                    f"{option} applies to absolute end-effector poses (ee_quat / ee_6d); the actions found "
                    f"here are 4-D delta_xyz: leave {option} null"
                )
        self.input_features = {k: v for k, v in feats.items() if k in keep}


def _expected(mode: str, arms: int) -> str:
    if mode == "delta_xyz":
        return "4 dims (dx, dy, dz, gripper) and a single arm"
    return f"{ACTION_PER_ARM[mode] * arms} dims ({arms} arm(s) x {ACTION_PER_ARM[mode]})"
