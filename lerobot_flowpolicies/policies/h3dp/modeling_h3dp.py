"""H3DPPolicy: Triply-Hierarchical Diffusion Policy (Lu et al. 2025). See H3DPConfig for every choice.

RGB-D --(1) depth layering--> L masked layers --(2) per-layer encoder + multi-scale residual VQ-->
features f_hat_1..f_hat_K --projection--> K condition vectors (+ proprio MLP)
--(3) diffusion over the action chunk: timestep t in interval k is denoised conditioned on scale k.
"""

import logging
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from lerobot_flowpolicies.integration.keys import DEPTH_UNIT_SCALE
from lerobot_flowpolicies.integration.pretrained import FlowPolicyPretrained, PaperInfo
from lerobot_flowpolicies.nn.ema import EMA, EMAInference
from lerobot_flowpolicies.nn.noise_schedulers import make_noise_scheduler
from lerobot_flowpolicies.nn.unet1d import ConditionalUnet1d
from lerobot_flowpolicies.policies.h3dp.configuration_h3dp import H3DPConfig
from lerobot_flowpolicies.policies.h3dp.depth_layering import layered_input
from lerobot_flowpolicies.policies.h3dp.layer_encoder import LayeredConvEncoder
from lerobot_flowpolicies.policies.h3dp.multiscale_quantizer import (
    MultiScaleResidualQuantizer,
    QuantizerOutput,
)
from lerobot_flowpolicies.policies.h3dp.noise_intervals import scale_for_timestep, timestep_loss_weights

logger = logging.getLogger(__name__)


class H3DPObservationEncoder(nn.Module):
    """Levels 1-2: (N, 3, H, W) RGB + (N, 1, H, W) metres -> (N, K, obs_feature_dim) + quantizer output."""

    def __init__(self, config: H3DPConfig):
        super().__init__()
        self.config = config
        L, C = config.num_layers, config.codebook_dim
        scales = config.active_scales
        self.finest = scales[-1]
        self.encoder = LayeredConvEncoder(
            L,
            config.encoder_in_channels,
            C,
            channels=tuple(config.encoder_channels),
            num_res_blocks=config.encoder_num_res_blocks,
            norm_groups=config.encoder_norm_groups,
            out_size=self.finest,
        )
        self.quantizer = MultiScaleResidualQuantizer(
            L,
            config.codebook_size,
            C,
            scales,
            phi_kernel_size=config.phi_kernel_size,
            phi_residual_ratio=config.phi_residual_ratio,
            init_codebook_from_data=config.init_codebook_from_data,
            upsample_mode=config.upsample_mode,
            restart_dead_codes=config.restart_dead_codes,
            dead_code_decay=config.dead_code_decay,
            dead_code_threshold=config.dead_code_threshold,
        )
        cp = config.cond_proj_channels
        self.reduce = nn.ModuleList(nn.Conv2d(C, cp, 1) for _ in range(L))
        self.project = nn.Sequential(
            nn.Linear(L * cp * self.finest[0] * self.finest[1], config.obs_feature_dim), nn.Mish()
        )

    def forward(
        self, rgb: Tensor, depth: Tensor, d_min: float, d_max: float
    ) -> tuple[Tensor, QuantizerOutput]:
        cfg = self.config
        if cfg.resize_shape is not None and tuple(rgb.shape[-2:]) != tuple(cfg.resize_shape):
            rgb = F.interpolate(
                rgb, size=cfg.resize_shape, mode="bilinear", align_corners=False, antialias=True
            )
            depth = F.interpolate(depth, size=cfg.resize_shape, mode="nearest")
        x = layered_input(
            rgb,
            depth,
            cfg.layering_n,
            d_min,
            d_max,
            cfg.layering_eps,
            use_layering=cfg.use_depth_layering,
            mask_channel=cfg.layer_mask_channel,
        )
        q = self.quantizer(self.encoder(x))
        vecs = []
        for f_k in q.features:  # (N, L, C, h, w)
            reduced = torch.stack([red(f_k[:, i]) for i, red in enumerate(self.reduce)], dim=1)
            vecs.append(self.project(reduced.flatten(1)))
        return torch.stack(vecs, dim=1), q


