"""The 3dfa image backbone: NHWC on CPU must not change what it computes."""

import torch
import torch.nn.functional as F


def test_backbone_nhwc_path_matches_the_default_layout():
    from lerobot_flowpolicies.nn.image_backbones import ImageFeaturePyramid

    torch.manual_seed(0)
    net = ImageFeaturePyramid("resnet18", 16, 8, None, 3, use_group_norm=True).eval()
    rgb = torch.rand(2, 3, 32, 48)
    with torch.no_grad():
        out = net(rgb)
        # the same computation on NCHW input: trunk, then the FPN's top-down pass to stride 8
        feats = net.trunk((rgb - net.mean) / net.std)
        top = net.fpn.inner_blocks[2](feats[2])
        top = net.fpn.inner_blocks[1](feats[1]) + F.interpolate(top, size=feats[1].shape[-2:], mode="nearest")
        reference = net.fpn.layer_blocks[1](top)
    assert out.is_contiguous(memory_format=torch.channels_last)  # the fast path is taken
    assert not feats[0].is_contiguous(memory_format=torch.channels_last)
    assert out.shape == (2, 16, 4, 6)
    torch.testing.assert_close(out, reference, rtol=1e-4, atol=1e-5)
    assert all(
        p.is_contiguous() for p in net.state_dict().values()
    )  # safetensors saves contiguous tensors only
