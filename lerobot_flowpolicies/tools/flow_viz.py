"""Render 3D FDP query-point flow (predicted vs ground truth) as PNGs, and as trajectories for Rerun.

Flow layout everywhere: query points (M, 3) world metres at frame t, per-step displacements
(T_f, M, 3), optional validity (T_f, M). A query's trajectory is q + cumsum(displacements).

- :func:`render_flow_quiver`: 3D view; each query is a dot, its predicted trajectory a line ending
  in an arrow (blue), the ground truth the same in orange; the point cloud as grey context.
- :func:`render_policy_flow`: the quiver of a 3dfdp policy's last prediction (``--policy.flow_viz_dir``).
- :func:`render_flow_overlay`: trajectories projected into an RGB frame with the camera's
  intrinsics and world-from-camera extrinsics (OpenCV), the shared ``geometry.project_points``.
- :func:`flow_trajectories`: (M, T_f + 1, 3) positions, e.g. for ``rr.LineStrips3D``.
- :func:`predict_flow_for_frame`: run a trained policy on one dataset frame and get both flows.

matplotlib is imported lazily (Agg backend), so importing this module is cheap.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

PRED_COLOR = "tab:blue"
GT_COLOR = "tab:orange"


def flow_trajectories(
    query_points: np.ndarray, displacements: np.ndarray, valid: np.ndarray | None = None
) -> np.ndarray:
    """(M, 3) + (T_f, M, 3) [+ (T_f, M)] -> (M, T_f + 1, 3) positions; invalid steps do not move."""
    q = np.asarray(query_points, dtype=np.float64)[..., :3]
    d = np.asarray(displacements, dtype=np.float64)
    if d.ndim != 3 or d.shape[1:] != (q.shape[0], 3):
        raise ValueError(f"displacements must be (T_f, M={q.shape[0]}, 3), got {d.shape}")
    if valid is not None:
        d = d * np.asarray(valid, dtype=np.float64)[..., None]
    steps = np.concatenate([np.zeros((1,) + q.shape), np.cumsum(d, axis=0)], axis=0)  # (T_f+1, M, 3)
    return (q[None] + steps).transpose(1, 0, 2)


def endpoint_error_mm(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean end-point error (mm) of the per-step displacements over valid (step, query) entries."""
    err = np.linalg.norm(np.asarray(pred) - np.asarray(gt), axis=-1) * 1000.0
    if valid is None:
        return float(err.mean())
    v = np.asarray(valid, dtype=bool)
    return float(err[v].mean()) if v.any() else float("nan")


def _figure(size):
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt, plt.figure(figsize=size, dpi=100)


