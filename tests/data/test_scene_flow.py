"""Scene-flow labels: hand-computed body-frame math, and agreement with a fresh ray cast of the scene."""

import numpy as np
import pytest

from lerobot_flowpolicies.data import scene_flow as sf


def _pose(pos, rot):
    return np.concatenate([np.asarray(pos, float), np.asarray(rot, float).reshape(9)])


def test_labels_follow_a_rotating_and_translating_body():
    rz90 = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    # body 1: identity at t=0, then rotated 90 deg about z and moved +1 in x at t=1; body 0 static world
    poses = np.stack([
        np.stack([_pose([0, 0, 0], np.eye(3)), _pose([0, 0, 0], np.eye(3))]),
        np.stack([_pose([0, 0, 0], np.eye(3)), _pose([1, 0, 0], rz90)]),
    ])
    points = np.array([[1.0, 0.0, 0.0], [5.0, 5.0, 5.0], [2.0, 2.0, 0.0]])
    body_ids = np.array([1, 0, -1])
    disp, valid = sf.scene_flow_labels(points, body_ids, poses, t=0, horizon=3)
    # (1,0,0) on body 1 -> R(1,0,0) + (1,0,0) = (1,1,0): displacement (0,1,0); others static
    np.testing.assert_allclose(disp[0], [[0, 1, 0], [0, 0, 0], [0, 0, 0]], atol=1e-12)
    assert valid[:, 0].tolist() == [1.0, 0.0, 0.0]  # only one future frame exists
    assert not disp[1:].any()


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
