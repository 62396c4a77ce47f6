"""The function 3dfdp's ``--policy.flow_viz_dir`` draws a predicted flow with, handed in from above.

Drawing is a viewer's job (``tools/flow_viz.py``, matplotlib), two floors above the policies
(docs/design.md#layers), and a modeling file imports no viewer. So the policy decides when and where
(every ``flow_viz_every``-th chunk, ``flow_viz_dir/flow_<n>.png``) and calls whatever renderer is
installed here; the package's registration installs ``tools.flow_viz.render_policy_flow`` when
``lerobot_flowpolicies`` is imported, so ``lerobot-eval --policy.flow_viz_dir=DIR`` draws without any
set-up. A test or a tool may install another one.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

# renderer(flow, path, title): `flow` is the policy's `last_flow` (batched tensors: query_points (B, M, 3),
# displacements (B, T_f, M, 3), point_cloud (B, N, C)); it draws batch element 0 into the PNG at `path`.
FlowRenderer = Callable[[dict[str, Any], Path, str], Any]

_renderer: FlowRenderer | None = None


def install_flow_renderer(renderer: FlowRenderer | None) -> FlowRenderer | None:
    """Make ``renderer`` the one the policy calls; returns the one it replaces (to restore it)."""
    global _renderer
    previous, _renderer = _renderer, renderer
    return previous


def flow_renderer() -> FlowRenderer:
    if _renderer is None:
        raise RuntimeError(
            "flow_viz_dir is set but no flow renderer is installed: expected the one `import "
            "lerobot_flowpolicies` installs (tools.flow_viz.render_policy_flow), found none; install one "
            "with lerobot_flowpolicies.policies.flow_diffusion.flow_viz_hook.install_flow_renderer"
        )
    return _renderer
