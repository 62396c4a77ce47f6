"""3D FlowMatch Actor policy (Gkanatsios et al., 2025): the LeRobot wrapper and the network.

Pipeline per observation:
  RGB of each camera -> ResNet + FPN (stride 8) -> one token per patch, lifted to the 3D point of the
  patch (depth pooled to the feature grid + calibration) -> density-biased (or FPS) subset of tokens.
  Proprio: nhist end-effector poses per arm = learned queries placed at those poses, attending to the
  scene -> MLP -> added to the flow-time embedding = the AdaLN signal.
Per denoising step:
  trajectory tokens (Linear of normalised xyz [+ 6D rotation], + arm and step embeddings), each placed
  at the 3D point it stands for -> 2 cross-attention layers to all scene tokens -> 4 self-attention layers
  over trajectory + sampled scene tokens -> position / rotation heads (2 more self-attention layers each)
  and a gripper head, all with 3D rotary attention.
"""

import math
from collections import deque

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from lerobot_flowpolicies.integration import keys
from lerobot_flowpolicies.integration.pretrained import FlowPolicyPretrained, PaperInfo
from lerobot_flowpolicies.nn.ema import EMA, EMAInference
from lerobot_flowpolicies.nn.image_backbones import ImageFeaturePyramid
from lerobot_flowpolicies.nn.rotary3d import RotaryPositionEncoding3D, RotaryTransformer
from lerobot_flowpolicies.policies.flowmatch_actor.action_filters import ChunkEnsembler, smooth_positions
from lerobot_flowpolicies.policies.flowmatch_actor.configuration_flowmatch_actor import (
    ACTION_PER_ARM,
    EE_POSE_PER_ARM,
    FlowMatchActor3DConfig,
    FlowMatchActorInputError,
)
from lerobot_flowpolicies.policies.flowmatch_actor.language import (
    InstructionEncoder,
    LanguageAttention,
    batch_instructions,
)
from lerobot_flowpolicies.spatial import geometry
from lerobot_flowpolicies.spatial.calibration import parse_calibration
from lerobot_flowpolicies.spatial.rotations import (
    orthonormalize_rotation_6d,
    quaternion_to_6d,
    rotation_6d_to_quaternion,
)

ACTION_IS_PAD = "action_is_pad"


# ---------------------------------------------------------------------------------------------
# Small pure functions (unit-tested on their own)
# ---------------------------------------------------------------------------------------------
def sinusoidal_embedding(x: Tensor, dim: int) -> Tensor:
    """(N,) -> (N, dim) sin/cos features with geometric frequencies 1 ... 1e-4 (as the authors)."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(10000.0) * torch.arange(half, device=x.device, dtype=torch.float32) / max(half - 1, 1)
    )
    angle = x.float()[:, None] * freqs[None]
    return torch.cat([angle.sin(), angle.cos()], dim=-1)


def density_biased_sampling(features: Tensor, num_samples: int, valid: Tensor | None = None, k: int = 8):
    """Keep the ``num_samples`` tokens of (B, N, C) features that are sparsest in feature space.

    Sparsity = mean L2 feature distance to the ``k`` nearest other valid tokens (the token itself is
    excluded). Invalid tokens are never neighbours and are picked last. Returns indices (B, S) and a
    mask (B, S) of picks that are real tokens.
    """
    batch, n, _ = features.shape
    if valid is None:
        valid = torch.ones(batch, n, dtype=torch.bool, device=features.device)
    with torch.no_grad():
        dist = torch.cdist(features.float(), features.float())
        blocked = ~valid[:, None, :] | torch.eye(n, dtype=torch.bool, device=features.device)[None]
        dist = dist.masked_fill(blocked, float("inf"))
        k_eff = max(1, min(k, n - 1))
        knn = dist.topk(k_eff, dim=-1, largest=False).values
        # fewer than k valid neighbours: average the real ones and count the token as isolated
        finite = torch.isfinite(knn)
        mean = torch.where(finite, knn, torch.zeros_like(knn)).sum(-1) / finite.sum(-1).clamp_min(1)
        score = torch.where(finite.all(-1), mean, torch.full_like(mean, float("inf")))
        score = score.masked_fill(~valid, float("-inf"))
        idx = score.topk(min(num_samples, n), dim=-1).indices
    return idx, torch.gather(valid, 1, idx)


def depth_to_feature_grid(depth: Tensor, intrinsics: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Pool metric depth (B, 1, H, W) to a (h, w) feature grid and rescale K to match.

    Each cell takes the mean of its valid (> 0) pixels (0 when it has none). A cell of ``s`` pixels
    is centred at pixel ``s * u' + (s - 1) / 2``, so fx' = fx / s and cx' = (cx - (s - 1) / 2) / s.
    """
    h, w = size
    height, width = depth.shape[-2:]
    valid = (depth > 0).float()
    total = F.adaptive_avg_pool2d(depth * valid, (h, w))
    count = F.adaptive_avg_pool2d(valid, (h, w))
    pooled = torch.where(count > 0, total / count.clamp_min(1e-8), torch.zeros_like(total))
    sx, sy = width / w, height / h
    k = intrinsics.clone().float()
    k[..., 0, 0] = intrinsics[..., 0, 0] / sx
    k[..., 0, 1] = intrinsics[..., 0, 1] / sx
    k[..., 0, 2] = (intrinsics[..., 0, 2] - (sx - 1) / 2) / sx
    k[..., 1, 1] = intrinsics[..., 1, 1] / sy
    k[..., 1, 2] = (intrinsics[..., 1, 2] - (sy - 1) / 2) / sy
    return pooled, k


