"""Scene-flow labels: hand-computed body-frame math, and agreement with a fresh ray cast of the scene."""

import numpy as np
import pytest

from lerobot_flowpolicies.data import scene_flow as sf


def _pose(pos, rot):
    return np.concatenate([np.asarray(pos, float), np.asarray(rot, float).reshape(9)])


def test_labels_follow_a_rotating_and_translating_body():
    rz90 = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    # body 1: identity at t=0, then rotated 90 deg about z and moved +1 in x at t=1; body 0 static world
    poses = np.stack(
        [
            np.stack([_pose([0, 0, 0], np.eye(3)), _pose([0, 0, 0], np.eye(3))]),
            np.stack([_pose([0, 0, 0], np.eye(3)), _pose([1, 0, 0], rz90)]),
        ]
    )
    points = np.array([[1.0, 0.0, 0.0], [5.0, 5.0, 5.0], [2.0, 2.0, 0.0]])
    body_ids = np.array([1, 0, -1])
    disp, valid = sf.scene_flow_labels(points, body_ids, poses, t=0, horizon=3)
    # (1,0,0) on body 1 -> R(1,0,0) + (1,0,0) = (1,1,0): displacement (0,1,0); others static
    np.testing.assert_allclose(disp[0], [[0, 1, 0], [0, 0, 0], [0, 0, 0]], atol=1e-12)
    assert valid[:, 0].tolist() == [1.0, 0.0, 0.0]  # only one future frame exists
    assert not disp[1:].any()


def test_tracked_points_follow_their_bodies_from_the_first_frame():
    rz90 = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    poses = np.stack(
        [  # body 1: identity, then rotated 90 deg about z and moved +1 in x, then moved +1 in y too
            np.stack([_pose([0, 0, 0], np.eye(3)), _pose([0, 0, 0], np.eye(3))]),
            np.stack([_pose([0, 0, 0], np.eye(3)), _pose([1, 0, 0], rz90)]),
            np.stack([_pose([0, 0, 0], np.eye(3)), _pose([1, 1, 0], rz90)]),
        ]
    )
    points = np.array([[1.0, 0.0, 0.0], [5.0, 5.0, 5.0], [2.0, 2.0, 0.0]])
    track = sf.tracked_points(points, np.array([1, 0, -1]), poses)
    np.testing.assert_allclose(track[:, 0], [[1, 0, 0], [1, 1, 0], [1, 2, 0]], atol=1e-12)  # R(1,0,0) + x_b
    np.testing.assert_allclose(track[:, 1:], np.broadcast_to(points[1:], (3, 2, 3)), atol=1e-12)  # static
    # seen at frame 1 instead: the same trajectory from there on
    np.testing.assert_allclose(
        sf.tracked_points(track[1], np.array([1, 0, -1]), poses, t0=1), track, atol=1e-12
    )


@pytest.mark.parametrize("mode", ["per_frame", "tracked"])
def test_recorder_labels_with_per_frame_or_tracked_query_points(mode):
    from lerobot_flowpolicies.data.record import _add_scene_flow
    from lerobot_flowpolicies.integration import keys

    rng = np.random.default_rng(0)
    n, m, frames, horizon = 60, 8, 4, 3
    # body 1 (the first half of every cloud) moves +1 cm in x per frame; body 0 is static
    poses = np.stack(
        [
            np.stack([_pose([0, 0, 0], np.eye(3)), _pose([0.01 * t, 0, 0], np.eye(3))])
            for t in range(frames + 1)
        ]
    )
    base = rng.random((n, 6)).astype(np.float32)
    ids = np.array([1] * (n // 2) + [0] * (n // 2))
    episode, body_ids = [], []
    for t in range(frames):
        cloud = base.copy()
        cloud[: n // 2, 0] += 0.01 * t
        cloud = cloud[rng.permutation(n)] if t else cloud  # later clouds in another order, as a new render
        order = np.array([np.flatnonzero((base[:, 1:3] == row[1:3]).all(1))[0] for row in cloud])
        episode.append({keys.OBS_POINT_CLOUD: cloud})
        body_ids.append(ids[order])
    _add_scene_flow(episode, poses, body_ids, m, horizon, mode)
    first = episode[0][keys.FLOW_QUERY_POINTS]
    on_body = np.isin(first[:, 1:3], base[: n // 2, 1:3]).all(1)
    assert 0 < on_body.sum() < m  # FPS picks points on both bodies
    for t, frame in enumerate(episode):
        queries = frame[keys.FLOW_QUERY_POINTS]
        if mode == "tracked":  # the first frame's points, moved with their body
            expected = first + np.where(on_body[:, None], [0.01 * t, 0, 0], 0.0)
        else:  # this frame's own FPS points
            expected = episode[t][keys.OBS_POINT_CLOUD][
                sf.select_query_points(episode[t][keys.OBS_POINT_CLOUD], m), :3
            ]
        np.testing.assert_allclose(queries, expected, atol=1e-6)
        moving = np.isin(queries[:, 1:3], base[: n // 2, 1:3]).all(1)
        steps = min(horizon, frames - t)  # poses exist up to frame `frames`
        np.testing.assert_allclose(frame[keys.FLOW_DISPLACEMENTS][:steps, moving, 0], 0.01, atol=1e-6)
        np.testing.assert_allclose(frame[keys.FLOW_DISPLACEMENTS][:steps, ~moving], 0.0, atol=1e-6)
        assert frame[keys.FLOW_VALID][:steps].all() and not frame[keys.FLOW_VALID][steps:].any()


def test_query_points_are_deterministic_fps():
    rng = np.random.default_rng(0)
    cloud = rng.random((300, 6)).astype(np.float32)
    a = sf.select_query_points(cloud, 20)
    b = sf.select_query_points(cloud.copy(), 20)
    assert np.array_equal(a, b) and len(set(a.tolist())) == 20 and a[0] == 0


@pytest.mark.slow
def test_labels_match_fresh_ray_casts_on_recorded_episode(metaworld_dataset):
    """Labelled future points of moving bodies lie on the surface a fresh ray cast hits (<= 2 mm)."""
    from lerobot_flowpolicies.data.flow_check import scene_flow_label_errors

    errors = scene_flow_label_errors(metaworld_dataset, "local/mw_test", episode=0)
    assert len(errors) > 50, f"too few visible moving points to judge ({len(errors)})"
    within = (errors < 0.002).mean()
    assert within >= 0.95, f"only {within:.1%} of {len(errors)} moving visible points within 2 mm"


def test_recorder_rejects_an_unknown_query_point_mode():
    from lerobot_flowpolicies.data.record import RecordConfig

    with pytest.raises(
        ValueError, match=r"flow_query_points must be one of \('per_frame', 'tracked'\), got 'fps'"
    ):
        RecordConfig(flow_query_points="fps")
