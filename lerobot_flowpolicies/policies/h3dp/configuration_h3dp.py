"""`--policy.type=h3dp`: Triply-Hierarchical Diffusion Policy (Lu et al. 2025, arXiv 2505.07819).

Light to import (no torch model, no diffusers): LeRobot imports every config at plugin discovery.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig

from lerobot_flowpolicies.integration.config_presets import SharedPolicyPresets
from lerobot_flowpolicies.integration.keys import DEPTH_UNIT_SCALE, OBS_STATE, depth_key, rgb_key

LOSS_WEIGHTINGS = ("none", "elbo", "min_snr")  # gamma_t options (noise_intervals.timestep_loss_weights)

RGB_PREFIX = "observation.images."
DEPTH_SUFFIX = "_depth"


@PreTrainedConfig.register_subclass("h3dp")
@dataclass
class H3DPConfig(SharedPolicyPresets, PreTrainedConfig):
    """H3DP: depth layers -> per-layer multi-scale VQ features -> coarse-to-fine conditioned diffusion.

    Inputs: one camera's RGB `observation.images.<camera>` (3, H, W) in [0, 1], its depth
    `observation.images.<camera>_depth` (1, H, W) in ``depth_unit`` (converted to metres by the
    preprocessor's DepthToMetresStep), and `observation.state`. No point cloud, no cropping.

    Defaults are the paper's where it gives them; every choice it leaves open is listed here.

    Observation / action chunking (paper: not stated; DP3's Meta-World protocol, which H3DP compares to):
        n_obs_steps=2, horizon=16, n_action_steps=8. Each observation frame is encoded separately
        and the per-frame condition vectors are concatenated (Diffusion Policy style).
    camera: camera name; None = the one camera of the dataset/env that has a `<cam>_depth` partner
        (an error names the candidates when there are several).
    depth_unit: unit of the depth key as the dataset returns it (LeRobot's `--dataset.depth_output_unit`,
        default "mm"); the env's depth_unit must match.
    resize_shape: (H, W) to resize RGB (bilinear) and depth (nearest, so no depth is invented across an
        edge) to inside the model, before layering. None = native resolution (paper: 128x128 Meta-World).

    Level 1, depth-aware layering (use_depth_layering):
        layering_n: N; the image is split into N+1 layers with the paper's partition
            m = floor(-0.5 + 0.5 sqrt(1 + 4(N+1)(N+2)(d - d_min)/(d_max - d_min + eps))), clipped to [0, N]
            (N = 3: layer boundaries at 10%, 30%, 60% of the depth range). Paper's best N is 3 or 4.
        depth_min / depth_max: d_min / d_max in metres. None = from the training dataset's stats of the
            depth key (``depth_range_stat``: "min_max" = the paper's min and max, "q01_q99" = 1st / 99th
            percentiles, robust to a far background) and written into this config, so a checkpoint
            carries the range it was trained with. Depths outside the range clip to the first/last layer.
        layering_eps: the eps of the formula.
        Pixels with depth 0 (no measurement) belong to no layer. Each layer's encoder input is
            RGB x mask, range-normalised depth x mask, and (layer_mask_channel) the mask itself
            (paper: "pixels outside a layer are masked"; it does not say whether depth or the mask are
            channels: without the mask a black pixel and a masked one are identical).
        use_depth_layering=False (ablation "w/o layering"): one layer holding the whole RGB-D image
            (+ mask of valid depth), one encoder, one codebook; everything else unchanged.

    Level 2, multi-scale representation:
        encoder_channels / encoder_num_res_blocks / encoder_norm_groups: one VQGAN-style conv encoder per
            layer (conv_in, ResNet blocks, stride-2 downsampling between levels, mid block, 1x1 conv_out);
            defaults give 172k parameters per layer, 689k for 4 layers (paper: "< 0.7M"). The feature
            map is average-pooled to the finest scale (7x7).
        scales: K quantization scales, coarse to fine (paper: (1,1), (3,3), (5,5), (7,7)).
        codebook_size V=512, codebook_dim C=128: one learnable codebook per layer, shared by its scales
            (as in VAR; the paper says per-layer, not per-scale). Nearest code by Euclidean distance;
            codes filled from the first training batch's residuals (init_codebook_from_data; not in the
            paper; random codes leave most of 512 dead). Codebook usage is logged as perplexity
            (per layer, and the batch's fraction of used codes). restart_dead_codes (not in the paper;
            standard VQ practice): a code whose moving average of uses per batch (decay
            dead_code_decay) falls below dead_code_threshold is moved onto a random current residual;
            without it the codes on Meta-World fell out of use within the first training steps
            (docs/notes.md).
        upsample_mode: how scale-k codes are brought to the finest grid (VAR: bicubic).
        Quantization is VAR's multi-scale residual VQ, the reading of the paper's "upsample + conv for
            cross-scale consistency" that its consistency loss matches exactly (multiscale_quantizer.py):
            scale k quantizes the area-downsampled residual, the codes are bicubic-upsampled and refined
            by phi_k(x) = (1 - rho) x + rho conv_k(x) (phi_kernel_size, phi_residual_ratio rho = 0.5 as in
            VAR; one phi per layer and scale), and f_hat_k (sum of scales 1..k) is scale k's feature.
        consistency_beta: beta of L_cons = mean_k ||f_hat_k - sg(f)||^2 + beta ||f - sg(f_hat_k)||^2
            (VQ-VAE/VAR value 0.25; the paper does not give it). Its first term is the codebook term,
            its second the commitment term (logged separately). Mean over scales (VAR) rather than the
            paper's sum, so consistency_alpha need not change with K.
        consistency_alpha: alpha of L = L_diffusion + alpha L_cons (not given in the paper; 1.0).
        Features reach the denoiser straight-through (value of f_hat_k, gradient of f): the diffusion
            loss trains the encoder as in VQ-VAE.
        cond_proj_channels / obs_feature_dim: each scale's feature map (L, C, 7, 7) is reduced by a 1x1
            conv per layer to cond_proj_channels, flattened (spatial layout kept), and a Linear + Mish
            maps it to obs_feature_dim. The projection is shared by all scales (every f_hat_k lives in
            the space of f); the paper does not describe how features enter the U-Net.
        use_multiscale=False (ablation "w/o multi-scale"): a single scale, the finest; one condition for
            every timestep (hierarchical conditioning then has nothing to choose from).

    Level 3, hierarchical action generation:
        noise_scheduler_type "DPMSolver" (diffusers DPMSolverMultistepScheduler, dpmsolver++ order 2),
            beta_schedule "squaredcos_cap_v2" (cosine), num_train_timesteps T=100, num_inference_steps 20,
            prediction_type "epsilon" (the paper's eps-loss). clip_sample: clamp the final action chunk
            to [-clip_sample_range, clip_sample_range] (actions are min-max normalised to [-1, 1]).
        The T timesteps are split into K equal intervals by value; interval k (k = 0 the noisiest)
            conditions on scale k (noise_intervals.py). At inference the 20 solver steps fall ~5 per
            interval; the condition changes when a step crosses into the next interval.
        train_on_finest_scale_only: False (default) trains each sampled timestep with the scale of its
            own interval, consistent with inference. True is the paper's training: every timestep is
            conditioned on the finest scale, while inference still goes coarse-to-fine.
        diffusion_loss_weighting: gamma_t, the weight of the diffusion loss over noise levels
            (noise_intervals.timestep_loss_weights, normalised to mean 1 over t). The paper's objective
            weights the loss by a gamma_t; its definition was not available to us, so which value is the
            paper's is open. "elbo" (DDPM's variational-bound weight beta_t / (2 alpha_t (1 - alphabar_t)),
            what a gamma_t in front of the eps-loss denotes in DDPM / DDIM) is our reading of it; "min_snr"
            (min(SNR_t, min_snr_gamma) / SNR_t, Hang et al. 2023) is the common practical choice. The
            default "none" (gamma_t = 1, DDPM's L_simple, as in DP3's code) is what every h3dp row so far
            trained with: it stays the default until the running breadth rows are done, then flips to
            "elbo", with the frozen presets pinning "none". On the cosine schedule (T=100), from the
            formula: beta_99 is clipped to 0.999, so the eps-space "elbo" weight of t=99 is ~98x the mean
            and every other t gets 0.3 or less; in x0 space (prediction_type "sample") the weight piles up
            at the cleanest steps instead (~69x the mean at t=0, ~0.2 or less from t=10 on).
        use_hierarchical_conditioning=False (ablation "w/o hierarchical action"): every timestep, in
            training and inference, conditions on the finest scale f_hat_K (which already sums all
            scales); multi-scale quantization and its loss stay.
        state_feature_dim: proprio MLP (Linear, Mish, Linear) of the n_obs_steps stacked states.
        down_dims / kernel_size / n_groups / diffusion_step_embed_dim: the FiLM-conditioned 1D U-Net
            (nn/unet1d.py); (64, 128) gives ~2.1M parameters at the defaults (paper: ~2M).

    Training: AdamW lr 1e-4, weight decay 1e-6 (paper), betas (0.95, 0.999) and 500 warm-up steps
        (Diffusion Policy / DP3, not in the paper), cosine LR schedule, grad clip 10. use_ema: an EMA of
        all weights (power 0.75, max decay 0.9999, Diffusion Policy's schedule, updated in
        policy.update()) is used for inference, as in Diffusion Policy and DP3, which the paper builds on
        (not stated in the paper). Set use_ema=False to infer with the online weights.
        ema_copy_restarted_codes: a dead-code restart moves a code of the online codebook onto a current
        residual in one step, while the EMA's copy of that row only drifts towards it (for ~1 / (1 - decay)
        updates it mixes the old and the new code, a code the online model never used). With this option
        each update also copies the restarted rows into the EMA. Neither restarts nor the EMA are in the
        paper; off by default (every h3dp row so far trained without it) until the breadth rows are done,
        then on, with the frozen presets pinning false.
    """

    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    drop_n_last_frames: int = 7  # horizon - n_action_steps - n_obs_steps + 1

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            # RGB stays in [0, 1] and depth in metres: layering needs metric depth.
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    camera: str | None = None
    depth_unit: str = "mm"
    resize_shape: tuple[int, int] | None = None

    # Level 1
    use_depth_layering: bool = True
    layering_n: int = 3
    depth_min: float | None = None
    depth_max: float | None = None
    depth_range_stat: str = "min_max"
    layering_eps: float = 1e-6
    layer_mask_channel: bool = True

    # Level 2
    encoder_channels: tuple[int, ...] = (8, 16, 32, 64)
    encoder_num_res_blocks: int = 1
    encoder_norm_groups: int = 8
    use_multiscale: bool = True
    scales: tuple[tuple[int, int], ...] = ((1, 1), (3, 3), (5, 5), (7, 7))
    codebook_size: int = 512
    codebook_dim: int = 128
    init_codebook_from_data: bool = True
    phi_kernel_size: int = 3
    phi_residual_ratio: float = 0.5
    upsample_mode: str = "bicubic"
    restart_dead_codes: bool = True
    dead_code_decay: float = 0.9
    dead_code_threshold: float = 0.01
    consistency_beta: float = 0.25
    consistency_alpha: float = 1.0
    cond_proj_channels: int = 8
    obs_feature_dim: int = 256

    # Level 3
    use_hierarchical_conditioning: bool = True
    train_on_finest_scale_only: bool = False
    state_feature_dim: int = 64
    down_dims: tuple[int, ...] = (64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    noise_scheduler_type: str = "DPMSolver"
    num_train_timesteps: int = 100
    num_inference_steps: int = 20
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    do_mask_loss_for_padding: bool = False
    diffusion_loss_weighting: str = (
        "none"  # gamma_t: "none", "elbo" (our reading of the paper's) or "min_snr"
    )
    min_snr_gamma: float = 5.0

    # EMA and training presets: use_ema, ema_power, ema_max_decay and the optimizer / LR-schedule fields are
    # the shared ones (integration/config_presets.py), with their defaults (see "Training" above).
    ema_copy_restarted_codes: bool = False

    def __post_init__(self):
        super().__post_init__()
        if self.depth_unit not in DEPTH_UNIT_SCALE:
            raise ValueError(f"depth_unit must be one of {sorted(DEPTH_UNIT_SCALE)}, got {self.depth_unit!r}")
        if self.layering_n < 1:
            raise ValueError(f"layering_n (N, giving N+1 layers) must be >= 1, got {self.layering_n}")
        if self.depth_range_stat not in ("min_max", "q01_q99"):
            raise ValueError(
                f"depth_range_stat must be 'min_max' or 'q01_q99', got {self.depth_range_stat!r}"
            )
        if (self.depth_min is None) != (self.depth_max is None):
            raise ValueError(
                "set both depth_min and depth_max (metres), or neither to take them from dataset stats"
            )
        if self.depth_min is not None and not self.depth_max > self.depth_min >= 0:
            raise ValueError(
                f"need 0 <= depth_min < depth_max (metres), got {self.depth_min}, {self.depth_max}"
            )
        self.scales = tuple(tuple(int(v) for v in s) for s in self.scales)
        if not self.scales or any(len(s) != 2 or min(s) < 1 for s in self.scales):
            raise ValueError(f"scales must be a non-empty list of (h, w) pairs >= 1, got {self.scales}")
        areas = [h * w for h, w in self.scales]
        if areas != sorted(areas):
            raise ValueError(f"scales must go from coarse to fine, got {self.scales}")
        if self.resize_shape is not None:
            self.resize_shape = tuple(int(v) for v in self.resize_shape)
            if len(self.resize_shape) != 2 or min(self.resize_shape) < 8:
                raise ValueError(f"resize_shape must be (H, W) >= 8, got {self.resize_shape}")
        if self.prediction_type not in ("epsilon", "sample"):
            raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {self.prediction_type!r}")
        if self.diffusion_loss_weighting not in LOSS_WEIGHTINGS:
            raise ValueError(
                f"diffusion_loss_weighting must be one of {LOSS_WEIGHTINGS}, got {self.diffusion_loss_weighting!r}"
            )
        if not self.min_snr_gamma > 0:
            raise ValueError(f"min_snr_gamma must be > 0, got {self.min_snr_gamma}")
        if self.noise_scheduler_type not in ("DDPM", "DDIM", "DPMSolver"):
            raise ValueError(
                f"noise_scheduler_type must be DDPM, DDIM or DPMSolver, got {self.noise_scheduler_type!r}"
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % factor:
            raise ValueError(
                f"horizon {self.horizon} must be divisible by 2 ** (len(down_dims) - 1) = {factor}"
            )
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"n_action_steps {self.n_action_steps} must be <= horizon - n_obs_steps + 1 = "
                f"{self.horizon - self.n_obs_steps + 1}"
            )

    # ---- derived -------------------------------------------------------------------------------
    @property
    def num_layers(self) -> int:
        return self.layering_n + 1 if self.use_depth_layering else 1

    @property
    def active_scales(self) -> tuple[tuple[int, int], ...]:
        return self.scales if self.use_multiscale else (self.scales[-1],)

    @property
    def encoder_in_channels(self) -> int:
        return 4 + int(self.layer_mask_channel)

    def resolve_camera(self) -> str:
        """The configured camera, else the single input camera that has a `<cam>_depth` partner."""
        if self.camera is not None:
            return self.camera
        names = {k[len(RGB_PREFIX) :] for k in self.input_features if k.startswith(RGB_PREFIX)}
        candidates = sorted(n for n in names if not n.endswith(DEPTH_SUFFIX) and n + DEPTH_SUFFIX in names)
        if len(candidates) != 1:
            raise ValueError(
                "h3dp needs one RGB camera with a depth partner (observation.images.<cam> and "
                f"observation.images.<cam>_depth); found {candidates or 'none'} among the input features "
                f"{sorted(self.input_features)}" + ("; pick one with --policy.camera" if candidates else "")
            )
        return candidates[0]

    @property
    def rgb_key(self) -> str:
        return rgb_key(self.resolve_camera())

    @property
    def depth_key(self) -> str:
        return depth_key(self.resolve_camera())

    # ---- LeRobot contract ---------------------------------------------------------------------
    def validate_features(self) -> None:
        """Pick the camera, check shapes, and prune input_features to the three keys h3dp uses."""
        self.check_action_matches_checkpoint()
        cam = self.resolve_camera()
        self.camera = cam
        rgb, depth = rgb_key(cam), depth_key(cam)
        for key in (rgb, depth, OBS_STATE):
            if key not in self.input_features:
                raise ValueError(
                    f"h3dp needs input feature {key!r} (camera {cam!r}); input features are {sorted(self.input_features)}"
                )
        rgb_shape, d_shape = tuple(self.input_features[rgb].shape), tuple(self.input_features[depth].shape)
        if len(rgb_shape) != 3 or rgb_shape[0] != 3:
            raise ValueError(f"{rgb!r} must be (3, H, W) RGB, got shape {rgb_shape}")
        if len(d_shape) != 3 or d_shape[0] != 1 or d_shape[1:] != rgb_shape[1:]:
            raise ValueError(
                f"{depth!r} must be (1, H, W) with the RGB's H, W {rgb_shape[1:]}, got shape {d_shape}"
            )
        self.input_features = {
            rgb: self.input_features[rgb],
            depth: PolicyFeature(type=FeatureType.VISUAL, shape=d_shape),
            OBS_STATE: self.input_features[OBS_STATE],
        }
        if self.action_feature is None:
            raise ValueError("h3dp needs an 'action' output feature")

    @property
    def action_delta_indices(self) -> list:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))
