"""3D Flow Diffusion Policy: scene-flow diffusion over query points, then flow-conditioned action diffusion.

Design choices and their reasons are in the docstring of ``FlowDiffusion3DConfig``.
"""

import json
import math
from collections import deque
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from lerobot_flowpolicies.integration.keys import (
    FLOW_DISPLACEMENTS,
    FLOW_QUERY_POINTS,
    FLOW_VALID,
    OBS_POINT_CLOUD,
    OBS_STATE,
    SCENE_FLOW_KEYS,
)
from lerobot_flowpolicies.integration.pretrained import FlowPolicyPretrained, PaperInfo
from lerobot_flowpolicies.nn.ema import EMA, EMAInference
from lerobot_flowpolicies.nn.noise_schedulers import make_noise_scheduler
from lerobot_flowpolicies.nn.point_encoder import PointNetEncoder, gather_query_features, knn_indices
from lerobot_flowpolicies.nn.unet1d import ConditionalUnet1d, SinusoidalPosEmb
from lerobot_flowpolicies.policies.flow_diffusion.configuration_flow_diffusion import FlowDiffusion3DConfig
from lerobot_flowpolicies.policies.flow_diffusion.flow_viz_hook import flow_renderer
from lerobot_flowpolicies.spatial.geometry import farthest_point_sampling, gather_points

MISSING_FLOW_HELP = (
    "record the dataset with scene-flow labels (`flowpolicies-record ... --scene_flow=true`), for a real-robot "
    "dataset add them from a point tracker's 2D tracks "
    "(`lerobot_flowpolicies.data.flow_from_tracks.add_flow_labels_from_tracks`), "
    "or train the flow-free ablation with `--policy.use_flow=false`"
)


class FlowLabelError(KeyError):
    def __str__(self):  # KeyError would quote the message
        return str(self.args[0])


# ---------------------------------------------------------------------------------------------
# tracked query points (query_points="tracked")
# ---------------------------------------------------------------------------------------------
def advance_queries(query_points: Tensor, displacements: Tensor, steps: int) -> Tensor:
    """Queries (B, M, 3) moved by their first ``steps`` predicted per-step displacements (B, T_f, M, 3):
    where they are once ``steps`` actions of the chunk have been executed."""
    return query_points + displacements[:, :steps].sum(dim=1)


def snap_to_cloud(query_points: Tensor, cloud_xyz: Tensor) -> Tensor:
    """Each query (B, M, 3) replaced by its nearest point of the cloud (B, N, 3): a tracked query stays on
    an observed surface instead of drifting with the flow's errors."""
    nearest = knn_indices(query_points, cloud_xyz, k=1)[..., 0]  # (B, M)
    return gather_points(cloud_xyz, nearest)


def check_query_points_match_recording(config, dataset_meta) -> None:
    """A dataset's flow labels were recorded with per-frame or tracked queries: the policy must match."""
    root = getattr(dataset_meta, "root", None)
    path = None if root is None else Path(root) / "meta" / "flowpolicies_recording.json"
    if not config.use_flow or path is None or not path.is_file():
        return
    recorded = json.loads(path.read_text()).get("flow_query_points", "per_frame")
    if recorded != config.query_points:
        raise ValueError(
            f"the dataset's flow labels were recorded with query points {recorded!r} ({path}), but the policy has "
            f"query_points={config.query_points!r}: set --policy.query_points={recorded}, or record the dataset "
            f"with flowpolicies-record --flow_query_points={config.query_points}"
        )


# ---------------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------------
def _mlp(dims: list[int], final_act: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2 or final_act:
            layers.append(nn.Mish())
    return nn.Sequential(*layers)


class AdaLNBlock(nn.Module):
    """Transformer block over query tokens with adaLN-Zero conditioning (DiT) on a per-sample vector."""

    def __init__(self, dim: int, heads: int, ff_mult: int, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ff = nn.Sequential(
            nn.Linear(dim, dim * ff_mult),
            nn.GELU(approximate="tanh"),
            nn.Dropout(dropout),
            nn.Linear(dim * ff_mult, dim),
        )
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, x: Tensor, cond: Tensor, key_padding_mask: Tensor | None = None) -> Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(cond)[:, None].chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale1) + shift1
        h = self.attn(h, h, h, key_padding_mask=key_padding_mask, need_weights=False)[0]
        x = x + gate1 * h
        h = self.norm2(x) * (1 + scale2) + shift2
        return x + gate2 * self.ff(h)


