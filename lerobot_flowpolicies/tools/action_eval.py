r"""Held-out action error of a trained h3dp checkpoint, by which visual scale conditions the denoiser.

    python -m lerobot_flowpolicies.tools.action_eval CKPT --dataset.root=DIR \
        --dataset.repo_id=local/x [--episodes=0,1] [--frame_stride=3] [--max_frames=400] [--batch_size=64] [--seed=0] \
        [--weights=ema|online]

For every frame the policy samples a full action chunk with its inference scheduler (the EMA weights, or
the online ones with ``--weights=online``; the same noise for every mode) and the L1 error against the recorded chunk is averaged over the
normalized action dimensions and the unpadded steps. Modes:

- ``hierarchical``: interval k conditioned on scale k (what the policy does at inference);
- ``finest`` / ``coarsest``: every step conditioned on the finest / coarsest scale;
- ``zero``: predicting all-zero normalized actions (the scale of the error; no network involved).

Why: success rates alone cannot tell a sampler that never converges (every mode far from the data)
from conditioning that ignores the coarse scales (hierarchical == finest, coarsest much worse is
what a working hierarchy looks like); and EMA against online weights shows whether the average is what
infers best (with dead-code restarts the EMA codebook mixes old and new codes for a while, see
``ema_copy_restarted_codes``). Prints and returns a JSON dict.
"""

from __future__ import annotations

from pathlib import Path

import torch
from lerobot.utils.constants import ACTION

from lerobot_flowpolicies.integration.checkpoint_cli import dataset_options, emit_json, parse_checkpoint_args

SCALE_MODES = ("hierarchical", "finest", "coarsest")
WEIGHTS = ("ema", "online")


@torch.no_grad()
def held_out_action_error(
    checkpoint: str | Path,
    dataset_root: str | Path,
    repo_id: str,
    episodes: list[int] | None = None,
    frame_stride: int = 1,
    max_frames: int | None = None,
    batch_size: int = 64,
    seed: int = 0,
    device: str = "cpu",
    weights: str = "ema",
) -> dict:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_flowpolicies.policies.h3dp.modeling_h3dp import H3DPPolicy

    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    if weights not in WEIGHTS:
        raise ValueError(f"weights must be one of {WEIGHTS}, got {weights!r}")
    policy = H3DPPolicy.from_pretrained(str(checkpoint))
    if weights == "online":
        policy.ema = None  # inference_model is then the online model
    policy.config.device = device
    policy.to(device).eval()
    pre, _ = make_pre_post_processors(
        policy.config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    ds = LeRobotDataset(
        repo_id,
        root=dataset_root,
        episodes=episodes,
        delta_timestamps=resolve_delta_timestamps(policy.config, meta),
    )
    indices = list(range(0, len(ds), frame_stride))[: max_frames or None]
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(ds, indices), batch_size=batch_size, shuffle=False
    )
    n_scales = len(policy.config.active_scales)
    fixed_scale = {"hierarchical": None, "finest": n_scales - 1, "coarsest": 0}
    err = dict.fromkeys((*SCALE_MODES, "zero"), 0.0)
    weight, frames = 0.0, 0
    generator = torch.Generator(device=device).manual_seed(seed)
    for raw in loader:
        batch = pre(
            {k: v for k, v in raw.items() if k.startswith("observation.") or k in (ACTION, "action_is_pad")}
        )
        rgb, depth, state = policy._inputs(batch)
        target = batch[ACTION]
        keep = (~batch["action_is_pad"].bool()).float()[..., None]
        noise = torch.randn(target.shape, generator=generator, device=device)
        for mode in SCALE_MODES:
            actions = policy.generate_actions(rgb, depth, state, noise=noise.clone(), scale=fixed_scale[mode])
            err[mode] += float(((actions - target).abs() * keep).sum() / target.shape[-1])
        err["zero"] += float((target.abs() * keep).sum() / target.shape[-1])
        weight += float(keep.sum())
        frames += target.shape[0]
    return {
        "checkpoint": str(checkpoint),
        "dataset": repo_id,
        "episodes": episodes,
        "frames": frames,
        "prediction_type": policy.config.prediction_type,
        "noise_scheduler_type": policy.config.noise_scheduler_type,
        "num_inference_steps": policy.config.num_inference_steps,
        "seed": seed,
        "weights": "ema" if weights == "ema" and policy.ema is not None else "online",
        "action_l1": {k: v / max(weight, 1.0) for k, v in err.items()},
    }


def main(argv: list[str] | None = None) -> None:
    checkpoint, opts = parse_checkpoint_args(argv, __doc__)
    emit_json(
        held_out_action_error(
            checkpoint,
            frame_stride=int(opts.get("frame_stride", 1)),
            weights=opts.get("weights", "ema"),
            **dataset_options(opts, batch_size=64),
        ),
        opts,
    )


if __name__ == "__main__":
    main()