class H3DPModel(nn.Module):
    """All learned weights (what the EMA averages): observation encoder, proprio MLP, 1D U-Net."""

    def __init__(self, config: H3DPConfig):
        super().__init__()
        self.config = config
        state_dim = config.robot_state_feature.shape[0]
        action_dim = config.action_feature.shape[0]
        self.obs_encoder = H3DPObservationEncoder(config)
        self.state_mlp = nn.Sequential(
            nn.Linear(state_dim * config.n_obs_steps, config.state_feature_dim),
            nn.Mish(),
            nn.Linear(config.state_feature_dim, config.state_feature_dim),
        )
        cond_dim = config.n_obs_steps * config.obs_feature_dim + config.state_feature_dim
        self.unet = ConditionalUnet1d(
            action_dim,
            cond_dim,
            tuple(config.down_dims),
            config.kernel_size,
            config.n_groups,
            config.diffusion_step_embed_dim,
        )

    def conditions(self, rgb: Tensor, depth: Tensor, state: Tensor) -> tuple[Tensor, QuantizerOutput]:
        """rgb (B, To, 3, H, W), depth (B, To, 1, H, W) metres, state (B, To, S) -> (B, K, cond_dim)."""
        b, to = rgb.shape[:2]
        cfg = self.config
        feats, q = self.obs_encoder(rgb.flatten(0, 1), depth.flatten(0, 1), cfg.depth_min, cfg.depth_max)
        k = feats.shape[1]
        feats = feats.view(b, to, k, -1).transpose(1, 2).reshape(b, k, -1)  # frames concatenated per scale
        s = self.state_mlp(state.flatten(1))
        return torch.cat([feats, s.unsqueeze(1).expand(-1, k, -1)], dim=-1), q