class QueryFlowDenoiser(nn.Module):
    """Denoiser of the query flow: one token per query point, self-attention across queries.

    noisy flow (B, M, T_f, 3), timestep (B,), per-query condition (B, M, Dq), global condition (B, G)
    -> (B, M, T_f, 3): the predicted noise (epsilon prediction) or clean flow (sample prediction).
    """

    def __init__(
        self,
        flow_horizon: int,
        query_dim: int,
        global_dim: int,
        dim: int,
        layers: int,
        heads: int,
        ff_mult: int,
        dropout: float,
        timestep_embed_dim: int = 128,
    ):
        super().__init__()
        self.flow_horizon = flow_horizon
        self.flow_in = _mlp([flow_horizon * 3, dim, dim])
        self.query_in = _mlp([query_dim, dim, dim])
        self.time_embed = nn.Sequential(
            SinusoidalPosEmb(timestep_embed_dim),
            nn.Linear(timestep_embed_dim, dim),
            nn.Mish(),
            nn.Linear(dim, dim),
        )
        self.global_in = nn.Linear(global_dim, dim)
        self.blocks = nn.ModuleList(AdaLNBlock(dim, heads, ff_mult, dropout) for _ in range(layers))
        self.final_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.head = nn.Linear(dim, flow_horizon * 3)
        nn.init.zeros_(self.final_modulation[-1].weight)
        nn.init.zeros_(self.final_modulation[-1].bias)

    def forward(
        self,
        noisy_flow: Tensor,
        timestep: Tensor,
        query_cond: Tensor,
        global_cond: Tensor,
        query_mask: Tensor | None = None,
    ) -> Tensor:
        batch, num_queries = noisy_flow.shape[:2]
        if timestep.dim() == 0:
            timestep = timestep.expand(batch)
        tokens = self.flow_in(noisy_flow.reshape(batch, num_queries, -1)) + self.query_in(query_cond)
        cond = self.time_embed(timestep.to(noisy_flow.device)) + self.global_in(global_cond)
        padding = None if query_mask is None or bool(query_mask.all()) else ~query_mask.bool()
        for block in self.blocks:
            tokens = block(tokens, cond, key_padding_mask=padding)
        shift, scale = self.final_modulation(cond)[:, None].chunk(2, dim=-1)
        out = self.head(self.final_norm(tokens) * (1 + scale) + shift)
        return out.reshape(batch, num_queries, self.flow_horizon, 3)


