"""Flow labels from 2D point tracks (data/flow_from_tracks.py): lifting and label layout, by hand."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_flowpolicies.data.flow_from_tracks import TrackError, flow_labels_from_points, lift_tracks
from lerobot_flowpolicies.integration.keys import FLOW_DISPLACEMENTS, FLOW_QUERY_POINTS, FLOW_VALID

K = np.array([[10.0, 0.0, 2.0], [0.0, 20.0, 1.0], [0.0, 0.0, 1.0]])
# world-from-camera: 90 degrees about z (camera x -> world y, camera y -> world -x), then t = (1, 2, 3)
E = np.array([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]])


def test_lift_tracks_hand_computed():
    depth = np.zeros((1, 3, 4))  # one frame, H=3, W=4
    depth[0, 1, 3] = 2.0
    depth[0, 2, 1] = 0.5
    tracks = np.array(
        [
            [
                [3.0, 1.0],  # pixel centre (3, 1), depth 2
                [1.4, 2.2],  # sub-pixel: depth of the nearest pixel (1, 2), position of (1.4, 2.2)
                [3.0, 1.0],  # the tracker says occluded
                [3.6, 1.0],  # rounds to u=4: outside the 4-pixel-wide image
                [0.0, 0.0],  # depth 0 there: no measurement
                [np.nan, 1.0],
            ]
        ]
    )
    visible = np.array([[True, True, False, True, True, True]])
    points, known = lift_tracks(tracks, visible, depth, K, E)
    assert known.tolist() == [[True, True, False, False, False, False]]
    # camera (0.2, 0, 2) -> world (-0, 0.2, 2) + (1, 2, 3)
    np.testing.assert_allclose(points[0, 0], [1.0, 2.2, 5.0], atol=1e-12)
    # camera ((1.4 - 2) / 10 * 0.5, (2.2 - 1) / 20 * 0.5, 0.5) = (-0.03, 0.03, 0.5) -> world (-0.03, -0.03, 0.5) + t
    np.testing.assert_allclose(points[0, 1], [0.97, 1.97, 3.5], atol=1e-12)
    assert np.isnan(points[0, 2:]).all()


def test_lift_tracks_rejects_mismatched_shapes():
    with pytest.raises(TrackError, match=r"tracks must be \(T, N, 2\).*got shape \(2, 3\)"):
        lift_tracks(np.zeros((2, 3)), np.ones((2, 3)), np.ones((2, 4, 4)), K, E)
    with pytest.raises(TrackError, match=r"visibility must be \(T, N\) = \(2, 3\).*got shape \(2, 2\)"):
        lift_tracks(np.zeros((2, 3, 2)), np.ones((2, 2)), np.ones((2, 4, 4)), K, E)
    with pytest.raises(TrackError, match=r"depth must be \(T, H, W\) with T = 2.*got shape \(3, 4, 4\)"):
        lift_tracks(np.zeros((2, 3, 2)), np.ones((2, 3)), np.ones((3, 4, 4)), K, E)


def test_flow_labels_layout_occlusion_and_padding_hand_computed():
    # 4 frames, 2 tracks; track 1 is lost at frame 2 and found again at frame 3
    points = np.array(
        [
            [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
            [[0.0, 0.1, 0.0], [1.0, 0.0, 0.2]],
            [[0.0, 0.3, 0.0], [np.nan] * 3],
            [[0.0, 0.6, 0.0], [1.0, 0.0, 0.9]],
        ]
    )
    known = np.array([[True, True], [True, True], [True, False], [True, True]])
    out = flow_labels_from_points(points, known, num_queries=2, horizon=3)
    q, d, v = out[FLOW_QUERY_POINTS], out[FLOW_DISPLACEMENTS], out[FLOW_VALID]
    assert q.shape == (4, 2, 3) and d.shape == (4, 3, 2, 3) and v.shape == (4, 3, 2)
    assert q.dtype == d.dtype == v.dtype == np.float32
    # frame 0: FPS starts at track 0, then track 1
    np.testing.assert_allclose(q[0], points[0])
    np.testing.assert_allclose(d[0, :, 0], [[0, 0.1, 0], [0, 0.2, 0], [0, 0.3, 0]], atol=1e-7)
    assert v[0, :, 0].tolist() == [1, 1, 1]
    # track 1: step 1 known, step 2 ends at the occlusion and the label stays ended after it
    np.testing.assert_allclose(d[0, :, 1], [[0, 0, 0.2], [0, 0, 0], [0, 0, 0]], atol=1e-7)
    assert v[0, :, 1].tolist() == [1, 0, 0]
    # frame 1: the episode ends after step 2
    assert v[1, :, 0].tolist() == [1, 1, 0] and v[1, :, 1].tolist() == [0, 0, 0]
    # frame 2: only track 0 is a candidate; the second slot is FPS padding (first query repeated, never valid)
    np.testing.assert_allclose(q[2], [[0, 0.3, 0], [0, 0.3, 0]])
    assert v[2, :, 0].tolist() == [1, 0, 0] and v[2, :, 1].tolist() == [0, 0, 0]
    np.testing.assert_allclose(d[2, 0, 0], [0, 0.3, 0], atol=1e-7)
    # last frame: no future step
    assert not v[3].any() and not d[3].any()
    # summing the valid steps gives the true future position
    np.testing.assert_allclose(q[0, 0] + d[0, :, 0].sum(0), points[3, 0], atol=1e-6)


def test_flow_labels_workspace_bounds_exclude_candidates():
    points = np.array([[[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]], [[0.0, 0.0, 0.1], [5.0, 0.0, 0.0]]])
    out = flow_labels_from_points(
        points, np.ones((2, 2), bool), num_queries=2, horizon=1, bounds_min=[-1, -1, -1], bounds_max=[1, 1, 1]
    )
    np.testing.assert_allclose(
        out[FLOW_QUERY_POINTS][0], [[0, 0, 0], [0, 0, 0]]
    )  # the far track is not a query
    assert out[FLOW_VALID][0, 0].tolist() == [1, 0]
    with pytest.raises(TrackError, match="both bounds_min and bounds_max"):
        flow_labels_from_points(points, np.ones((2, 2), bool), bounds_min=[0, 0, 0])