def render_flow_quiver(
    query_points: np.ndarray,
    pred_displacements: np.ndarray,
    gt_displacements: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    point_cloud: np.ndarray | None = None,
    path: str | Path | None = None,
    title: str = "3D FDP query flow",
    exaggerate: float = 1.0,
    min_motion_m: float = 0.0,
) -> np.ndarray:
    """3D quiver of predicted (blue) vs ground-truth (orange) query flow; returns the RGB image (H, W, 3).

    ``exaggerate`` scales the trajectories around each query (sub-centimetre motion is otherwise
    invisible at table scale); ``min_motion_m`` hides queries whose total motion (pred and gt) is
    below it, to declutter static background. Saved as PNG to ``path`` when given.
    """
    plt, fig = _figure((6.4, 5.6))
    ax = fig.add_subplot(projection="3d")
    q = np.asarray(query_points)[..., :3]
    if point_cloud is not None:
        pc = np.asarray(point_cloud)[..., :3]
        ax.scatter(pc[:, 0], pc[:, 1], pc[:, 2], s=1, c="0.75", alpha=0.5, depthshade=False)
    flows = [(pred_displacements, PRED_COLOR, "predicted", None)]
    if gt_displacements is not None:
        flows.append((gt_displacements, GT_COLOR, "ground truth", valid))
    total = [np.linalg.norm(np.asarray(d).sum(0), axis=-1) for d, *_ in flows]
    show = np.max(np.stack(total), axis=0) >= min_motion_m
    ax.scatter(q[show, 0], q[show, 1], q[show, 2], s=6, c="k", depthshade=False, label="query points")
    for disp, color, label, v in flows:
        traj = flow_trajectories(q, np.asarray(disp) * exaggerate, v)[show]
        for j, line in enumerate(traj):
            ax.plot(line[:, 0], line[:, 1], line[:, 2], color=color, lw=1.2, label=label if j == 0 else None)
        if len(traj):
            tail = traj[:, -2]
            head = traj[:, -1] - tail
            ax.quiver(
                tail[:, 0],
                tail[:, 1],
                tail[:, 2],
                head[:, 0],
                head[:, 1],
                head[:, 2],
                color=color,
                arrow_length_ratio=0.6,
                normalize=False,
            )
    if gt_displacements is not None:
        title += f"  (EPE {endpoint_error_mm(pred_displacements, gt_displacements, valid):.2f} mm)"
    ax.set_title(title + (f"  [x{exaggerate:g}]" if exaggerate != 1 else ""), fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(loc="upper left", fontsize=7)
    return _finish(plt, fig, path)


def render_policy_flow(flow: dict, path: str | Path, title: str) -> np.ndarray:
    """Batch element 0 of a 3dfdp policy's ``last_flow`` as a quiver PNG: what ``--policy.flow_viz_dir``
    writes (the package's registration installs this as the policy's flow renderer)."""
    return render_flow_quiver(
        flow["query_points"][0].cpu().numpy(),
        flow["displacements"][0].cpu().numpy(),
        point_cloud=flow["point_cloud"][0, :, :3].cpu().numpy(),
        path=path,
        title=title,
    )


def render_flow_overlay(
    rgb: np.ndarray,
    query_points: np.ndarray,
    pred_displacements: np.ndarray,
    intrinsics: np.ndarray,
    world_from_camera: np.ndarray,
    gt_displacements: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    path: str | Path | None = None,
    title: str = "3D FDP query flow",
    exaggerate: float = 1.0,
) -> np.ndarray:
    """Project query trajectories into the RGB frame (H, W, 3 uint8 or [0, 1] float); returns the image."""
    from lerobot_flowpolicies.spatial.geometry import project_points

    img = np.asarray(rgb)
    if img.ndim == 3 and img.shape[0] == 3 and img.shape[-1] != 3:
        img = img.transpose(1, 2, 0)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    height, width = img.shape[:2]
    k = torch.as_tensor(np.asarray(intrinsics), dtype=torch.float64)
    ext = torch.as_tensor(np.asarray(world_from_camera), dtype=torch.float64)
    plt, fig = _figure((5.0, 5.0 * height / width + 0.4))
    ax = fig.add_subplot()
    ax.imshow(img)
    q = np.asarray(query_points)[..., :3]
    flows = [(pred_displacements, PRED_COLOR, "predicted", None)]
    if gt_displacements is not None:
        flows.append((gt_displacements, GT_COLOR, "ground truth", valid))
    uv_q, z_q = project_points(torch.as_tensor(q, dtype=torch.float64), k, ext)
    front = (z_q > 0).numpy()
    ax.scatter(uv_q[front, 0], uv_q[front, 1], s=5, c="k", label="query points")
    for disp, color, label, v in flows:
        traj = flow_trajectories(q, np.asarray(disp) * exaggerate, v)  # (M, T+1, 3)
        uv, z = project_points(torch.as_tensor(traj.reshape(-1, 3)), k, ext)
        uv = uv.numpy().reshape(traj.shape[0], traj.shape[1], 2)
        ok = (z.numpy().reshape(traj.shape[0], -1) > 0).all(axis=1)
        for j in np.flatnonzero(ok):
            ax.plot(
                uv[j, :, 0],
                uv[j, :, 1],
                color=color,
                lw=1.2,
                label=label if j == np.flatnonzero(ok)[0] else None,
            )
            ax.annotate(
                "", xy=uv[j, -1], xytext=uv[j, -2], arrowprops=dict(arrowstyle="->", color=color, lw=1.2)
            )
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.axis("off")
    if gt_displacements is not None:
        title += f"  (EPE {endpoint_error_mm(pred_displacements, gt_displacements, valid):.2f} mm)"
    ax.set_title(title + (f"  [x{exaggerate:g}]" if exaggerate != 1 else ""), fontsize=9)
    ax.legend(loc="lower left", fontsize=7)
    return _finish(plt, fig, path)


def _finish(plt, fig, path) -> np.ndarray:
    fig.tight_layout()
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path)
    plt.close(fig)
    return image