class H3DPPolicy(EMAInference, FlowPolicyPretrained, PreTrainedPolicy):
    config_class = H3DPConfig
    name = "h3dp"
    paper = PaperInfo(
        title="H3DP: Triply-Hierarchical Diffusion Policy for Visuomotor Learning",
        authors=(
            "Yiyang Lu",
            "Yufeng Tian",
            "Zhecheng Yuan",
            "Xianbang Wang",
            "Pu Hua",
            "Zhengrong Xue",
            "Huazhe Xu",
        ),
        year=2025,
        arxiv_id="2505.07819",
    )

    def __init__(self, config: H3DPConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self._resolve_depth_range(dataset_stats)
        self.model = H3DPModel(config)
        self.ema = (
            EMA(self.model, power=config.ema_power, max_decay=config.ema_max_decay)
            if config.use_ema
            else None
        )
        self.noise_scheduler = make_noise_scheduler(
            config.noise_scheduler_type,
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            prediction_type=config.prediction_type,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
        )
        # gamma_t per training timestep; derived from the config, so not saved with the weights
        self.register_buffer(
            "loss_weights",
            timestep_loss_weights(
                self.noise_scheduler.alphas_cumprod,
                config.diffusion_loss_weighting,
                config.prediction_type,
                config.min_snr_gamma,
            ),
            persistent=False,
        )
        self._queues = None
        self.reset()

    # ---- setup -------------------------------------------------------------------------------
    def _resolve_depth_range(self, dataset_stats: dict | None) -> None:
        """Fill depth_min / depth_max (metres) from the depth key's dataset stats when the config has none."""
        cfg = self.config
        if cfg.depth_min is not None:
            return
        key = cfg.depth_key
        stats = (dataset_stats or {}).get(key)
        lo_name, hi_name = ("min", "max") if cfg.depth_range_stat == "min_max" else ("q01", "q99")
        if not stats or lo_name not in stats or hi_name not in stats:
            raise ValueError(
                f"h3dp needs the depth range for layering: set --policy.depth_min and --policy.depth_max (metres), "
                f"or train on a dataset whose stats for {key!r} have {lo_name!r}/{hi_name!r} "
                f"(found stats keys {sorted(stats) if stats else 'none'})"
            )
        scale = DEPTH_UNIT_SCALE[cfg.depth_unit]
        lo = float(np.asarray(stats[lo_name], dtype=np.float64).min()) * scale
        hi = float(np.asarray(stats[hi_name], dtype=np.float64).max()) * scale
        if not hi > lo >= 0:
            raise ValueError(
                f"{key} stats give depth range [{lo}, {hi}] m (depth_unit={cfg.depth_unit!r}): need 0 <= min < max; "
                "set --policy.depth_min/--policy.depth_max"
            )
        if lo == 0.0:
            logger.warning(
                "h3dp: the %s stats start at 0 m (holes / background stored as 0 count in LeRobot's stats), so the "
                "layers span [0, %.3f] m and the workspace may fall into one or two of them; set "
                "--policy.depth_min/--policy.depth_max to the workspace's depth range for sharper layers",
                key,
                hi,
            )
        cfg.depth_min, cfg.depth_max = lo, hi
        logger.info("h3dp depth range from dataset stats (%s): [%.4f, %.4f] m", cfg.depth_range_stat, lo, hi)

    def get_optim_params(self):
        return self.model.parameters()

    @torch.no_grad()
    def update(self) -> None:
        """After each optimizer step: move the EMA, then (``ema_copy_restarted_codes``) give the EMA the
        codes the dead-code restart moved since the last update, instead of a mix of old and new."""
        super().update()
        online = self.model.obs_encoder.quantizer.codebook
        if self.ema is not None and self.config.ema_copy_restarted_codes:
            averaged = self.ema.averaged.obs_encoder.quantizer.codebook
            moved = online.restarted_since_update
            averaged.weight.data[moved] = online.weight.data[moved]
        online.restarted_since_update.zero_()

    def reset(self):
        n = self.config.n_obs_steps
        self._queues = {
            self.config.rgb_key: deque(maxlen=n),
            self.config.depth_key: deque(maxlen=n),
            OBS_STATE: deque(maxlen=n),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }

    # ---- inputs ------------------------------------------------------------------------------
    def _inputs(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        cfg = self.config
        out = []
        for key, unbatched in ((cfg.rgb_key, 3), (cfg.depth_key, 3), (OBS_STATE, 1)):
            if key not in batch:
                hint = (
                    " (depth of camera %r, in metres after DepthToMetresStep)" % cfg.camera
                    if key == cfg.depth_key
                    else ""
                )
                raise KeyError(f"h3dp batch lacks {key!r}{hint}; batch keys: {sorted(batch)}")
            v = batch[key]
            if v.dim() == unbatched + 1:  # no time dim
                v = v.unsqueeze(1)
            if v.dim() != unbatched + 2 or v.shape[1] != cfg.n_obs_steps:
                raise ValueError(
                    f"{key}: expected (B, n_obs_steps={cfg.n_obs_steps}, ...) with {unbatched} trailing dims, "
                    f"got shape {tuple(v.shape)}"
                )
            out.append(v)
        rgb, depth, state = out
        if rgb.shape[2] != 3 or depth.shape[2] != 1 or rgb.shape[-2:] != depth.shape[-2:]:
            raise ValueError(
                f"{cfg.rgb_key} must be (.., 3, H, W) and {cfg.depth_key} (.., 1, H, W) at the same H, W; got "
                f"{tuple(rgb.shape)} and {tuple(depth.shape)}"
            )
        if not torch.isfinite(depth).all():
            raise ValueError(
                f"{cfg.depth_key}: depth has NaN/inf values (run the preprocessor's DepthToMetresStep)"
            )
        return rgb, depth, state

    def _scale_index(self, t: Tensor, training: bool) -> Tensor:
        cfg = self.config
        k = len(cfg.active_scales)
        if not cfg.use_hierarchical_conditioning or (training and cfg.train_on_finest_scale_only):
            return torch.full_like(t, k - 1)
        return scale_for_timestep(t, cfg.num_train_timesteps, k).to(t.device)

    # ---- training ----------------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        cfg = self.config
        rgb, depth, state = self._inputs(batch)
        if ACTION not in batch:
            raise KeyError(f"h3dp training batch lacks {ACTION!r}; batch keys: {sorted(batch)}")
        actions = batch[ACTION]
        if actions.shape[1] != cfg.horizon:
            raise ValueError(f"{ACTION}: expected (B, horizon={cfg.horizon}, A), got {tuple(actions.shape)}")
        conds, q = self.model.conditions(rgb, depth, state)
        b = actions.shape[0]
        noise = torch.randn_like(actions)
        t = torch.randint(0, cfg.num_train_timesteps, (b,), device=actions.device)
        noisy = self.noise_scheduler.add_noise(actions, noise, t)
        k = self._scale_index(t, training=True)
        pred = self.model.unet(noisy, t, conds[torch.arange(b, device=conds.device), k])
        target = noise if cfg.prediction_type == "epsilon" else actions
        err = F.mse_loss(pred, target, reduction="none")
        if cfg.do_mask_loss_for_padding and "action_is_pad" in batch:
            keep = (~batch["action_is_pad"]).unsqueeze(-1).to(err.dtype)
            loss_diff = (err * keep).sum((1, 2)) / (keep.sum((1, 2)) * err.shape[-1]).clamp(min=1)
        else:
            loss_diff = err.mean((1, 2))
        loss_diff = loss_diff * self.loss_weights[t]
        # Quantizer losses are per encoded frame (B * n_obs_steps): average a sample's frames.
        loss_cb = q.loss_codebook.view(b, -1).mean(1)
        loss_commit = q.loss_commitment.view(b, -1).mean(1)
        loss_cons = loss_cb + cfg.consistency_beta * loss_commit
        per_sample = loss_diff + cfg.consistency_alpha * loss_cons
        info = {
            "loss_diffusion": loss_diff.mean().item(),
            "loss_consistency": loss_cons.mean().item(),
            # The codebook and commitment terms have the same value ||f_hat_k - f||^2 (mean over scales);
            # they differ only in where the gradient goes, so one number is logged.
            "vq_reconstruction_mse": loss_cb.mean().item(),
            "codebook_perplexity": q.perplexity.mean().item(),
            "codebook_perplexity_min": q.perplexity.min().item(),
            "codebook_usage": self._usage(q),
            "codebook_restarted": float(q.restarted_codes),
        }
        for i, p in enumerate(q.perplexity.tolist()):
            info[f"codebook_perplexity_l{i}"] = p
        if reduction == "none":
            return per_sample, info
        return per_sample.mean(), info

    def _usage(self, q: QuantizerOutput) -> float:
        """Mean over layers of the fraction of codes used at least once in this batch."""
        idx = torch.cat(q.indices, dim=1)
        v = self.config.codebook_size
        return float(np.mean([torch.unique(idx[i]).numel() / v for i in range(idx.shape[0])]))

    # ---- inference ---------------------------------------------------------------------------
    @torch.no_grad()
    def generate_actions(
        self, rgb: Tensor, depth: Tensor, state: Tensor, noise: Tensor | None = None, scale: int | None = None
    ) -> Tensor:
        """Full chunk (B, horizon, A) from stacked observations; interval k uses scale-k conditions.

        ``scale`` conditions every step on that one scale instead (analysis: ``action_eval``).
        """
        cfg = self.config
        n_scales = len(cfg.active_scales)
        if scale is not None and not 0 <= scale < n_scales:
            raise ValueError(f"scale must index one of the {n_scales} active scales, got {scale}")
        model = self.inference_model
        conds, _ = model.conditions(rgb, depth, state)
        b = rgb.shape[0]
        shape = (b, cfg.horizon, cfg.action_feature.shape[0])
        x = (
            noise.to(conds)
            if noise is not None
            else torch.randn(shape, device=conds.device, dtype=conds.dtype)
        )
        if tuple(x.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(x.shape)}")
        self.noise_scheduler.set_timesteps(cfg.num_inference_steps)
        rows = torch.arange(b, device=conds.device)
        for t in self.noise_scheduler.timesteps:
            tt = t.to(conds.device).long().expand(b)
            k = self._scale_index(tt, training=False) if scale is None else torch.full_like(tt, scale)
            out = model.unet(x, tt, conds[rows, k])
            x = self.noise_scheduler.step(out, t, x).prev_sample
        if cfg.clip_sample:
            x = x.clamp(-cfg.clip_sample_range, cfg.clip_sample_range)
        return x

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """(B, n_action_steps, A) from a batch with a time dim, or from the queues when select_action filled them."""
        keys = (self.config.rgb_key, self.config.depth_key, OBS_STATE)
        if all(len(self._queues[k]) > 0 for k in keys):
            batch = {k: torch.stack(list(self._queues[k]), dim=1) for k in keys}
        rgb, depth, state = self._inputs(batch)
        actions = self.generate_actions(rgb, depth, state, noise=noise)
        start = self.config.n_obs_steps - 1
        return actions[:, start : start + self.config.n_action_steps]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        batch = {k: v for k, v in batch.items() if k != ACTION}
        for key in (self.config.rgb_key, self.config.depth_key, OBS_STATE):
            if key not in batch:
                raise KeyError(f"h3dp observation lacks {key!r}; observation keys: {sorted(batch)}")
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            actions = self.predict_action_chunk(batch, noise=noise)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()