class PlanEncoder(nn.Module):
    """Plan embedding: per-query temporal 1D convs over the flow, then global average pooling.

    flow (B, M, T_f, 3) [+ query xyz (B, M, 3) broadcast over time] -> (B, C). Averaging over time
    and over the (valid) queries makes it independent of the query order.
    """

    def __init__(
        self, channels: tuple[int, ...], kernel_size: int, include_query_xyz: bool, n_groups: int = 8
    ):
        super().__init__()
        self.include_query_xyz = include_query_xyz
        layers: list[nn.Module] = []
        prev = 6 if include_query_xyz else 3
        for i, ch in enumerate(channels):
            layers.append(nn.Conv1d(prev, ch, kernel_size, padding=kernel_size // 2))
            if i < len(channels) - 1:
                layers += [nn.GroupNorm(math.gcd(n_groups, ch), ch), nn.Mish()]
            prev = ch
        self.convs = nn.Sequential(*layers)
        self.out_dim = prev

    def forward(
        self, flow: Tensor, query_points: Tensor | None = None, query_mask: Tensor | None = None
    ) -> Tensor:
        batch, num_queries, horizon, _ = flow.shape
        x = flow
        if self.include_query_xyz:
            if query_points is None:
                raise ValueError("PlanEncoder(include_query_xyz=True) needs the query points")
            x = torch.cat([flow, query_points[:, :, None, :3].expand(-1, -1, horizon, -1)], dim=-1)
        h = self.convs(x.reshape(batch * num_queries, horizon, -1).transpose(1, 2))  # (B*M, C, T_f)
        per_query = h.mean(dim=-1).reshape(batch, num_queries, -1)
        if query_mask is None:
            return per_query.mean(dim=1)
        w = query_mask.to(per_query.dtype)[..., None]
        return (per_query * w).sum(dim=1) / w.sum(dim=1).clamp(min=1.0)


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------
class FlowDiffusion3DModel(nn.Module):
    """All trainable parts (no queues, no EMA): encoder, query encoder, flow denoiser, plan encoder, U-Net."""

    def __init__(self, config: FlowDiffusion3DConfig):
        super().__init__()
        self.config = config
        cfg = config
        self.point_encoder = PointNetEncoder(
            cfg.point_cloud_channels, cfg.pointnet_hidden_dims, cfg.encoder_output_dim
        )
        self.state_mlp = _mlp([cfg.state_dim, *cfg.state_mlp_dims])
        self.obs_feature_dim = (cfg.encoder_output_dim + cfg.state_mlp_dims[-1]) * cfg.n_obs_steps
        cond_dim = self.obs_feature_dim
        if cfg.use_flow:
            self.query_encoder = _mlp(
                [self.point_encoder.local_dim + 3, cfg.query_feature_dim, cfg.query_feature_dim]
            )
            self.flow_denoiser = QueryFlowDenoiser(
                cfg.flow_horizon,
                cfg.query_feature_dim,
                self.obs_feature_dim,
                cfg.flow_transformer_dim,
                cfg.flow_transformer_layers,
                cfg.flow_transformer_heads,
                cfg.flow_transformer_ff_mult,
                cfg.flow_dropout,
                cfg.diffusion_step_embed_dim,
            )
            self.plan_encoder = PlanEncoder(
                cfg.plan_conv_channels, cfg.plan_conv_kernel_size, cfg.plan_include_query_xyz, cfg.n_groups
            )
            cond_dim += self.plan_encoder.out_dim
        self.action_unet = ConditionalUnet1d(
            cfg.action_dim,
            cond_dim,
            tuple(cfg.down_dims),
            cfg.kernel_size,
            cfg.n_groups,
            cfg.diffusion_step_embed_dim,
        )
        # metres per normalized flow unit; overwritten from dataset stats or by the loaded checkpoint
        self.register_buffer("flow_scale", torch.tensor([float(cfg.flow_scale)]))
        self.flow_scheduler = self._scheduler()
        self.action_scheduler = self._scheduler()

    def _scheduler(self):
        c = self.config
        return make_noise_scheduler(
            c.noise_scheduler_type,
            c.num_train_timesteps,
            c.beta_schedule,
            c.prediction_type,
            c.clip_sample,
            c.clip_sample_range,
            c.beta_start,
            c.beta_end,
        )

    def set_flow_scale_from_stats(self, dataset_stats: dict | None) -> None:
        """Isotropic flow scale (metres per unit) from the displacement stats; see the config docstring."""
        cfg = self.config
        if not cfg.use_flow or cfg.flow_normalization == "constant" or not dataset_stats:
            return
        stats = dataset_stats.get(FLOW_DISPLACEMENTS) or {}
        lo_key, hi_key, margin = "min", "max", 1.0
        if cfg.flow_normalization == "quantile" and "q01" in stats and "q99" in stats:
            lo_key, hi_key, margin = "q01", "q99", cfg.flow_quantile_margin
        if lo_key not in stats or hi_key not in stats:
            return
        lo = torch.as_tensor(stats[lo_key], dtype=torch.float32).abs().max()
        hi = torch.as_tensor(stats[hi_key], dtype=torch.float32).abs().max()
        self.flow_scale.fill_(max(margin * float(torch.maximum(lo, hi)), cfg.flow_scale_min))

    # -- observation encoding ------------------------------------------------------------
    def encode_observations(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """-> global feature (B, obs_feature_dim), current cloud (B, N, C), its local features (B, N, D)."""
        cloud = batch[OBS_POINT_CLOUD]  # (B, S, N, C)
        state = batch[OBS_STATE]  # (B, S, state_dim)
        glob, local = self.point_encoder(cloud)  # (B, S, E), (B, S, N, D)
        feats = torch.cat([glob, self.state_mlp(state)], dim=-1)
        return feats.flatten(1), cloud[:, -1], local[:, -1]

    def query_features(self, query_points: Tensor, cloud: Tensor, local: Tensor) -> Tensor:
        c = self.config
        pooled = gather_query_features(
            query_points, cloud, local, min(c.query_knn, cloud.shape[1]), c.query_pooling
        )
        return self.query_encoder(torch.cat([pooled, query_points[..., :3]], dim=-1))

    # -- diffusion helpers ---------------------------------------------------------------
    def _noise_pair(self, clean: Tensor, scheduler) -> tuple[Tensor, Tensor, Tensor]:
        noise = torch.randn_like(clean)
        t = torch.randint(0, scheduler.config.num_train_timesteps, (clean.shape[0],), device=clean.device)
        return scheduler.add_noise(clean, noise, t), noise, t

    def _target(self, clean: Tensor, noise: Tensor) -> Tensor:
        return clean if self.config.prediction_type == "sample" else noise

    def sample_flow(
        self,
        query_cond: Tensor,
        global_cond: Tensor,
        query_mask: Tensor | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Reverse DDIM over the normalized flow -> (B, M, T_f, 3)."""
        batch, num_queries = query_cond.shape[:2]
        shape = (batch, num_queries, self.config.flow_horizon, 3)
        sample = (
            noise if noise is not None else torch.randn(shape, device=query_cond.device, generator=generator)
        )
        sched = self.flow_scheduler
        sched.set_timesteps(self.config.num_inference_steps)
        for t in sched.timesteps:
            out = self.flow_denoiser(
                sample, t.to(sample.device).expand(batch), query_cond, global_cond, query_mask
            )
            sample = sched.step(out, t, sample, generator=generator).prev_sample
        return sample

    def sample_actions(
        self, cond: Tensor, noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        batch = cond.shape[0]
        shape = (batch, self.config.horizon, self.config.action_dim)
        sample = noise if noise is not None else torch.randn(shape, device=cond.device, generator=generator)
        sched = self.action_scheduler
        sched.set_timesteps(self.config.num_inference_steps)
        for t in sched.timesteps:
            out = self.action_unet(sample, t.to(sample.device).expand(batch), cond)
            sample = sched.step(out, t, sample, generator=generator).prev_sample
        return sample

    # -- training ------------------------------------------------------------------------
    def compute_loss(self, batch: dict[str, Tensor], predicted_flow_prob: float = 0.0) -> tuple[Tensor, dict]:
        cfg = self.config
        global_cond, cloud, local = self.encode_observations(batch)
        info: dict[str, float] = {}
        cond = global_cond
        loss = torch.zeros((), device=global_cond.device)
        if cfg.use_flow:
            query_points, flow_gt, valid = self.flow_targets(batch)
            flow_global, flow_local = global_cond, local
            if not cfg.flow_loss_trains_encoder:
                flow_global, flow_local = global_cond.detach(), local.detach()
            query_cond = self.query_features(query_points, cloud, flow_local)
            noisy, noise, t = self._noise_pair(flow_gt, self.flow_scheduler)
            pred = self.flow_denoiser(noisy, t, query_cond, flow_global)
            err = (pred - self._target(flow_gt, noise)).abs() * valid[..., None]
            flow_loss = err.sum() / (valid.sum() * 3).clamp(min=1.0)
            loss = loss + cfg.flow_loss_weight * flow_loss
            info["flow_loss"] = float(flow_loss.detach())
            plan_flow = flow_gt
            if predicted_flow_prob > 0:
                use_pred = torch.rand(flow_gt.shape[0], device=flow_gt.device) < predicted_flow_prob
                if bool(use_pred.any()):
                    with torch.no_grad():
                        sampled = self.sample_flow(
                            query_cond.detach()[use_pred], global_cond.detach()[use_pred]
                        )
                    plan_flow = flow_gt.clone()
                    plan_flow[use_pred] = sampled
                info["predicted_flow_fraction"] = float(use_pred.float().mean())
            cond = torch.cat([global_cond, self.plan_encoder(plan_flow, query_points)], dim=-1)

        actions = batch[ACTION]
        noisy, noise, t = self._noise_pair(actions, self.action_scheduler)
        pred = self.action_unet(noisy, t, cond)
        err = (pred - self._target(actions, noise)).abs()
        if cfg.do_mask_loss_for_padding and "action_is_pad" in batch:
            keep = (~batch["action_is_pad"].bool()).to(err.dtype)[..., None]
            action_loss = (err * keep).sum() / (keep.sum() * err.shape[-1]).clamp(min=1.0)
        else:
            action_loss = err.mean()
        loss = loss + cfg.action_loss_weight * action_loss
        info["action_loss"] = float(action_loss.detach())
        return loss, info

    def flow_targets(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Recorder labels of the current frame -> query points (B, M, 3), normalized flow (B, M, T_f, 3), valid (B, M, T_f)."""
        cfg = self.config
        missing = [k for k in SCENE_FLOW_KEYS if k not in batch]
        if missing:
            raise FlowLabelError(
                f"3dfdp training needs the scene-flow labels {list(SCENE_FLOW_KEYS)}; the batch lacks {missing}: "
                + MISSING_FLOW_HELP
            )
        queries, disp, valid = batch[FLOW_QUERY_POINTS], batch[FLOW_DISPLACEMENTS], batch[FLOW_VALID]
        m, tf = cfg.num_query_points, cfg.flow_horizon
        # With n_obs_steps the dataset adds a time dim; the label of the current frame is the last.
        if queries.dim() == 4:
            queries, disp, valid = queries[:, -1], disp[:, -1], valid[:, -1]
        if queries.dim() != 3 or queries.shape[1:] != (m, 3):
            raise ValueError(
                f"{FLOW_QUERY_POINTS!r}: expected (B, [n_obs_steps,] M={m}, 3), got {tuple(batch[FLOW_QUERY_POINTS].shape)}"
                " (set --policy.num_query_points to the recorder's M)"
            )
        if disp.dim() != 4 or disp.shape[1:] != (tf, m, 3):
            raise ValueError(
                f"{FLOW_DISPLACEMENTS!r}: expected (B, [n_obs_steps,] T_f={tf}, M={m}, 3), "
                f"got {tuple(batch[FLOW_DISPLACEMENTS].shape)} (set --policy.flow_horizon to the recorder's T_f)"
            )
        if valid.shape[1:] != (tf, m):
            raise ValueError(
                f"{FLOW_VALID!r}: expected (B, [n_obs_steps,] {tf}, {m}), got {tuple(batch[FLOW_VALID].shape)}"
            )
        valid = valid.to(disp.dtype).transpose(1, 2)  # (B, M, T_f)
        flow = disp.transpose(1, 2) / self.flow_scale  # (B, M, T_f, 3)
        if cfg.clip_sample:
            flow = flow.clamp(-cfg.clip_sample_range, cfg.clip_sample_range)
        return queries.float(), flow * valid[..., None], valid

    # -- inference -----------------------------------------------------------------------
    @torch.no_grad()
    def generate(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        flow_noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        query_points: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Tensor] | None]:
        """-> action chunk (B, horizon, action_dim) normalized, and the predicted flow (metres) or None.

        ``query_points`` (B, M, 3): where to predict the flow (tracked queries); None = FPS on the current cloud.
        """
        cfg = self.config
        global_cond, cloud, local = self.encode_observations(batch)
        cond, flow_out = global_cond, None
        if cfg.use_flow:
            if query_points is None:
                idx, mask = farthest_point_sampling(cloud[..., :3], cfg.num_query_points)
                query_points = gather_points(cloud[..., :3], idx)
            else:
                mask = torch.ones(query_points.shape[:2], dtype=torch.bool, device=query_points.device)
            query_cond = self.query_features(query_points, cloud, local)
            flow = self.sample_flow(query_cond, global_cond, mask, noise=flow_noise, generator=generator)
            cond = torch.cat([global_cond, self.plan_encoder(flow, query_points, mask)], dim=-1)
            flow_out = {
                "query_points": query_points,
                "displacements": flow.transpose(1, 2) * self.flow_scale,  # (B, T_f, M, 3) metres
                "query_mask": mask,
            }
        return self.sample_actions(cond, noise=noise, generator=generator), flow_out


# ---------------------------------------------------------------------------------------------
# the policy
# ---------------------------------------------------------------------------------------------
class FlowDiffusion3DPolicy(EMAInference, FlowPolicyPretrained, PreTrainedPolicy):
    """LeRobot policy wrapper: observation queues, action chunking, EMA, flow-label checks."""

    config_class = FlowDiffusion3DConfig
    name = "3dfdp"
    paper = PaperInfo(
        title="3D Flow Diffusion Policy: Visuomotor Policy Learning via Generating Flow in 3D Space",
        authors=(
            "Sangjun Noh",
            "Dongwoo Nam",
            "Kangmin Kim",
            "Geonhyup Lee",
            "Yeonguk Yu",
            "Raeyoung Kang",
            "Kyoobin Lee",
        ),
        year=2025,
        arxiv_id="2509.18676",
    )

    def __init__(
        self, config: FlowDiffusion3DConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs
    ):
        super().__init__(config)
        config.validate_features()
        self.config = config
        if config.use_flow and dataset_meta is not None:
            missing = [k for k in SCENE_FLOW_KEYS if k not in dataset_meta.features]
            if missing:
                raise FlowLabelError(
                    f"the dataset {getattr(dataset_meta, 'repo_id', '')!r} has no scene-flow labels {missing}, "
                    "which 3dfdp training needs: " + MISSING_FLOW_HELP
                )
        self.model = FlowDiffusion3DModel(config)
        self.model.set_flow_scale_from_stats(dataset_stats)
        # Optimizer steps so far: drives the flow-source schedule (the EMA keeps its own count).
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        self.ema = (
            EMA(
                self.model,
                power=config.ema_power,
                inv_gamma=config.ema_inv_gamma,
                min_decay=config.ema_min_decay,
                max_decay=config.ema_max_decay,
                update_after_step=config.ema_update_after_step,
            )
            if config.use_ema
            else None
        )
        if dataset_meta is not None:
            check_query_points_match_recording(config, dataset_meta)
        self.last_flow: dict[str, Tensor] | None = None
        self._flow_viz_count = 0
        self.reset()

    def get_optim_params(self):
        return self.model.parameters()

    def reset(self):
        self._queues = {
            OBS_STATE: deque(maxlen=self.config.n_obs_steps),
            OBS_POINT_CLOUD: deque(maxlen=self.config.n_obs_steps),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }
        # query_points="tracked": where the queries went after the last chunk (None: FPS on the next frame)
        self._tracked_queries: Tensor | None = None

    # -- EMA -------------------------------------------------------------------------------
    @torch.no_grad()
    def update(self):
        """Called by lerobot-train after every optimizer step: counts steps (the flow-source schedule) and moves the EMA copy."""
        self.num_updates += 1
        super().update()

    # -- input checks --------------------------------------------------------------------
    def _check_inputs(self, batch: dict[str, Tensor], with_time: bool) -> None:
        cfg = self.config
        for key in (OBS_POINT_CLOUD, OBS_STATE):
            if key not in batch:
                hint = (
                    " (built from depth by the preprocessor: run the batch through the policy preprocessor)"
                    if key == OBS_POINT_CLOUD and cfg.point_cloud_cameras
                    else ""
                )
                raise KeyError(f"3dfdp input {key!r} missing{hint}; batch keys: {sorted(batch)}")
        cloud = batch[OBS_POINT_CLOUD]
        expected = 4 if with_time else 3
        if cloud.dim() != expected or cloud.shape[-1] < cfg.point_cloud_channels:
            layout = "(B, n_obs_steps, N, C)" if with_time else "(B, N, C)"
            raise ValueError(
                f"{OBS_POINT_CLOUD!r}: expected {layout} with C >= {cfg.point_cloud_channels} "
                f"(xyz metres{' + rgb' if cfg.use_point_cloud_rgb else ''}), got shape {tuple(cloud.shape)}"
            )
        if with_time and cloud.shape[1] != cfg.n_obs_steps:
            raise ValueError(
                f"{OBS_POINT_CLOUD!r}: expected n_obs_steps={cfg.n_obs_steps} frames, got {cloud.shape[1]}"
            )
        if cfg.use_flow and cloud.shape[-2] < cfg.num_query_points:
            raise ValueError(
                f"{OBS_POINT_CLOUD!r} has {cloud.shape[-2]} points, fewer than num_query_points={cfg.num_query_points}"
            )

    def _time_batch(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        batch = dict(batch)
        if batch[OBS_STATE].dim() == 2:  # n_obs_steps == 1 datasets may come without a time dim
            batch[OBS_STATE] = batch[OBS_STATE][:, None]
        if batch[OBS_POINT_CLOUD].dim() == 3:
            batch[OBS_POINT_CLOUD] = batch[OBS_POINT_CLOUD][:, None]
        return batch

    # -- LeRobot API -----------------------------------------------------------------------
    def predicted_flow_probability(self) -> float:
        c = self.config
        if not c.use_flow or c.action_flow_source == "ground_truth":
            return 0.0
        if c.action_flow_source == "predicted":
            return 1.0
        step = int(self.num_updates)
        span = c.flow_schedule_end_step - c.flow_schedule_start_step
        ramp = (
            float(step >= c.flow_schedule_end_step)
            if span == 0
            else (step - c.flow_schedule_start_step) / span
        )
        return c.flow_schedule_max_prob * min(max(ramp, 0.0), 1.0)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        if OBS_POINT_CLOUD in batch and batch[OBS_POINT_CLOUD].dim() == 3 and self.config.n_obs_steps == 1:
            batch = self._time_batch(batch)
        self._check_inputs(batch, with_time=True)
        prob = (
            self.predicted_flow_probability()
            if self.training
            else (0.0 if self.config.action_flow_source == "ground_truth" else 1.0)
        )
        loss, info = self.model.compute_loss(batch, predicted_flow_prob=prob)
        info["predicted_flow_prob"] = prob
        return loss, info

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        flow_noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        query_points: Tensor | None = None,
        **kwargs,
    ) -> Tensor:
        """(B, n_action_steps, action_dim) normalized actions from the current step on.

        Uses the filled observation queues when ``select_action`` populated them, else the batch
        itself (B, n_obs_steps, ...) as a dataloader gives it. ``query_points`` (B, M, 3): the flow's
        query points (None: FPS on the current cloud).
        """
        if len(self._queues[OBS_STATE]) > 0:
            batch = {k: torch.stack(list(self._queues[k]), dim=1) for k in (OBS_STATE, OBS_POINT_CLOUD)}
        else:
            batch = self._time_batch({k: batch[k] for k in (OBS_STATE, OBS_POINT_CLOUD) if k in batch})
        self._check_inputs(batch, with_time=True)
        actions, flow = self.inference_model.generate(
            batch, noise=noise, flow_noise=flow_noise, generator=generator, query_points=query_points
        )
        self.last_flow = None if flow is None else {**flow, "point_cloud": batch[OBS_POINT_CLOUD][:, -1]}
        if flow is not None and self.config.flow_viz_dir:
            self._log_flow_viz()
        start = self.config.n_obs_steps - 1
        return actions[:, start : start + self.config.n_action_steps]

    @torch.no_grad()
    def select_action(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        flow_noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> Tensor:
        """One action (B, action_dim); a new chunk is generated every ``n_action_steps`` calls."""
        batch = {k: v for k, v in batch.items() if k != ACTION}
        self._check_inputs(batch, with_time=False)
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            tracking = self.config.use_flow and self.config.query_points == "tracked"
            queries = None
            if tracking and self._tracked_queries is not None:
                queries = snap_to_cloud(self._tracked_queries, self._queues[OBS_POINT_CLOUD][-1][..., :3])
            actions = self.predict_action_chunk(
                batch, noise=noise, flow_noise=flow_noise, generator=generator, query_points=queries
            )
            if tracking:
                self._tracked_queries = advance_queries(
                    self.last_flow["query_points"],
                    self.last_flow["displacements"],
                    self.config.n_action_steps,
                )
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()

    def _log_flow_viz(self) -> None:
        self._flow_viz_count += 1
        if (self._flow_viz_count - 1) % self.config.flow_viz_every:
            return
        render = flow_renderer()  # the drawing is a viewer's (tools/flow_viz.py), installed from above
        out_dir = Path(self.config.flow_viz_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        render(
            self.last_flow,
            out_dir / f"flow_{self._flow_viz_count:05d}.png",
            f"3dfdp predicted flow, chunk {self._flow_viz_count}",
        )
