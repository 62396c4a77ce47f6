"""`flowpolicies-viz`: one recorded episode -> Rerun recording (.rrd) + a PNG snapshot, offline.

    flowpolicies-viz --repo_id=local/mw_drawer --root=DIR --episode=0 --output_dir=outputs/viz

The .rrd opens in the Rerun viewer that `lerobot-dataset-viz` uses (`rerun outputs/viz/episode_0.rrd`):
RGB, metric depth, the coloured point cloud, camera poses and the scene-flow arrows over time.
"""

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_flowpolicies.integration import keys


@dataclass
class VizConfig:
    repo_id: str = "local/flowpolicies_demo"
    root: str | None = None
    episode: int = 0
    output_dir: str = "outputs/viz"
    # Frame of the PNG snapshot (default: the middle of the episode).
    snapshot_frame: int | None = None
    # Scene-flow arrows show the displacement over this many future steps (<= recorded horizon).
    flow_steps: int = 16


def _cameras(features: dict) -> list[str]:
    prefix = "observation.intrinsics."
    return [k[len(prefix) :] for k in features if k.startswith(prefix)]


def check_local_dataset(repo_id: str, root: str | None) -> None:
    """Say that no dataset is there, instead of LeRobot's Hub fallback ending in "offline mode is enabled".

    LeRobot treats a ``root`` without ``meta/info.json`` as a download target and asks the Hub.
    """
    if root is None:
        from huggingface_hub import constants
        from lerobot.utils.constants import HF_LEROBOT_HOME

        if (HF_LEROBOT_HOME / repo_id / "meta" / "info.json").exists() or not constants.HF_HUB_OFFLINE:
            return
        raise FileNotFoundError(
            f"no local dataset {repo_id!r}: {HF_LEROBOT_HOME / repo_id} has no meta/info.json and the Hub is "
            "offline (HF_HUB_OFFLINE=1); pass --root=DIR of a dataset recorded with flowpolicies-record"
        )
    info = Path(root) / "meta" / "info.json"
    if not Path(root).is_dir():
        raise FileNotFoundError(
            f"--root={root}: no such folder (expected a LeRobot dataset recorded with "
            f"`flowpolicies-record ... --dataset.root={root}`)"
        )
    if not info.exists():
        raise FileNotFoundError(f"--root={root} is not a LeRobot dataset: {info} does not exist")


