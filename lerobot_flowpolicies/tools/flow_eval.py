r"""Flow prediction error of a trained 3dfdp checkpoint on recorded episodes (mean end-point error, mm).

    python -m lerobot_flowpolicies.tools.flow_eval CKPT --dataset.root=DIR \
        --dataset.repo_id=local/x --episodes=8,9 [--max_frames=400] [--batch_size=32] [--seed=0] \
        [--plan_sources=true]

For every frame the policy predicts the flow of the recorder's query points (the same deterministic
FPS rule the policy applies at inference, so these are the points it would pick; in a recording with
``--flow_query_points=tracked``, the first frame's FPS points tracked exactly) with the EMA
weights and the inference DDIM schedule, and the error ||pred - gt|| of each per-step displacement
is averaged over the entries the recorder marks valid. Prints and returns a JSON dict.

``plan_sources``: also the action generator's error (L1 of the normalized chunk against the recorded
actions, padding masked) when its plan embedding comes from the predicted flow (as at inference), the
ground-truth flow, or zero flow, with the same action noise. Predicted ~ zero means the generator
ignores the flow; ground truth far below predicted means a better flow predictor would pay off.
"""

from __future__ import annotations

from pathlib import Path

import torch

from lerobot_flowpolicies.integration.checkpoint_cli import dataset_options, emit_json, parse_checkpoint_args
from lerobot_flowpolicies.integration.keys import FLOW_DISPLACEMENTS, FLOW_VALID, SCENE_FLOW_KEYS


@torch.no_grad()
def flow_endpoint_error(
    checkpoint: str | Path,
    dataset_root: str | Path,
    repo_id: str,
    episodes: list[int] | None = None,
    max_frames: int | None = None,
    batch_size: int = 32,
    seed: int = 0,
    device: str = "cpu",
    plan_sources: bool = False,
) -> dict:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import FlowDiffusion3DPolicy

    policy = FlowDiffusion3DPolicy.from_pretrained(str(checkpoint))
    policy.config.device = device
    policy.to(device).eval()
    if not policy.config.use_flow:
        raise ValueError(f"{checkpoint} was trained with use_flow=false: it predicts no flow")
    pre, _ = make_pre_post_processors(
        policy.config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={"device_processor": {"device": device}},
    )
    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    missing = [k for k in SCENE_FLOW_KEYS if k not in meta.features]
    if missing:
        raise KeyError(
            f"dataset {repo_id!r} lacks the flow labels {missing}: record it with --scene_flow=true"
        )
    ds = LeRobotDataset(
        repo_id,
        root=dataset_root,
        episodes=episodes,
        delta_timestamps=resolve_delta_timestamps(policy.config, meta),
    )
    indices = list(range(len(ds)))[: max_frames or None]
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(ds, indices), batch_size=batch_size, shuffle=False
    )
    model = policy.inference_model
    generator = torch.Generator(device=device).manual_seed(seed)
    err_sum, n_valid, n_frames, static_sum = 0.0, 0.0, 0, 0.0
    action_err = {"predicted": 0.0, "ground_truth": 0.0, "zero": 0.0}
    action_n = 0.0
    for raw in loader:
        keep_keys = ("action", "action_is_pad") if plan_sources else ()
        obs = {k: v for k, v in raw.items() if k.startswith("observation.") or k in keep_keys}
        batch = policy._time_batch(pre(obs))
        global_cond, cloud, local = model.encode_observations(batch)
        queries, flow_gt, valid = model.flow_targets(batch)
        flow = model.sample_flow(
            model.query_features(queries, cloud, local), global_cond, generator=generator
        )
        if plan_sources:
            noise = torch.randn(batch["action"].shape, generator=generator, device=device)
            keep = (~batch["action_is_pad"].bool()).float()[..., None]
            for name, plan_flow in (
                ("predicted", flow),
                ("ground_truth", flow_gt),
                ("zero", torch.zeros_like(flow_gt)),
            ):
                cond = torch.cat([global_cond, model.plan_encoder(plan_flow, queries)], dim=-1)
                actions = model.sample_actions(cond, noise=noise.clone())
                action_err[name] += float(
                    ((actions - batch["action"]).abs() * keep).sum() / actions.shape[-1]
                )
            action_n += float(keep.sum())
        pred = flow.transpose(1, 2) * model.flow_scale  # (B, T_f, M, 3) metres
        gt, v = batch[FLOW_DISPLACEMENTS].float(), batch[FLOW_VALID].float()
        if gt.dim() == 5:  # labels with the n_obs_steps history (LeRobot's windows): the current frame's
            gt, v = gt[:, -1], v[:, -1]
        err_sum += float(((pred - gt).norm(dim=-1) * v).sum())
        static_sum += float((gt.norm(dim=-1) * v).sum())  # error of predicting "nothing moves"
        n_valid += float(v.sum())
        n_frames += gt.shape[0]
    result = {
        "checkpoint": str(checkpoint),
        "dataset": repo_id,
        "episodes": episodes,
        "frames": n_frames,
        "valid_entries": int(n_valid),
        "flow_epe_mm": 1000.0 * err_sum / max(n_valid, 1.0),
        "zero_flow_epe_mm": 1000.0 * static_sum / max(n_valid, 1.0),
        "num_inference_steps": policy.config.num_inference_steps,
        "seed": seed,
    }
    if plan_sources:
        result["action_l1_by_plan"] = {k: v / max(action_n, 1.0) for k, v in action_err.items()}
    return result


def main(argv: list[str] | None = None) -> None:
    checkpoint, opts = parse_checkpoint_args(argv, __doc__)
    emit_json(
        flow_endpoint_error(
            checkpoint,
            plan_sources=opts.get("plan_sources", "false").lower() == "true",
            **dataset_options(opts, batch_size=32),
        ),
        opts,
    )


if __name__ == "__main__":
    main()
