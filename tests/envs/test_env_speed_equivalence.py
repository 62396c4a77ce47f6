"""The faster env step emits the same bytes: metaworld_3d observations (and per-point body ids) with the
plain depth context and the compiled FPS equal those of one multisampled context and the numpy FPS loop."""

import contextlib

import numpy as np
import pytest

from lerobot_flowpolicies.envs.configs import MetaWorld3DEnvConfig
from lerobot_flowpolicies.spatial import geometry as g


def _rollout(segmentation: bool, reference: bool, seeds=(0, 7), steps=4):
    env = MetaWorld3DEnvConfig(task="drawer-open-v3").make_single_env(segmentation=segmentation)
    env._ensure_env()
    env.rig.plain_depth_context = not reference
    rng = np.random.default_rng(0)
    out = []
    with g.numpy_fps_loop() if reference else contextlib.nullcontext():
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            out.append((obs, env.last_point_body_ids))
            for _ in range(steps):
                obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
                out.append((obs, env.last_point_body_ids))
    assert (env.rig._depth_renderer is env.rig._renderer) == reference
    return out


def _assert_same_bytes(a, b, where):
    assert a.keys() == b.keys(), where
    for key in a:
        if isinstance(a[key], dict):
            _assert_same_bytes(a[key], b[key], f"{where}/{key}")
        else:
            x, y = np.asarray(a[key]), np.asarray(b[key])
            assert x.dtype == y.dtype and x.shape == y.shape, f"{where}/{key}"
            assert x.tobytes() == y.tobytes(), f"{where}/{key}: {(x != y).sum()} values differ"


@pytest.mark.parametrize("segmentation", [False, True])
def test_metaworld_3d_fast_step_is_byte_identical(segmentation):
    new = _rollout(segmentation, reference=False)
    old = _rollout(segmentation, reference=True)
    assert len(new) == len(old) == 10
    for i, ((obs_new, ids_new), (obs_old, ids_old)) in enumerate(zip(new, old, strict=True)):
        _assert_same_bytes(obs_new, obs_old, f"frame {i}")
        if segmentation:
            assert ids_new.tobytes() == ids_old.tobytes(), f"frame {i}: body ids differ"
        else:
            assert ids_new is None and ids_old is None
    assert not np.array_equal(new[1][0]["point_cloud"], new[2][0]["point_cloud"])  # the scene did move