def integrate_delta_positions(start_xyz: Tensor, deltas: Tensor, scale: float) -> Tensor:
    """Positions reached by delta actions: start (B, 3) + scale * cumsum(deltas (B, T, 3)) -> (B, T, 3)."""
    return start_xyz[:, None, :] + scale * torch.cumsum(deltas, dim=1)


def positions_to_step_deltas(positions: Tensor, start: Tensor) -> Tensor:
    """Per-step deltas p_t - p_{t-1} of positions (B, T, ...) with p_{-1} = start (B, ...): the inverse of
    ``integrate_delta_positions`` with scale 1 (the authors' relative trajectories)."""
    previous = torch.cat([start[:, None], positions[:, :-1]], dim=1)
    return positions - previous


def rectified_flow_interpolate(x: Tensor, noise: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """z_t = (1 - t) x + t eps and the velocity target eps - x (t: (B,), broadcast over the rest)."""
    tt = t.view((-1,) + (1,) * (x.dim() - 1))
    return (1 - tt) * x + tt * noise, noise - x


def euler_step(z: Tensor, velocity: Tensor, t: float, t_next: float) -> Tensor:
    """One Euler step of dz/dt = v from t down to t_next (< t)."""
    return z - (t - t_next) * velocity


def _mlp(dim: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, out))


def _last_frame(x: Tensor, unbatched_ndim: int) -> Tensor:
    """(B, T, ...) -> (B, ...) when the dataset added a time dim (n_obs_steps > 1)."""
    return x[:, -1] if x.dim() == unbatched_ndim + 2 else x