@torch.no_grad()
def predict_flow_for_frame(policy, preprocessor, frame: dict, seed: int | None = 0) -> dict[str, np.ndarray]:
    """Run a trained 3dfdp policy on one LeRobotDataset frame (with n_obs_steps history).

    The policy samples its own FPS queries; to compare with the labels, the prediction is made for
    the recorder's query points instead (the same FPS rule, so they coincide when the cloud is the
    recorded one). Returns query_points (M, 3), pred (T_f, M, 3), gt (T_f, M, 3), valid (T_f, M), metres.
    """
    from lerobot_flowpolicies.integration.keys import FLOW_DISPLACEMENTS

    if not policy.config.use_flow:
        raise ValueError("this 3dfdp policy was trained with use_flow=false: it predicts no flow")
    # a dataset frame is unbatched but has the n_obs_steps time dim: add the batch dim ourselves
    obs = {k: torch.as_tensor(v)[None] for k, v in frame.items() if k.startswith("observation.")}
    batch = policy._time_batch(preprocessor(obs))
    model = policy.inference_model
    global_cond, cloud, local = model.encode_observations(batch)
    queries, _, valid = model.flow_targets(batch)
    generator = None if seed is None else torch.Generator(device=global_cond.device).manual_seed(seed)
    flow = model.sample_flow(model.query_features(queries, cloud, local), global_cond, generator=generator)
    gt = batch[FLOW_DISPLACEMENTS]
    gt = gt[:, -1] if gt.dim() == 5 else gt  # raw labels (not clipped), (B, T_f, M, 3)
    return {
        "query_points": queries[0].cpu().numpy(),
        "pred": (flow[0].transpose(0, 1) * model.flow_scale).cpu().numpy(),
        "gt": gt[0].float().cpu().numpy(),
        "valid": valid[0].transpose(0, 1).cpu().numpy().astype(bool),
    }


def write_flow_rrd(
    path: str | Path,
    query_points: np.ndarray,
    pred_displacements: np.ndarray,
    gt_displacements: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    point_cloud: np.ndarray | None = None,
) -> Path:
    """Rerun recording (.rrd) of one observation: cloud, queries, predicted / ground-truth trajectories.

    Same world frame and entity layout as ``flowpolicies-viz`` (``world/point_cloud``), so the two
    recordings can be opened side by side; trajectories are line strips, totals are arrows.
    """
    import rerun as rr

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("flowpolicies_3dfdp_flow")
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if point_cloud is not None:
        pc = np.asarray(point_cloud)
        colors = (np.clip(pc[:, 3:6], 0, 1) * 255).astype(np.uint8) if pc.shape[-1] >= 6 else None
        rec.log("world/point_cloud", rr.Points3D(pc[:, :3], colors=colors, radii=0.003))
    q = np.asarray(query_points)[..., :3]
    rec.log("world/query_points", rr.Points3D(q, colors=[0, 0, 0], radii=0.005))
    flows = [("predicted", pred_displacements, None, [40, 110, 255])]
    if gt_displacements is not None:
        flows.append(("ground_truth", gt_displacements, valid, [255, 140, 0]))
    for name, disp, v, color in flows:
        traj = flow_trajectories(q, disp, v)
        rec.log(f"world/flow/{name}/trajectories", rr.LineStrips3D(list(traj), colors=color, radii=0.0015))
        rec.log(
            f"world/flow/{name}/total",
            rr.Arrows3D(origins=traj[:, 0], vectors=traj[:, -1] - traj[:, 0], colors=color),
        )
    rec.save(str(path))
    return path
