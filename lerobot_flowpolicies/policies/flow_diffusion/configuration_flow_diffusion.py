"""`--policy.type=3dfdp`: 3D Flow Diffusion Policy (Noh et al., arXiv 2509.18676).

Light to import (no diffusers / torchvision): LeRobot imports every configuration module at startup.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig

from lerobot_flowpolicies.integration.config_presets import SharedPolicyPresets
from lerobot_flowpolicies.integration.keys import (
    OBS_POINT_CLOUD,
    OBS_STATE,
    SCENE_FLOW_KEYS,
    extrinsics_key,
    intrinsics_key,
    rgb_key,
)
from lerobot_flowpolicies.spatial.calibration import resolve_fixed_calibration

ACTION_FLOW_SOURCES = ("ground_truth", "predicted", "schedule")
FLOW_NORMALIZATIONS = ("quantile", "max_abs", "constant")
QUERY_POINT_MODES = ("per_frame", "tracked")  # also the recorder's --flow_query_points values
DEPTH_SUFFIX = "_depth"
IMAGES_PREFIX = "observation.images."


@PreTrainedConfig.register_subclass("3dfdp")
@dataclass
class FlowDiffusion3DConfig(SharedPolicyPresets, PreTrainedConfig):
    """3D FDP: a scene-flow diffusion predicts how M query points will move, an action diffusion acts on it.

    Defaults are the paper's except where docs/policies/3dfdp.md lists a departure;
    ``configs/policies/3dfdp_cpu.json`` shrinks the networks for a 2-core CPU. Where the paper is silent the
    choice and its reason are written here.

    Inputs: ``observation.point_cloud`` (N, 6) world-frame metres (+ rgb), ``observation.state``,
    ``n_obs_steps`` = 2. If a dataset has no point cloud but depth + calibration, the preprocessor
    builds it with the shared ``PointCloudFromDepthStep`` (``point_cloud_*`` fields below).
    Training also reads the recorder's flow labels (``observation.scene_flow.*``, recorded with
    ``flowpolicies-record --scene_flow=true``); inference never needs them.

    Observation encoder (DP3): a PointNet (``pointnet_hidden_dims``, LayerNorm + ReLU, max-pool,
    projection to ``encoder_output_dim``) per observation step, concatenated with a state MLP
    (``state_mlp_dims``); the per-step features of all ``n_obs_steps`` are concatenated into the
    global observation feature. The point xyz is NOT normalized: PointNet's LayerNorms cope with metric
    coordinates and the kNN grouping of query points needs true distances.

    Query points (``query_points``): ``num_query_points`` (M = 100) by deterministic farthest point
    sampling over the whole cloud; at training the recorder's ``observation.scene_flow.query_points``.
      - "per_frame" (default): FPS on every frame's cloud, at inference and in the recorder
        (``flowpolicies-record --flow_query_points=per_frame``), so train and test match and no tracker is
        needed at test time.
      - "tracked" (the paper's): FPS once on the episode's first frame, then the same points followed. The
        recorder tracks them exactly with the simulator's body poses (``--flow_query_points=tracked``); at
        inference the policy tracks them itself: after each chunk every query moves by its own predicted
        displacements over the executed ``n_action_steps`` and is snapped to the nearest point of the next
        frame's cloud (our tracker; the paper's real robot uses a 2D point tracker). A dataset recorded the
        other way is rejected at construction. The default stays "per_frame" until the running breadth rows
        are done, then flips to "tracked", with the frozen presets pinning "per_frame".
    Query feature: the 256-D
    per-point PointNet features of the ``query_knn`` nearest cloud points, ``query_pooling``-pooled
    (max by default: PointNet's own symmetric function), concatenated with the query xyz and passed
    through a per-query MLP to ``query_feature_dim``.

    Flow predictor (conditional diffusion over F in R^{T_f x M x 3}, per-step displacements):
    the paper does not specify the denoiser. We use a transformer over the M query tokens
    ("query-token transformer"). Token j = Linear(noisy 16x3 trajectory of query j) + per-query
    condition MLP(local feature, xyz) — so each query's prediction is conditioned on its own
    neighbourhood; self-attention between queries lets points on the same rigid part (hand, drawer,
    button) agree on one motion, the strongest structure scene flow has; the diffusion time step and
    the global observation feature enter every block by adaptive LayerNorm (DiT adaLN-Zero). The
    temporal axis is only T_f = 16 steps, so a per-token MLP over the whole trajectory is enough; a
    per-query temporal U-Net would instead denoise each query alone and miss that coherence.
    Flow normalization: displacements are divided by one isotropic scale (isotropic keeps directions
    of rigid motion intact) and clipped to [-1, 1] (the DDIM clip range). ``flow_normalization``:
    "quantile" (default) = ``flow_quantile_margin`` x the largest |q01| / |q99| of the dataset's
    displacement stats: robust to rare outliers (max_abs would let one glitch squash every real
    motion towards 0) while the margin keeps the fast real motions (the top 1%) unclipped;
    "max_abs" = the largest |min| / |max| (nothing clipped); "constant" = ``flow_scale`` metres
    (0.01 m: a Meta-World hand step is at most ~1 cm), also the fallback without stats. The scale
    is a model buffer, saved with the weights.

    Action generator: a DP-style conditional 1D U-Net (shared ``ConditionalUnet1d``) over the action
    chunk (``horizon`` 16, executes ``n_action_steps`` 8), conditioned by FiLM on global observation
    feature || plan embedding. Plan embedding: per-query temporal 1D convs over the (normalized) flow
    (``plan_conv_channels``) followed by global average pooling over time and queries. Pooling over
    queries makes the embedding independent of the FPS order; with ``plan_include_query_xyz`` the
    conv also sees the query position (constant over time), so the pooled feature can tell *where*
    the scene moves, not only how much (our addition, the paper is silent; set false for the literal
    variant). ``action_flow_source`` picks the flow the action generator trains on:
    "ground_truth" (teacher forcing), "predicted" (the flow predictor's own 10-step DDIM sample,
    detached, as at inference) or "schedule" (each sample uses the predicted flow with probability
    rising linearly from 0 at ``flow_schedule_start_step`` to ``flow_schedule_max_prob`` at
    ``flow_schedule_end_step``; early predictions are noise, late training matches inference).
    Inference always uses the predicted flow. ``use_flow=false`` removes the flow branch (the
    action generator sees the point-cloud feature alone: the DP3-like ablation; no flow labels needed).

    Diffusion (both): DDIM, 100 train / 10 inference steps, squared-cosine betas, epsilon (noise)
    prediction as the paper's text specifies for both denoisers, L1 losses, L = flow_loss_weight * L_F +
    action_loss_weight * L_A, trained jointly. ``prediction_type="sample"`` (DP3's code default) is what the
    3dfdp_cpu presets pin: a documented departure, kept because every 3dfdp row so far trained with it
    (3dfdp_cpu_eps measures the paper's).
    The flow L1 is averaged over the recorder's validity mask only (future frames past the episode
    end are not supervised; their ground truth is zero motion when fed to the action generator).
    ``flow_loss_trains_encoder=false`` (not in the paper, which trains everything jointly) lets only
    the action loss shape the shared PointNet and state MLP: the flow branch reads their features
    through a stop-gradient and trains its own query encoder and denoiser.

    Optimizer (paper): AdamW lr 1e-4, betas (0.95, 0.999), weight decay 1e-6, cosine schedule with
    500 warm-up steps. EMA (as Diffusion Policy / DP3): after every optimizer step ``policy.update()``
    moves an EMA copy with decay min(ema_max_decay, 1 - (1 + step / ema_inv_gamma) ** -ema_power);
    the EMA weights are used for inference and saved next to the raw weights.

    Visualization: with ``flow_viz_dir`` set (e.g. ``lerobot-eval --policy.flow_viz_dir=DIR``), every
    ``flow_viz_every``-th flow prediction of ``select_action`` is rendered to a PNG (3D quiver of the
    predicted query flow over the point cloud) by ``flow_viz.py``.
    """

    # -- temporal structure ----------------------------------------------------------------
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    drop_n_last_frames: int = 7  # horizon - n_action_steps - n_obs_steps + 1, as Diffusion Policy

    # Point cloud and flow geometry are metric and excluded from the normalizer by the processor;
    # validate_features types the metric 3D inputs ENV, so a normalizer LeRobot rebuilds from the
    # input features (on resume and fine-tuning) leaves them metric too.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # -- point cloud input ---------------------------------------------------------------
    use_point_cloud_rgb: bool = False  # paper: xyz only
    # Fallback when the dataset / env has depth + calibration but no `observation.point_cloud`
    # (filled by validate_features; empty = the cloud is an input).
    point_cloud_cameras: list[str] = field(default_factory=list)
    num_points: int = 1024
    depth_unit: str = "mm"  # the dataset's --dataset.depth_output_unit
    point_cloud_bounds_min: list[float] = field(default_factory=lambda: [-0.55, 0.3, 0.005])
    point_cloud_bounds_max: list[float] = field(default_factory=lambda: [0.38, 0.97, 0.8])
    calibration_file: str | None = None  # fixed calibration for datasets without per-frame calibration
    # The file's content, filled from calibration_file at construction and saved in config.json, so the
    # checkpoint loads where the file is absent (a robot computer); or set it directly (same JSON layout).
    calibration: dict | None = None

    # -- observation encoder (DP3) ---------------------------------------------------------
    pointnet_hidden_dims: tuple[int, ...] = (64, 128, 256)
    encoder_output_dim: int = 64
    state_mlp_dims: tuple[int, ...] = (64, 64)

    # -- query points ------------------------------------------------------------------------
    num_query_points: int = 100
    query_points: str = "per_frame"  # "per_frame" FPS, or "tracked" from the first frame (the paper's)
    query_knn: int = 16
    query_pooling: str = "max"
    query_feature_dim: int = 128

    # -- flow predictor ----------------------------------------------------------------------
    use_flow: bool = True
    flow_horizon: int = 16
    flow_transformer_dim: int = 256
    flow_transformer_layers: int = 4
    flow_transformer_heads: int = 8
    flow_transformer_ff_mult: int = 4
    flow_dropout: float = 0.0
    flow_normalization: str = "quantile"
    flow_quantile_margin: float = 1.25
    flow_scale: float = 0.01  # metres per normalized unit (constant normalization / no stats)
    flow_scale_min: float = 1e-3  # floor for a stats-based scale (a dataset with a static scene)
    flow_loss_weight: float = 1.0
    # false = stop the flow loss's gradient at the shared PointNet / state features (see the docstring)
    flow_loss_trains_encoder: bool = True

    # -- plan embedding and action generator --------------------------------------------------
    plan_conv_channels: tuple[int, ...] = (64, 128)
    plan_conv_kernel_size: int = 3
    plan_include_query_xyz: bool = True
    action_flow_source: str = "schedule"
    flow_schedule_start_step: int = 1000
    flow_schedule_end_step: int = 6000
    flow_schedule_max_prob: float = 1.0
    down_dims: tuple[int, ...] = (512, 1024, 2048)  # DP3's U-Net
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    action_loss_weight: float = 1.0
    do_mask_loss_for_padding: bool = False  # as Diffusion Policy / DP3

    # -- diffusion (both generators) -----------------------------------------------------------
    noise_scheduler_type: str = "DDIM"
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: str = "epsilon"  # the paper's; the 3dfdp_cpu presets pin "sample"
    clip_sample: bool = True
    clip_sample_range: float = 1.0

    # -- EMA: use_ema, ema_power, ema_max_decay and the optimizer / LR-schedule fields are the shared ones
    # (integration/config_presets.py), whose defaults are the paper's; the rest of DP3's EMAModel schedule:
    ema_inv_gamma: float = 1.0
    ema_min_decay: float = 0.0
    ema_update_after_step: int = 0

    # -- visualization ------------------------------------------------------------------------
    flow_viz_dir: str | None = None
    flow_viz_every: int = 1

    def __post_init__(self):
        super().__post_init__()
        if self.action_flow_source not in ACTION_FLOW_SOURCES:
            raise ValueError(
                f"action_flow_source must be one of {ACTION_FLOW_SOURCES}, got {self.action_flow_source!r}"
            )
        if self.flow_normalization not in FLOW_NORMALIZATIONS:
            raise ValueError(
                f"flow_normalization must be one of {FLOW_NORMALIZATIONS}, got {self.flow_normalization!r}"
            )
        if self.query_points not in QUERY_POINT_MODES:
            raise ValueError(f"query_points must be one of {QUERY_POINT_MODES}, got {self.query_points!r}")
        if self.query_pooling not in ("max", "mean"):
            raise ValueError(f"query_pooling must be 'max' or 'mean', got {self.query_pooling!r}")
        if self.prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"prediction_type must be 'sample' or 'epsilon', got {self.prediction_type!r}")
        if self.noise_scheduler_type not in ("DDIM", "DDPM"):
            raise ValueError(
                f"noise_scheduler_type must be 'DDIM' or 'DDPM', got {self.noise_scheduler_type!r}"
            )
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be <= horizon - n_obs_steps + 1 "
                f"({self.horizon - self.n_obs_steps + 1})"
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(
                f"horizon ({self.horizon}) must be divisible by 2 ** (len(down_dims) - 1) = {factor}"
            )
        if self.flow_transformer_dim % self.flow_transformer_heads:
            raise ValueError(
                f"flow_transformer_dim ({self.flow_transformer_dim}) must be divisible by "
                f"flow_transformer_heads ({self.flow_transformer_heads})"
            )
        if self.flow_schedule_end_step < self.flow_schedule_start_step:
            raise ValueError("flow_schedule_end_step must be >= flow_schedule_start_step")
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError("num_inference_steps must be <= num_train_timesteps")
        if self.flow_viz_every < 1:
            raise ValueError(f"flow_viz_every must be >= 1, got {self.flow_viz_every}")

    # -- LeRobot contract ----------------------------------------------------------------------
    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def observation_current_frame_keys(self) -> tuple[str, ...]:
        """The loss reads the flow labels of the current frame only, so their history is not loaded."""
        return SCENE_FLOW_KEYS

    @property
    def point_cloud_channels(self) -> int:
        return 6 if self.use_point_cloud_rgb else 3

    def validate_features(self) -> None:
        """Keep only the inputs 3D FDP reads; pick the point-cloud source (cloud, or depth + calibration).

        The flow labels are training targets, read from the batch, never policy inputs (an env does
        not provide them), so they are pruned here too.
        """
        self.check_action_matches_checkpoint()
        feats = dict(self.input_features or {})
        if OBS_STATE not in feats:
            raise ValueError(f"3dfdp needs {OBS_STATE!r} among the input features; found {sorted(feats)}")
        keep = {OBS_STATE}
        if OBS_POINT_CLOUD in feats:
            shape = tuple(feats[OBS_POINT_CLOUD].shape)
            if len(shape) != 2 or shape[-1] < self.point_cloud_channels:
                raise ValueError(
                    f"{OBS_POINT_CLOUD!r} must be (N, 6) (xyz metres + rgb) or (N, 3)"
                    f"{' with rgb (use_point_cloud_rgb=true)' if self.use_point_cloud_rgb else ''}; "
                    f"the features declare shape {shape}"
                )
            keep.add(OBS_POINT_CLOUD)
            self.point_cloud_cameras = []
        else:
            self.calibration = resolve_fixed_calibration(self.calibration, self.calibration_file)
            cameras = self.point_cloud_cameras or sorted(
                k[len(IMAGES_PREFIX) : -len(DEPTH_SUFFIX)]
                for k in feats
                if k.startswith(IMAGES_PREFIX) and k.endswith(DEPTH_SUFFIX)
            )
            if not cameras:
                raise ValueError(
                    f"3dfdp needs {OBS_POINT_CLOUD!r} (N, 6), or depth 'observation.images.<cam>_depth' with "
                    f"calibration to build it; the input features have neither: {sorted(feats)}"
                )
            for cam in cameras:
                d_key = f"{IMAGES_PREFIX}{cam}{DEPTH_SUFFIX}"
                if d_key not in feats:
                    raise ValueError(
                        f"point_cloud_cameras lists {cam!r} but {d_key!r} is not an input feature"
                    )
                keep.add(d_key)
                k_key, e_key = intrinsics_key(cam), extrinsics_key(cam)
                if k_key in feats and e_key in feats:
                    keep |= {k_key, e_key}
                elif self.calibration is None:
                    raise ValueError(
                        f"camera {cam!r}: no {k_key!r} / {e_key!r} in the features and no calibration_file; "
                        "the point cloud cannot be built from depth"
                    )
                if self.use_point_cloud_rgb:
                    if rgb_key(cam) not in feats:
                        raise ValueError(
                            f"use_point_cloud_rgb=true but {rgb_key(cam)!r} is not an input feature"
                        )
                    keep.add(rgb_key(cam))
            self.point_cloud_cameras = list(cameras)
        # On resume and fine-tuning lerobot-train rebuilds the normalizer from *all* input features and
        # normalization_mapping (its preprocessor overrides): typed STATE, the point cloud and the camera
        # matrices would be min-max scaled there while the policy was trained on metres.
        self.input_features = {
            k: v
            if k == OBS_STATE or v.type is not FeatureType.STATE
            else PolicyFeature(FeatureType.ENV, v.shape)
            for k, v in feats.items()
            if k in keep and k not in SCENE_FLOW_KEYS
        }
        if not self.output_features or "action" not in self.output_features:
            raise ValueError(
                f"3dfdp needs an 'action' output feature; found {sorted(self.output_features or {})}"
            )

    @property
    def state_dim(self) -> int:
        return int(self.input_features[OBS_STATE].shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.output_features["action"].shape[0])

    @staticmethod
    def point_cloud_feature(num_points: int) -> PolicyFeature:
        return PolicyFeature(type=FeatureType.STATE, shape=(num_points, 6))
