"""2D image backbones with a feature-pyramid output at a chosen stride (3DFA scene tokens).

``ImageFeaturePyramid(name, ...)`` runs a ResNet over (B, 3, H, W) RGB in [0, 1] (normalising with
the backbone's own statistics), feeds its stages to a torchvision FeaturePyramidNetwork and returns
the level at ``output_stride`` (8 by default, the authors' "res3"), (B, out_channels, H/8, W/8).

Backbones: torchvision ``resnet18/34/50/101`` (``pretrained_weights`` a torchvision weights name such
as ``"ResNet18_Weights.IMAGENET1K_V1"`` or a local ``.pth`` state-dict path; None = from scratch),
and ``clip_rn50``: CLIP's modified ResNet-50 (3-conv stem, anti-aliased strides), which the paper
uses frozen. CLIP weights are never downloaded: ``pretrained_weights`` must be a local file (the
OpenAI ``RN50.pt`` TorchScript archive or a state dict with ``visual.*`` keys).

``num_stages`` truncates the ResNet (e.g. 2 keeps layer1-layer2, enough for stride 8) so a CPU
model does not pay for stages it never uses. Of the pyramid only the path to the returned level is
kept (the lateral convs of that level and the coarser ones, that level's output conv): every
parameter gets a gradient, as DDP expects.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

TORCHVISION_RESNETS = ("resnet18", "resnet34", "resnet50", "resnet101")
BACKBONES = TORCHVISION_RESNETS + ("clip_rn50",)
# stride of the output of each ResNet stage (layer1..layer4)
STAGE_STRIDES = (4, 8, 16, 32)


class BackboneWeightsError(ValueError):
    pass


def _replace_bn_with_gn(module: nn.Module) -> nn.Module:
    """GroupNorm (about 16 channels per group) for from-scratch training at small batch sizes."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            groups = max(1, child.num_features // 16)
            setattr(module, name, nn.GroupNorm(groups, child.num_features))
        else:
            _replace_bn_with_gn(child)
    return module


class _TorchvisionResNetStages(nn.Module):
    def __init__(self, name: str, pretrained_weights: str | None, num_stages: int):
        super().__init__()
        import torchvision

        weights = None
        state_dict = None
        if pretrained_weights:
            if Path(pretrained_weights).is_file():
                state_dict = torch.load(pretrained_weights, map_location="cpu", weights_only=True)
            else:
                weights = pretrained_weights  # torchvision resolves "ResNet18_Weights.IMAGENET1K_V1"
        net = getattr(torchvision.models, name)(weights=weights)
        if state_dict is not None:
            missing, unexpected = net.load_state_dict(state_dict, strict=False)
            if len(missing) > 2:  # only the classifier may be absent
                raise BackboneWeightsError(
                    f"{pretrained_weights}: weights do not match {name}; missing {missing[:5]}..."
                )
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.stages = nn.ModuleList([net.layer1, net.layer2, net.layer3, net.layer4][:num_stages])
        self.channels = [
            (s[-1].conv3 if hasattr(s[-1], "conv3") else s[-1].conv2).out_channels for s in self.stages
        ]

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


