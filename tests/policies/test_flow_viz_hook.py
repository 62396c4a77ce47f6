"""3dfdp draws its predicted flow with a renderer handed in from above: the policy calls the installed one
(the package's registration installs tools.flow_viz's) and never imports a viewer itself."""

import numpy as np
import pytest
import torch

from lerobot_flowpolicies import _registry
from lerobot_flowpolicies.policies.flow_diffusion import flow_viz_hook
from lerobot_flowpolicies.policies.flow_diffusion.modeling_flow_diffusion import FlowDiffusion3DPolicy
from lerobot_flowpolicies.tools.flow_viz import render_flow_quiver
from tests.policies.test_flow_diffusion import N_POINTS, T_F, M, obs_step, small_config


@pytest.fixture
def no_renderer():
    previous = flow_viz_hook.install_flow_renderer(None)
    yield
    flow_viz_hook.install_flow_renderer(previous)


def test_the_package_installs_tools_flow_viz_as_the_renderer(tmp_path):
    assert flow_viz_hook.flow_renderer() is _registry.render_policy_flow
    g = torch.Generator().manual_seed(0)
    flow = {
        "query_points": torch.rand(2, 5, 3, generator=g),
        "displacements": torch.rand(2, 4, 5, 3, generator=g) / 100,
        "point_cloud": torch.rand(2, 50, 6, generator=g),
    }
    img = flow_viz_hook.flow_renderer()(flow, tmp_path / "installed.png", "chunk 1")
    # what tools.flow_viz draws from batch element 0, pixel for pixel
    expected = render_flow_quiver(
        flow["query_points"][0].numpy(),
        flow["displacements"][0].numpy(),
        point_cloud=flow["point_cloud"][0, :, :3].numpy(),
        path=tmp_path / "direct.png",
        title="chunk 1",
    )
    assert (tmp_path / "installed.png").is_file()
    np.testing.assert_array_equal(img, expected)


def test_the_policy_calls_the_installed_renderer_every_kth_chunk(tmp_path, no_renderer):
    calls = []
    flow_viz_hook.install_flow_renderer(lambda flow, path, title: calls.append((flow, path, title)))
    policy = FlowDiffusion3DPolicy(small_config(flow_viz_dir=str(tmp_path / "viz"), flow_viz_every=2))
    policy.eval()
    for i in range(24):  # 3 chunks -> predictions 1 and 3 are drawn
        policy.select_action(obs_step(i))
    assert [(path, title) for _, path, title in calls] == [
        (tmp_path / "viz" / "flow_00001.png", "3dfdp predicted flow, chunk 1"),
        (tmp_path / "viz" / "flow_00003.png", "3dfdp predicted flow, chunk 3"),
    ]
    flow = calls[-1][0]
    assert flow is policy.last_flow
    assert flow["query_points"].shape == (1, M, 3) and flow["displacements"].shape == (1, T_F, M, 3)
    assert flow["point_cloud"].shape == (1, N_POINTS, 6)
    # the policy makes the directory; the renderer writes the files
    assert (tmp_path / "viz").is_dir() and not any((tmp_path / "viz").iterdir())


def test_without_a_renderer_the_policy_says_what_is_missing(tmp_path, no_renderer):
    policy = FlowDiffusion3DPolicy(small_config(flow_viz_dir=str(tmp_path / "viz")))
    policy.eval()
    with pytest.raises(RuntimeError, match="no flow renderer is installed.*install_flow_renderer"):
        policy.select_action(obs_step(0))
    assert not (tmp_path / "viz").exists()