# ---------------------------------------------------------------------------------------------
# The network
# ---------------------------------------------------------------------------------------------
class FlowMatchActor3DModel(nn.Module):
    def __init__(self, config: FlowMatchActor3DConfig):
        super().__init__()
        self.config = config
        self.mode = config.resolved_action_mode()
        self.num_arms = config.num_arms
        self.use_rotation = self.mode != "delta_xyz"
        self.cameras = config.camera_names()
        self.traj_dim = 3 + (6 if self.use_rotation else 0)
        c, heads = config.embedding_dim, config.num_attn_heads
        dropouts = {"dropout": config.dropout, "attention_dropout": config.attention_dropout}
        self.dim = c

        self.backbone = ImageFeaturePyramid(
            config.backbone,
            c,
            config.feature_stride,
            config.pretrained_backbone_weights,
            config.backbone_num_stages,
            config.freeze_backbone,
            config.use_group_norm,
        )
        self.rotary = RotaryPositionEncoding3D(c, heads, config.rotary_base, config.rotary_max_frequency)

        n_prop = config.n_obs_steps * self.num_arms
        self.proprio_queries = nn.Embedding(n_prop, c)
        self.proprio_pose = nn.Linear(7, c) if config.proprio_use_pose else None
        self.proprio_attn = RotaryTransformer(
            config.num_proprio_attn_layers, c, heads, c, use_adaln=False, **dropouts
        )
        self.proprio_mlp = nn.Sequential(nn.Linear(c * n_prop, c), nn.ReLU(), nn.Linear(c, c))
        self.time_mlp = nn.Sequential(nn.Linear(c, c), nn.ReLU(), nn.Linear(c, c))

        self.traj_encoder = nn.Linear(self.traj_dim, c)
        self.arm_embed = nn.Embedding(self.num_arms, c) if self.num_arms > 1 else None
        self.cross_attn = RotaryTransformer(
            config.num_cross_attn_layers, c, heads, c, **dropouts, use_adaln=True
        )
        self.self_attn = RotaryTransformer(
            config.num_self_attn_layers, c, heads, c, **dropouts, use_adaln=True, is_self=True
        )
        self.position_attn = RotaryTransformer(
            config.num_head_attn_layers, c, heads, c, **dropouts, use_adaln=True, is_self=True
        )
        self.position_proj = nn.Linear(c, c)
        self.position_head = _mlp(c, 3)
        self.gripper_head = _mlp(c, 1)
        if self.use_rotation:
            self.rotation_attn = RotaryTransformer(
                config.num_head_attn_layers, c, heads, c, **dropouts, use_adaln=True, is_self=True
            )
            self.rotation_proj = nn.Linear(c, c)
            self.rotation_head = _mlp(c, 6)

        if (
            config.use_language
        ):  # the authors' two instruction paths, from-scratch text features (language.py)
            self.instruction_encoder = InstructionEncoder(
                c,
                heads,
                config.text_vocab_size,
                config.max_instruction_tokens,
                config.num_text_layers,
                config.dropout,
            )
            self.scene_language_attn = LanguageAttention(
                config.num_vis_instr_attn_layers, c, heads, config.dropout
            )
            self.traj_language_attn = LanguageAttention(1, c, heads, config.dropout)

        # Position normaliser (the authors' "workspace normalizer"): set from dataset stats, saved with weights.
        self.register_buffer("pos_min", -torch.ones(3))
        self.register_buffer("pos_max", torch.ones(3))
        self.register_buffer("normalizer_ready", torch.zeros(()))
        lo_hi = config.gripper_range or ([-1.0, 1.0] if self.mode == "delta_xyz" else [0.0, 1.0])
        self.register_buffer("gripper_lo_hi", torch.tensor(lo_hi, dtype=torch.float32))

        self._fixed_calibration = None
        if config.calibration is not None:  # resolved from calibration_file by validate_features
            self._fixed_calibration = parse_calibration(config.calibration)
            missing = [cam for cam in self.cameras if cam not in self._fixed_calibration]
            if missing:
                raise FlowMatchActorInputError(
                    f"{config.calibration_file or 'calibration'}: no calibration for camera(s) {missing}; "
                    f"it has {sorted(self._fixed_calibration)}"
                )

        if config.noise_model == "ddpm":
            from lerobot_flowpolicies.nn.noise_schedulers import make_noise_scheduler

            # the authors' pair: scaled-linear betas for positions, cosine for rotations; epsilon target
            self.position_scheduler = make_noise_scheduler(
                "DDPM", config.num_train_timesteps, "scaled_linear", "epsilon", clip_sample=True
            )
            self.rotation_scheduler = make_noise_scheduler(
                "DDPM", config.num_train_timesteps, "squaredcos_cap_v2", "epsilon", clip_sample=True
            )

    # -- normalisation ---------------------------------------------------------------------------
    def set_normalizer_from_stats(self, dataset_stats: dict) -> None:
        stats = dataset_stats.get(keys.ACTION) if dataset_stats else None
        if not stats or "min" not in stats or "max" not in stats:
            raise FlowMatchActorInputError(
                f"dataset stats must contain '{keys.ACTION}' min/max to set the position normaliser; "
                f"found {sorted(stats) if stats else None}"
            )
        lo = torch.as_tensor(stats["min"], dtype=torch.float32).flatten()
        hi = torch.as_tensor(stats["max"], dtype=torch.float32).flatten()
        if self.mode == "delta_xyz":
            lo, hi = lo[:3], hi[:3]
            margin = self.config.delta_margin_fraction * (hi - lo).clamp_min(1e-3)
        elif self.config.relative_positions:  # offsets / per-step deltas from the end-effector: a fixed box
            offsets = self.config.relative_position_mode == "offsets"
            hi = torch.full(
                (3,), self.config.relative_position_range if offsets else self.config.relative_delta_range
            )
            lo, margin = -hi, torch.zeros(3)
        else:
            per = lo.numel() // self.num_arms
            lo = lo.view(self.num_arms, per)[:, :3].min(dim=0).values
            hi = hi.view(self.num_arms, per)[:, :3].max(dim=0).values
            margin = torch.full_like(lo, self.config.workspace_margin)
        lo, hi = lo - margin, hi + margin
        hi = torch.maximum(hi, lo + 1e-3)
        self.pos_min.copy_(lo)
        self.pos_max.copy_(hi)
        self.normalizer_ready.fill_(1.0)

    def _check_normalizer(self):
        if float(self.normalizer_ready) != 1.0:
            raise RuntimeError(
                "3dfa position normaliser is unset: build the policy with dataset_stats (lerobot-train does) "
                "or load a trained checkpoint with from_pretrained"
            )

    def normalize_pos(self, x: Tensor) -> Tensor:
        return (x - self.pos_min) / (self.pos_max - self.pos_min) * 2 - 1

    def unnormalize_pos(self, x: Tensor) -> Tensor:
        return (x + 1) / 2 * (self.pos_max - self.pos_min) + self.pos_min

    # -- actions <-> internal trajectory ----------------------------------------------------------
    def _current_position(self, ee_now: Tensor | None) -> Tensor:
        if ee_now is None:
            raise ValueError("relative_positions=true needs the current end-effector position (ee_now)")
        return ee_now

    def encode_positions(self, pos: Tensor, ee_now: Tensor | None) -> Tensor:
        """World positions (B, T, arms, 3) -> what is denoised: world points, offsets from ``ee_now``
        (B, arms, 3) or per-step deltas from it (``relative_positions`` / ``relative_position_mode``)."""
        if not self.config.relative_positions:  # never set with delta_xyz (validate_features rejects it)
            return pos
        now = self._current_position(ee_now)
        if self.config.relative_position_mode == "deltas":
            return positions_to_step_deltas(pos, now)
        return pos - now[:, None]

    def decode_positions(self, rel: Tensor, ee_now: Tensor | None) -> Tensor:
        """The inverse of ``encode_positions``: unnormalised (B, T, arms, 3) -> world positions."""
        if not self.config.relative_positions:
            return rel
        now = self._current_position(ee_now)
        if self.config.relative_position_mode == "deltas":
            return now[:, None] + torch.cumsum(rel, dim=1)
        return rel + now[:, None]

    def actions_to_trajectory(self, action: Tensor, ee_now: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(B, T, action_dim) -> normalised trajectory (B, T, arms, 3 [+6]) and gripper target in [0, 1].

        ``ee_now`` (B, arms, 3): the current end-effector positions, needed with ``relative_positions``.
        """
        lo, hi = self.gripper_lo_hi
        b, t, _ = action.shape
        per_arm = action.view(b, t, self.num_arms, -1)
        pos = self.normalize_pos(self.encode_positions(per_arm[..., :3], ee_now))
        if self.mode == "delta_xyz":
            traj = pos
        else:
            if self.mode == "ee_quat":
                rot = quaternion_to_6d(per_arm[..., 3:7])
            else:  # re-orthonormalise a dataset's 6D
                rot = orthonormalize_rotation_6d(per_arm[..., 3:9])
            traj = torch.cat([pos, rot], dim=-1)
        grip = ((per_arm[..., -1:] - lo) / (hi - lo)).clamp(0, 1)
        return traj, grip

    def trajectory_to_actions(self, traj: Tensor, grip_logit: Tensor, ee_now: Tensor | None = None) -> Tensor:
        lo, hi = self.gripper_lo_hi
        grip = lo + torch.sigmoid(grip_logit) * (hi - lo)
        norm_pos = traj[..., :3]
        if self.config.clamp_to_workspace:  # never command beyond the demonstrated range + margin
            norm_pos = norm_pos.clamp(-1.0, 1.0)  # (deltas: each step's delta to its box)
        pos = self.decode_positions(self.unnormalize_pos(norm_pos), ee_now)
        if self.mode == "delta_xyz":
            parts = [pos]
        elif self.mode == "ee_quat":
            parts = [pos, rotation_6d_to_quaternion(traj[..., 3:9])]
        else:
            parts = [pos, orthonormalize_rotation_6d(traj[..., 3:9])]
        out = torch.cat(parts + [grip], dim=-1)
        return out.flatten(2)  # (B, T, action_dim)

    def token_positions(self, traj: Tensor, ee_now: Tensor) -> Tensor:
        """3D point (metres) each trajectory token stands for: (B, T, arms, 3)."""
        pos = self.unnormalize_pos(traj[..., :3])
        if self.mode == "delta_xyz":
            return integrate_delta_positions(ee_now[:, 0], pos[:, :, 0], self.config.delta_action_scale)[
                :, :, None
            ]
        return self.decode_positions(pos, ee_now)

    # -- observation encoding ---------------------------------------------------------------------
    def _calibration(self, batch: dict, cam: str, n: int, device) -> tuple[Tensor, Tensor]:
        k_key, e_key = keys.intrinsics_key(cam), keys.extrinsics_key(cam)
        if k_key in batch and e_key in batch:
            return _last_frame(batch[k_key], 2).float(), _last_frame(batch[e_key], 2).float()
        if self._fixed_calibration is not None:
            cal = self._fixed_calibration[cam]
            k = torch.as_tensor(cal["intrinsics"], dtype=torch.float32, device=device).expand(n, 3, 3)
            e = torch.as_tensor(cal["extrinsics"], dtype=torch.float32, device=device).expand(n, 4, 4)
            return k, e
        missing = [k for k in (k_key, e_key) if k not in batch]
        raise FlowMatchActorInputError(
            f"camera {cam!r}: missing calibration {missing} (expected intrinsics (B, 3, 3) and world-from-camera "
            f"extrinsics (B, 4, 4)) and no calibration_file is set; batch keys: {sorted(batch)}"
        )

    def encode_scene(self, batch: dict) -> tuple[Tensor, Tensor, Tensor]:
        """-> tokens (B, N, C), their world xyz (B, N, 3) and a validity mask (B, N)."""
        rgbs, depths, ks, exts = [], [], [], []
        for cam in self.cameras:
            rgb_k, depth_k = keys.rgb_key(cam), keys.depth_key(cam)
            for key, what in (
                (rgb_k, "RGB (B, 3, H, W) in [0, 1]"),
                (depth_k, "depth (B, 1, H, W) in metres"),
            ):
                if key not in batch:
                    raise FlowMatchActorInputError(
                        f"camera {cam!r}: missing {key!r} ({what}); batch keys: {sorted(batch)}"
                    )
            rgb = _last_frame(batch[rgb_k], 3).float()
            depth = _last_frame(batch[depth_k], 3).float()
            if rgb.dim() != 4 or rgb.shape[1] != 3:
                raise FlowMatchActorInputError(f"{rgb_k}: expected (B, 3, H, W), got {tuple(rgb.shape)}")
            if depth.dim() != 4 or depth.shape[1] != 1:
                raise FlowMatchActorInputError(
                    f"{depth_k}: expected (B, 1, H, W) metres, got {tuple(depth.shape)}"
                )
            k, e = self._calibration(batch, cam, rgb.shape[0], rgb.device)
            if self.training and self.config.augment_zoom_range is not None:
                rgb, depth, k = self.random_zoom(rgb, depth, k)
            if self.config.resize_shape:
                rgb = F.interpolate(
                    rgb,
                    size=tuple(self.config.resize_shape),
                    mode="bilinear",
                    antialias=True,
                    align_corners=False,
                )
            rgbs.append(rgb)
            depths.append(depth)
            ks.append(k)
            exts.append(e)
        same = all(r.shape == rgbs[0].shape for r in rgbs)
        if same:
            feats_all = self.backbone(torch.cat(rgbs, dim=0)).chunk(len(rgbs), dim=0)
        else:
            feats_all = [self.backbone(r) for r in rgbs]
        tokens, points, valids = [], [], []
        for feats, depth, k, e in zip(feats_all, depths, ks, exts, strict=True):
            h, w = feats.shape[-2:]
            grid_depth, grid_k = depth_to_feature_grid(depth, k, (h, w))
            pts, ok = geometry.depth_to_world_points(grid_depth[:, 0], grid_k, e)
            tokens.append(feats.flatten(2).transpose(1, 2))
            points.append(pts)
            valids.append(ok)
        tokens, points, valid = torch.cat(tokens, 1), torch.cat(points, 1), torch.cat(valids, 1)
        if self.config.scene_bounds_min is not None:
            valid = valid & geometry.crop_mask(
                points, self.config.scene_bounds_min, self.config.scene_bounds_max
            )
        if not bool(valid.any(dim=1).all()):
            empty = torch.nonzero(~valid.any(dim=1)).flatten().tolist()
            depth_keys = [keys.depth_key(cam) for cam in self.cameras]
            raise FlowMatchActorInputError(
                f"{depth_keys}: expected >= 1 scene token with a valid 3D point per sample, found 0 in sample(s) "
                f"{empty} (depth all zero, or every point outside scene_bounds "
                f"{self.config.scene_bounds_min}..{self.config.scene_bounds_max})"
            )
        return tokens, points, valid

    def random_zoom(self, rgb: Tensor, depth: Tensor, k: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The authors' scale augmentation, one factor per sample, as a zoom that keeps the geometry exact."""
        b = rgb.shape[0]
        low, high = self.config.augment_zoom_range
        scale = torch.empty(b, device=rgb.device).uniform_(low, high)
        scale = torch.where(
            torch.rand(b, device=rgb.device) < self.config.augment_prob, scale, torch.ones_like(scale)
        )
        return geometry.zoom_rgbd(rgb, depth, k.expand(b, 3, 3), scale)

    def sample_scene(self, tokens: Tensor, points: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        n_keep = max(1, tokens.shape[1] // self.config.scene_sampling_factor)
        if self.config.scene_sampling == "density":
            idx, mask = density_biased_sampling(tokens.detach(), n_keep, valid, self.config.density_knn)
        else:
            idx, mask = geometry.farthest_point_sampling(points, n_keep, valid)
        return idx, mask

    def ee_history(self, batch: dict) -> Tensor:
        """observation.ee_pose -> (B, nhist, arms, 8), repeating the oldest pose when history is short."""
        if keys.OBS_EE_POSE not in batch:
            raise FlowMatchActorInputError(
                f"missing {keys.OBS_EE_POSE!r} (B, [nhist,] {EE_POSE_PER_ARM * self.num_arms}); batch keys: {sorted(batch)}"
            )
        ee = batch[keys.OBS_EE_POSE].float()
        if ee.dim() == 2:
            ee = ee[:, None]
        if ee.shape[-1] != EE_POSE_PER_ARM * self.num_arms:
            raise FlowMatchActorInputError(
                f"{keys.OBS_EE_POSE!r}: expected last dim {EE_POSE_PER_ARM * self.num_arms}, got {tuple(ee.shape)}"
            )
        nhist = self.config.n_obs_steps
        if ee.shape[1] < nhist:
            ee = torch.cat([ee[:, :1].expand(-1, nhist - ee.shape[1], -1), ee], dim=1)
        ee = ee[:, -nhist:]
        return ee.view(ee.shape[0], nhist, self.num_arms, EE_POSE_PER_ARM)

    def encode_observation(self, batch: dict) -> dict:
        tokens, points, valid = self.encode_scene(batch)
        language = None
        if self.config.use_language:  # the scene tokens read the instruction before density sampling
            language = self.instruction_encoder(batch_instructions(batch, tokens.shape[0]))
            tokens = self.scene_language_attn(tokens, *language)
        idx, sampled_valid = self.sample_scene(tokens, points, valid)
        scene_code = self.rotary(points)
        ee = self.ee_history(batch)
        b = ee.shape[0]
        queries = self.proprio_queries.weight[None].expand(b, -1, -1)
        if self.proprio_pose is not None:
            pose = torch.cat([quaternion_to_6d(ee[..., 3:7]), ee[..., 7:8]], dim=-1).flatten(1, 2)
            queries = queries + self.proprio_pose(pose)
        ee_xyz = ee[..., :3].flatten(1, 2)
        prop = self.proprio_attn(queries, self.rotary, self.rotary(ee_xyz), tokens, scene_code, ~valid)
        return {
            "tokens": tokens,
            "code": scene_code,
            "pad": ~valid,
            "sampled_tokens": geometry.gather_points(tokens, idx),
            "sampled_code": tuple(geometry.gather_points(c, idx) for c in scene_code),
            "sampled_pad": ~sampled_valid,
            "proprio": self.proprio_mlp(prop.flatten(1)),
            "ee_now": ee[:, -1, :, :3],
            "language": language,  # (instruction token features (B, L, C), padding (B, L)) or None
        }

    # -- one denoising step ------------------------------------------------------------------------
    def denoise(self, traj: Tensor, time_value: Tensor, obs: dict) -> tuple[Tensor, Tensor]:
        """traj (B, T, arms, D) noisy normalised trajectory -> (prediction (B, T, arms, D), gripper logit)."""
        b, t_len, arms, _ = traj.shape
        xyz = self.token_positions(traj, obs["ee_now"]).detach()
        feats = self.traj_encoder(traj)
        if self.arm_embed is not None:
            feats = feats + self.arm_embed.weight[None, None]
        feats = feats + sinusoidal_embedding(torch.arange(t_len, device=traj.device), self.dim)[None, :, None]
        feats, xyz = feats.flatten(1, 2), xyz.flatten(1, 2)
        if obs.get("language") is not None:  # the trajectory tokens read the instruction, then the scene
            feats = self.traj_language_attn(feats, *obs["language"])
        cond = self.time_mlp(sinusoidal_embedding(time_value, self.dim)) + obs["proprio"]
        code = self.rotary(xyz)
        feats = self.cross_attn(
            feats,
            self.rotary,
            code,
            obs["tokens"],
            obs["code"],
            obs["pad"],
            cond,
            context_kv=obs.get("scene_kv"),
        )
        n_traj = feats.shape[1]
        seq = torch.cat([feats, obs["sampled_tokens"]], dim=1)
        seq_code = tuple(torch.cat([a, s], dim=1) for a, s in zip(code, obs["sampled_code"], strict=True))
        pad = torch.cat(
            [torch.zeros(b, n_traj, dtype=torch.bool, device=traj.device), obs["sampled_pad"]], dim=1
        )
        seq = self.self_attn(seq, self.rotary, seq_code, padding_mask=pad, cond=cond)
        pos_feats = self.position_proj(
            self.position_attn(seq, self.rotary, seq_code, padding_mask=pad, cond=cond, num_outputs=n_traj)
        )
        out = [self.position_head(pos_feats)]
        if self.use_rotation:
            rot_feats = self.rotation_proj(
                self.rotation_attn(
                    seq, self.rotary, seq_code, padding_mask=pad, cond=cond, num_outputs=n_traj
                )
            )
            out.append(self.rotation_head(rot_feats))
        pred = torch.cat(out, dim=-1).view(b, t_len, arms, self.traj_dim)
        grip = self.gripper_head(pos_feats).view(b, t_len, arms, 1)
        return pred, grip

    # -- training ---------------------------------------------------------------------------------
    def compute_loss(self, batch: dict) -> tuple[Tensor, dict]:
        self._check_normalizer()
        if keys.ACTION not in batch:
            raise FlowMatchActorInputError(f"training batch lacks {keys.ACTION!r}; keys: {sorted(batch)}")
        action = batch[keys.ACTION].float()
        if action.dim() == 2:
            action = action[:, None]
        obs = self.encode_observation(batch)
        traj, grip_target = self.actions_to_trajectory(action, obs["ee_now"])
        noise = torch.randn_like(traj)
        b = traj.shape[0]
        if self.config.noise_model == "rectified_flow":
            t = torch.sigmoid(torch.randn(b, device=traj.device) * self.config.logit_normal_std)
            noisy, target = rectified_flow_interpolate(traj, noise, t)
            time_value = t
        else:
            steps = torch.randint(0, self.config.num_train_timesteps, (b,), device=traj.device)
            pos = self.position_scheduler.add_noise(traj[..., :3], noise[..., :3], steps)
            parts = [pos]
            if self.use_rotation:
                parts.append(self.rotation_scheduler.add_noise(traj[..., 3:], noise[..., 3:], steps))
            noisy, target, time_value = torch.cat(parts, -1), noise, steps.float()
        pred, grip_logit = self.denoise(noisy, time_value, obs)

        weight = torch.ones(traj.shape[:2], device=traj.device)
        if self.config.mask_loss_for_padding and ACTION_IS_PAD in batch:
            weight = (~batch[ACTION_IS_PAD].bool()).float()
        weight = weight[:, :, None, None]
        denom = weight.expand_as(grip_target).sum().clamp_min(1.0)

        def masked_l1(p, q):
            return ((p - q).abs() * weight).sum() / (denom * p.shape[-1])

        pos_loss = masked_l1(pred[..., :3], target[..., :3])
        grip_loss = (
            F.binary_cross_entropy_with_logits(grip_logit, grip_target, reduction="none") * weight
        ).sum() / denom
        loss = self.config.position_loss_weight * pos_loss + self.config.gripper_loss_weight * grip_loss
        info = {"pos_l1": pos_loss.item(), "gripper_bce": grip_loss.item()}
        if self.use_rotation:
            rot_loss = masked_l1(pred[..., 3:], target[..., 3:])
            loss = loss + self.config.rotation_loss_weight * rot_loss
            info["rot_l1"] = rot_loss.item()
        return loss, info

    # -- inference --------------------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, batch: dict, noise: Tensor | None = None) -> Tensor:
        """-> actions (B, horizon, action_dim) in the dataset's action space."""
        self._check_normalizer()
        obs = self.encode_observation(batch)
        if self.config.cache_scene_keys:  # the scene is fixed over the denoising steps of a chunk
            obs["scene_kv"] = self.cross_attn.precompute_context(obs["tokens"], self.rotary, obs["code"])
        b = obs["tokens"].shape[0]
        shape = (b, self.config.horizon, self.num_arms, self.traj_dim)
        z = (
            torch.randn(shape, device=obs["tokens"].device)
            if noise is None
            else noise.to(obs["tokens"].device).view(shape)
        )
        n = self.config.resolved_num_inference_steps
        grip = None
        if self.config.noise_model == "rectified_flow":
            for i in range(n):
                t, t_next = 1.0 - i / n, 1.0 - (i + 1) / n
                velocity, grip = self.denoise(z, torch.full((b,), t, device=z.device), obs)
                z = euler_step(z, velocity, t, t_next)
        else:
            self.position_scheduler.set_timesteps(n)
            self.rotation_scheduler.set_timesteps(n)
            for step in self.position_scheduler.timesteps:
                eps, grip = self.denoise(z, torch.full((b,), float(step), device=z.device), obs)
                parts = [self.position_scheduler.step(eps[..., :3], step, z[..., :3]).prev_sample]
                if self.use_rotation:
                    parts.append(self.rotation_scheduler.step(eps[..., 3:], step, z[..., 3:]).prev_sample)
                z = torch.cat(parts, -1)
        return self.trajectory_to_actions(z, grip, obs["ee_now"])


# ---------------------------------------------------------------------------------------------
# LeRobot policy
# ---------------------------------------------------------------------------------------------
class FlowMatchActor3DPolicy(EMAInference, FlowPolicyPretrained, PreTrainedPolicy):
    """`--policy.type=3dfa`. See FlowMatchActor3DConfig for inputs, action modes and defaults."""

    config_class = FlowMatchActor3DConfig
    name = "3dfa"
    paper = PaperInfo(
        title="3D FlowMatch Actor: Unified 3D Policy for Single- and Dual-Arm Manipulation",
        authors=(
            "Nikolaos Gkanatsios",
            "Jiahe Xu",
            "Matthew Bronars",
            "Arsalan Mousavian",
            "Tsung-Wei Ke",
            "Katerina Fragkiadaki",
        ),
        year=2025,
        arxiv_id="2508.11002",
    )

    def __init__(self, config: FlowMatchActor3DConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = FlowMatchActor3DModel(config)
        if dataset_stats is not None and keys.ACTION in dataset_stats:
            self.model.set_normalizer_from_stats(dataset_stats)
        # Built after the normaliser so the average starts with it; updates copy buffers anyway.
        self.ema = (
            EMA(self.model, power=config.ema_power, max_decay=config.ema_max_decay)
            if config.use_ema
            else None
        )
        self.reset()

    def get_optim_params(self):
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self):
        self._ee_queue: deque = deque(maxlen=self.config.n_obs_steps)
        self._action_queue: deque = deque(maxlen=self.config.n_action_steps)
        self._last_action: Tensor | None = None
        self._ensembler = None
        if self.config.temporal_ensemble_coeff is not None:
            self._ensembler = ChunkEnsembler(
                self.config.temporal_ensemble_coeff,
                ACTION_PER_ARM[self.model.mode],
                quaternions=self.model.mode == "ee_quat",
            )

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        return self.model.compute_loss(batch)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """(B, horizon, action_dim); ``observation.ee_pose`` may be (B, D) or (B, nhist, D)."""
        return self.inference_model.generate(batch, noise=noise)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        if keys.OBS_EE_POSE not in batch:
            raise FlowMatchActorInputError(f"missing {keys.OBS_EE_POSE!r}; batch keys: {sorted(batch)}")
        ee = batch[keys.OBS_EE_POSE]
        ee = ee[:, -1] if ee.dim() == 3 else ee
        if not self._ee_queue:
            self._ee_queue.extend([ee] * self.config.n_obs_steps)
        else:
            self._ee_queue.append(ee)
        if not self._action_queue:
            chunk_batch = dict(batch)
            chunk_batch[keys.OBS_EE_POSE] = torch.stack(list(self._ee_queue), dim=1)
            chunk = self.predict_action_chunk(chunk_batch, noise=noise)
            if self._ensembler is not None:
                self._ensembler.add_chunk(chunk)
                chunk = torch.stack([self._ensembler.pop() for _ in range(self.config.n_action_steps)], dim=1)
            self._action_queue.extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
        action = self._action_queue.popleft()
        if self.config.action_smoothing is not None:
            action = smooth_positions(
                action, self._last_action, self.config.action_smoothing, ACTION_PER_ARM[self.model.mode]
            )
            self._last_action = action
        return action