class _ClipBottleneck(nn.Module):
    """CLIP ModifiedResNet bottleneck: stride by average pooling, not by a strided conv."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu1 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu2 = nn.ReLU(inplace=True)
        self.avgpool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu3 = nn.ReLU(inplace=True)
        self.downsample = None
        if stride > 1 or inplanes != planes * 4:
            self.downsample = nn.Sequential(
                OrderedDict(
                    [
                        ("-1", nn.AvgPool2d(stride)),
                        ("0", nn.Conv2d(inplanes, planes * 4, 1, stride=1, bias=False)),
                        ("1", nn.BatchNorm2d(planes * 4)),
                    ]
                )
            )

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu1(self.bn1(self.conv1(x)))
        out = self.relu2(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(self.avgpool(out)))
        return self.relu3(out + identity)


class _ClipRN50Stages(nn.Module):
    """The convolutional trunk of CLIP RN50 (no attention pool), parameter names as in CLIP's `visual`."""

    def __init__(self, pretrained_weights: str | None, num_stages: int):
        super().__init__()
        if not pretrained_weights or not Path(pretrained_weights).is_file():
            raise BackboneWeightsError(
                "backbone 'clip_rn50' needs CLIP's RN50 weights as a local file "
                f"(pretrained_backbone_weights={pretrained_weights!r} is not a file); nothing is downloaded. "
                "Point it at OpenAI's RN50.pt, or use a torchvision backbone such as 'resnet50' "
                "(pretrained_backbone_weights=null trains it from scratch)"
            )
        width, layers = 64, (3, 4, 6, 3)
        self.conv1 = nn.Conv2d(3, width // 2, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width // 2)
        self.relu1 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(width // 2, width // 2, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width // 2)
        self.relu2 = nn.ReLU(inplace=True)
        self.conv3 = nn.Conv2d(width // 2, width, 3, padding=1, bias=False)
        self.bn3 = nn.BatchNorm2d(width)
        self.relu3 = nn.ReLU(inplace=True)
        self.avgpool = nn.AvgPool2d(2)
        inplanes = width
        stages = []
        for i, blocks in enumerate(layers[:num_stages]):
            planes = width * 2**i
            mods = [_ClipBottleneck(inplanes, planes, 1 if i == 0 else 2)]
            inplanes = planes * 4
            mods += [_ClipBottleneck(inplanes, planes) for _ in range(1, blocks)]
            stages.append(nn.Sequential(*mods))
        for i, s in enumerate(stages):
            self.add_module(f"layer{i + 1}", s)
        self.stage_names = [f"layer{i + 1}" for i in range(len(stages))]
        self.channels = [width * 2**i * 4 for i in range(len(stages))]
        self._load(pretrained_weights)

    def _load(self, path: str):
        try:
            obj = torch.jit.load(path, map_location="cpu")
            state = obj.state_dict()
        except (RuntimeError, ValueError):
            state = torch.load(path, map_location="cpu", weights_only=True)
        if any(k.startswith("visual.") for k in state):  # a full CLIP model: keep the image tower
            state = {k.removeprefix("visual."): v for k, v in state.items() if k.startswith("visual.")}
        state = {k: v.float() for k, v in state.items()}
        own = self.state_dict()
        picked = {k: v for k, v in state.items() if k in own}
        missing = [k for k in own if k not in picked]
        if missing:
            raise BackboneWeightsError(f"{path}: not a CLIP RN50 checkpoint; missing {missing[:5]} ...")
        self.load_state_dict(picked)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.relu1(self.bn1(self.conv1(x)))
        x = self.relu2(self.bn2(self.conv2(x)))
        x = self.avgpool(self.relu3(self.bn3(self.conv3(x))))
        feats = []
        for name in self.stage_names:
            x = getattr(self, name)(x)
            feats.append(x)
        return feats


class ImageFeaturePyramid(nn.Module):
    """RGB (B, 3, H, W) in [0, 1] -> features (B, out_channels, H / stride, W / stride)."""

    def __init__(
        self,
        name: str = "resnet50",
        out_channels: int = 120,
        output_stride: int = 8,
        pretrained_weights: str | None = None,
        num_stages: int = 4,
        freeze: bool = False,
        use_group_norm: bool = False,
    ):
        super().__init__()
        from torchvision.ops import FeaturePyramidNetwork

        if name not in BACKBONES:
            raise ValueError(f"backbone must be one of {BACKBONES}, got {name!r}")
        if output_stride not in STAGE_STRIDES:
            raise ValueError(f"output_stride must be one of {STAGE_STRIDES}, got {output_stride}")
        level = STAGE_STRIDES.index(output_stride)
        if not 1 <= num_stages <= 4 or level >= num_stages:
            raise ValueError(
                f"num_stages={num_stages} cannot give stride {output_stride}: need num_stages in [{level + 1}, 4]"
            )
        if name == "clip_rn50":
            self.trunk = _ClipRN50Stages(pretrained_weights, num_stages)
            mean, std = CLIP_MEAN, CLIP_STD
        else:
            self.trunk = _TorchvisionResNetStages(name, pretrained_weights, num_stages)
            mean, std = IMAGENET_MEAN, IMAGENET_STD
        if use_group_norm:
            if pretrained_weights:
                raise ValueError("use_group_norm replaces BatchNorm and would discard pretrained statistics")
            _replace_bn_with_gn(self.trunk)
        self.freeze = freeze
        if freeze:
            for p in self.trunk.parameters():
                p.requires_grad_(False)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        self.level = level
        self.fpn = FeaturePyramidNetwork(self.trunk.channels, out_channels)
        # Finer levels' lateral convs and other levels' output convs never reach the returned level:
        # dropped after construction, so the kept blocks are initialised exactly as with the full FPN.
        for j in range(len(self.trunk.channels)):
            if j < level:
                self.fpn.inner_blocks[j] = nn.Identity()
            if j != level:
                self.fpn.layer_blocks[j] = nn.Identity()
        self.out_channels = out_channels
        self.output_stride = output_stride

    def train(self, mode: bool = True):
        super().train(mode)
        if self.freeze:  # a frozen backbone keeps its BatchNorm statistics
            self.trunk.eval()
        return self

    def forward(self, rgb: Tensor) -> Tensor:
        x = (rgb - self.mean) / self.std
        if x.device.type == "cpu":
            # oneDNN's convolutions are faster on NHWC input, at inference and in training (docs/notes.md).
            # The weights stay contiguous (safetensors saves only contiguous tensors), so checkpoints are
            # unchanged.
            x = x.contiguous(memory_format=torch.channels_last)
        feats = self.trunk(x)
        # torchvision FeaturePyramidNetwork.forward's top-down pass, stopped at the returned level
        top = self.fpn.inner_blocks[-1](feats[-1])
        for j in range(len(feats) - 2, self.level - 1, -1):
            lateral = self.fpn.inner_blocks[j](feats[j])
            top = lateral + F.interpolate(top, size=lateral.shape[-2:], mode="nearest")
        return self.fpn.layer_blocks[self.level](top)
