"""Independent check of recorded scene-flow labels against the simulator (tests, docs/data-stack.md).

Replays a recorded episode from its seed and, for labelled future positions of points on moving
bodies, casts a ray from the camera through each point: a correct label lies on the surface the
ray hits (same body), so |hit distance - point distance| is the label error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_flowpolicies.integration import keys

# Geom groups MuJoCo's renderer draws by default: the ray must see what the camera saw.
VISIBLE_GEOM_GROUPS = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)


def _restore(env, state):
    import mujoco

    env.data.qpos[:], env.data.qvel[:], env.data.mocap_pos[:], env.data.mocap_quat[:] = state
    mujoco.mj_forward(env.model, env.data)


def scene_flow_label_errors(
    root: str | Path,
    repo_id: str,
    episode: int = 0,
    frame_stride: int = 8,
    offsets: tuple[int, ...] = (4, 8, 16),
) -> np.ndarray:
    """Label errors in metres for visible points on moving bodies of one recorded episode."""
    import mujoco
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_flowpolicies.data.record import env_from_recording, executed_actions, load_recording_meta

    meta = load_recording_meta(root)
    ds = LeRobotDataset(repo_id, root=root, episodes=[episode])
    cols = ds.hf_dataset.with_format("numpy")
    seed = int(np.asarray(cols["episode_seed"]).ravel()[0])
    if seed != meta["episode_seeds"][episode]:
        raise ValueError(
            f"episode {episode}: frame seed {seed} != recorded seed {meta['episode_seeds'][episode]}"
        )
    env = env_from_recording(meta)
    camera = env.cameras[0]
    actions = executed_actions(meta, env, seed, np.asarray(cols[keys.ACTION]))
    n = len(actions)
    horizon = meta["flow_horizon"]
    extrinsics = np.asarray(cols[keys.extrinsics_key(camera)])
    queries = np.asarray(cols[keys.FLOW_QUERY_POINTS]).reshape(n, -1, 3).astype(np.float64)
    disp = np.asarray(cols[keys.FLOW_DISPLACEMENTS]).reshape(n, horizon, -1, 3).astype(np.float64)
    valid = np.asarray(cols[keys.FLOW_VALID]).reshape(n, horizon, -1)

    env.reset(seed=seed)
    states = []
    for t in range(n):
        d = env.data
        states.append((d.qpos.copy(), d.qvel.copy(), d.mocap_pos.copy(), d.mocap_quat.copy()))
        env.step(actions[t])

    geom = np.zeros(1, dtype=np.int32)

    def cast(origin, target):
        vec = target - origin
        dist = np.linalg.norm(vec)
        hit = mujoco.mj_ray(env.model, env.data, origin, vec / dist, VISIBLE_GEOM_GROUPS, 1, -1, geom)
        return hit, dist, int(env.model.geom_bodyid[geom[0]]) if geom[0] >= 0 else -1

    errors = []
    for t in range(0, n, frame_stride):
        _restore(env, states[t])
        origin = extrinsics[t][:3, 3].astype(np.float64)
        seen_on = np.array([cast(origin, q)[2] for q in queries[t]])
        for k in offsets:
            if t + k >= n or k > horizon:
                continue
            _restore(env, states[t + k])
            origin_k = extrinsics[t + k][:3, 3].astype(np.float64)
            future = queries[t] + disp[t, :k].sum(axis=0)
            moved = np.linalg.norm(future - queries[t], axis=1) > 1e-3
            for j in np.nonzero(moved & (valid[t, k - 1] > 0))[0]:
                hit, dist, body = cast(origin_k, future[j])
                if hit >= 0 and body == seen_on[j]:  # still visible, on the body it was seen on
                    errors.append(abs(hit - dist))
    return np.asarray(errors)
