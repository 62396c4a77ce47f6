"""Render a trained 3dfdp policy's predicted scene flow next to the recorded ground truth.

    MUJOCO_GL=egl HF_HUB_OFFLINE=1 python examples/3dfdp_flow_viz.py \
        outputs/train/3dfdp/checkpoints/last/pretrained_model \
        --root=DATASET_ROOT --repo_id=local/mw_drawer --episode=0 --frame=40 --out=outputs/flow_viz

Writes <out>/flow_quiver.png (3D), <out>/flow_overlay.png (trajectories projected into the RGB frame
with the recorded calibration) and <out>/flow.rrd (open with `rerun <out>/flow.rrd`), and prints the
end-point error. Trajectories are exaggerated x5 in the PNGs: Meta-World moves < 1 cm per step.
"""

import argparse
from pathlib import Path

from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors

import lerobot_flowpolicies  # noqa: F401  (registers 3dfdp)
from lerobot_flowpolicies.integration.keys import OBS_POINT_CLOUD, extrinsics_key, intrinsics_key, rgb_key
from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import FlowDiffusion3DPolicy
from lerobot_flowpolicies.tools.flow_viz import (
    endpoint_error_mm,
    predict_flow_for_frame,
    render_flow_overlay,
    render_flow_quiver,
    write_flow_rrd,
)

parser = argparse.ArgumentParser()
parser.add_argument("checkpoint")
parser.add_argument("--root", required=True)
parser.add_argument("--repo_id", default="local/dataset")
parser.add_argument("--episode", type=int, default=0)
parser.add_argument("--frame", type=int, default=0, help="frame index inside the episode")
parser.add_argument("--camera", default="corner2")
parser.add_argument("--out", default="outputs/flow_viz")
parser.add_argument("--exaggerate", type=float, default=5.0)
args = parser.parse_args()

policy = FlowDiffusion3DPolicy.from_pretrained(args.checkpoint).eval()
pre, _ = make_pre_post_processors(policy.config, pretrained_path=args.checkpoint)
meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
ds = LeRobotDataset(
    args.repo_id,
    root=args.root,
    episodes=[args.episode],
    delta_timestamps=resolve_delta_timestamps(policy.config, meta),
)
frame = ds[args.frame]
flow = predict_flow_for_frame(policy, pre, frame, seed=0)
cloud = frame[OBS_POINT_CLOUD][-1].numpy()  # current step of the n_obs_steps history
out = Path(args.out)
epe = endpoint_error_mm(flow["pred"], flow["gt"], flow["valid"])
render_flow_quiver(
    flow["query_points"],
    flow["pred"],
    flow["gt"],
    flow["valid"],
    point_cloud=cloud,
    path=out / "flow_quiver.png",
    exaggerate=args.exaggerate,
    title=f"episode {args.episode} frame {args.frame}",
)
cam = args.camera
if rgb_key(cam) in frame and intrinsics_key(cam) in frame:
    render_flow_overlay(
        frame[rgb_key(cam)][-1].numpy(),
        flow["query_points"],
        flow["pred"],
        frame[intrinsics_key(cam)][-1].numpy(),
        frame[extrinsics_key(cam)][-1].numpy(),
        gt_displacements=flow["gt"],
        valid=flow["valid"],
        path=out / "flow_overlay.png",
        exaggerate=args.exaggerate,
        title=f"{cam}, frame {args.frame}",
    )
write_flow_rrd(
    out / "flow.rrd", flow["query_points"], flow["pred"], flow["gt"], flow["valid"], point_cloud=cloud
)
print(
    f"end-point error {epe:.2f} mm over {int(flow['valid'].sum())} valid (step, query) entries; wrote {out}/"
)