def load_episode(repo_id: str, root: str | None, episode: int) -> tuple[dict, list[str], float]:
    """Columns of one episode as numpy arrays (depth in metres), its camera names and fps."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    check_local_dataset(repo_id, root)
    total = LeRobotDatasetMetadata(repo_id, root=root).total_episodes
    if not 0 <= episode < total:
        raise ValueError(f"episode {episode} does not exist: {repo_id} has episodes 0..{total - 1}")
    ds = LeRobotDataset(repo_id, root=root, episodes=[episode], depth_output_unit="m")
    cams = _cameras(ds.meta.features)
    if not cams:
        raise ValueError(
            f"{repo_id}: no camera calibration keys (observation.intrinsics.<cam>) in the dataset"
        )
    columns: dict[str, list] = {}
    for i in range(len(ds)):
        item = ds[i]
        for k, v in item.items():
            if hasattr(v, "numpy"):
                columns.setdefault(k, []).append(v.numpy())
    return {k: np.stack(v) for k, v in columns.items()}, cams, float(ds.fps)


def write_rrd(columns: dict, cams: list[str], path: Path, flow_steps: int, fps: float):
    import rerun as rr

    rec = rr.RecordingStream("flowpolicies_viz")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    n = len(columns[keys.ACTION])
    has_flow = keys.FLOW_DISPLACEMENTS in columns
    for t in range(n):
        rec.set_time("frame_index", sequence=t)
        rec.set_time("time", duration=t / fps)
        for cam in cams:
            ext, k = columns[keys.extrinsics_key(cam)][t], columns[keys.intrinsics_key(cam)][t]
            rgb = (columns[keys.rgb_key(cam)][t].transpose(1, 2, 0) * 255).astype(np.uint8)
            depth = columns[keys.depth_key(cam)][t][0]
            h, w = depth.shape
            rec.log(f"world/{cam}", rr.Transform3D(translation=ext[:3, 3], mat3x3=ext[:3, :3]))
            rec.log(
                f"world/{cam}/image",
                rr.Pinhole(image_from_camera=k, width=w, height=h, camera_xyz=rr.ViewCoordinates.RDF),
            )
            rec.log(f"world/{cam}/image/rgb", rr.Image(rgb))
            rec.log(f"world/{cam}/image/depth", rr.DepthImage(depth, meter=1.0))
        cloud = columns[keys.OBS_POINT_CLOUD][t]
        rec.log(
            "world/point_cloud",
            rr.Points3D(cloud[:, :3], colors=(cloud[:, 3:6] * 255).astype(np.uint8), radii=0.003),
        )
        if has_flow:
            origins, vectors = flow_arrows(columns, t, flow_steps)
            rec.log("world/scene_flow", rr.Arrows3D(origins=origins, vectors=vectors, colors=[255, 60, 60]))
    rec.flush()


def flow_arrows(columns: dict, t: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Query points at t and their (valid) displacement over the next ``steps`` steps."""
    q = columns[keys.FLOW_QUERY_POINTS][t]
    disp = columns[keys.FLOW_DISPLACEMENTS][t][:steps]
    valid = columns[keys.FLOW_VALID][t][:steps]
    return q, (disp * valid[..., None]).sum(axis=0)


def write_snapshot(columns: dict, cams: list[str], t: int, path: Path, flow_steps: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = cams[0]
    fig = plt.figure(figsize=(13, 4.2))
    ax = fig.add_subplot(1, 3, 1)
    ax.imshow(columns[keys.rgb_key(cam)][t].transpose(1, 2, 0))
    ax.set_title(f"{cam} RGB, frame {t}")
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 2)
    depth = columns[keys.depth_key(cam)][t][0]
    im = ax.imshow(np.where(depth > 0, depth, np.nan), cmap="viridis")
    fig.colorbar(im, ax=ax, label="depth [m]")
    ax.set_title("metric depth (0 = no return)")
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    cloud = columns[keys.OBS_POINT_CLOUD][t]
    ax.scatter(cloud[:, 0], cloud[:, 1], cloud[:, 2], c=np.clip(cloud[:, 3:6], 0, 1), s=2)
    title = "point cloud"
    if keys.FLOW_DISPLACEMENTS in columns:
        origins, vectors = flow_arrows(columns, t, flow_steps)
        moving = np.linalg.norm(vectors, axis=1) > 1e-3
        ax.quiver(*origins[moving].T, *vectors[moving].T, color="red", linewidth=1.2)
        title += f" + scene flow over {flow_steps} steps ({int(moving.sum())} moving queries)"
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def visualize(cfg: VizConfig) -> tuple[Path, Path]:
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    columns, cams, fps = load_episode(cfg.repo_id, cfg.root, cfg.episode)
    n = len(columns[keys.ACTION])
    t = cfg.snapshot_frame if cfg.snapshot_frame is not None else n // 2
    if not 0 <= t < n:
        raise ValueError(f"snapshot_frame {t} is outside episode {cfg.episode} (0..{n - 1})")
    rrd = out / f"episode_{cfg.episode}.rrd"
    png = out / f"episode_{cfg.episode}_frame_{t}.png"
    write_rrd(columns, cams, rrd, cfg.flow_steps, fps)
    write_snapshot(columns, cams, t, png, cfg.flow_steps)
    print(f"wrote {rrd} (open with: rerun {rrd}) and {png}")
    return rrd, png


def main():
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.configs import parser

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    parser.wrap()(visualize)()


if __name__ == "__main__":
    main()
