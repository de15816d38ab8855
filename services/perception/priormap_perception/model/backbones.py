"""Image backbones: VoVNetV2 with eSE (the FCOS3D-pretrained VoVNet-99 of AV2 camera detectors) and ResNet.

Both return the outputs of their four stages at strides 4, 8, 16, 32. VoVNet's module names follow the
public VoVNetV2 checkpoints (`stem.stem_1/conv.weight`, `stage2.OSA2_1.layers.0.OSA2_1_0/conv.weight`,
`stage2.OSA2_1.concat.OSA2_1_concat/conv.weight`, `stage2.OSA2_1.ese.fc.weight`, ...), so an FCOS3D
checkpoint loads with `load_backbone_checkpoint` from a local path.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812  # the usual alias
from torch import Tensor, nn

from priormap.errors import InvalidArgument, NotFound
from priormap_perception.model.config import BackboneConfig

CHECKPOINT_PREFIXES = ("module.", "img_backbone.", "backbone.", "model.")
"""Prefixes stripped from checkpoint keys (DDP wrappers, mmdet3d detectors)."""


def _conv_bn_relu(
    name: str, cin: int, cout: int, kernel: int, stride: int = 1
) -> list[tuple[str, nn.Module]]:
    """A conv (no bias), BN and ReLU named `<name>/conv`, `<name>/norm`, `<name>/relu`."""
    return [
        (f"{name}/conv", nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False)),
        (f"{name}/norm", nn.BatchNorm2d(cout)),
        (f"{name}/relu", nn.ReLU(inplace=True)),
    ]


class EffectiveSE(nn.Module):
    """Effective squeeze-excitation: x * hard_sigmoid(fc(mean(x)))."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.fc = nn.Conv2d(channels, channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) -> (B, C, H, W)."""
        gate = F.hardsigmoid(self.fc(x.mean(dim=(2, 3), keepdim=True)))  # (B, C, 1, 1)
        return x * gate


class OSAModule(nn.Module):
    """One-shot aggregation: a chain of 3x3 convs whose outputs are all concatenated, then 1x1 + eSE."""

    def __init__(self, cin: int, mid: int, cout: int, num_layers: int, name: str, identity: bool) -> None:
        super().__init__()
        self.identity = identity
        self.layers = nn.ModuleList()
        width = cin
        for i in range(num_layers):
            self.layers.append(nn.Sequential(OrderedDict(_conv_bn_relu(f"{name}_{i}", width, mid, 3))))
            width = mid
        self.concat = nn.Sequential(
            OrderedDict(_conv_bn_relu(f"{name}_concat", cin + num_layers * mid, cout, 1))
        )
        self.ese = EffectiveSE(cout)

    def forward(self, x: Tensor) -> Tensor:
        """(B, cin, H, W) -> (B, cout, H, W)."""
        outputs = [x]
        y = x
        for layer in self.layers:
            y = layer(y)
            outputs.append(y)
        out: Tensor = self.ese(self.concat(torch.cat(outputs, dim=1)))
        return out + x if self.identity else out


class VoVNet(nn.Module):
    """VoVNetV2 (eSE, residual OSA modules); `VoVNet(BackboneConfig())` is VoVNet-99."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        s1, s2, s3 = config.stem_channels
        self.stem = nn.Sequential(
            OrderedDict(
                _conv_bn_relu("stem_1", 3, s1, 3, 2)
                + _conv_bn_relu("stem_2", s1, s2, 3, 1)
                + _conv_bn_relu("stem_3", s2, s3, 3, 2)
            )
        )
        self.stage_names: list[str] = []
        width = s3
        for i in range(4):
            stage_num = i + 2
            stage = nn.Sequential()
            if stage_num > 2:
                stage.add_module("Pooling", nn.MaxPool2d(3, 2, ceil_mode=True))
            for j in range(config.blocks_per_stage[i]):
                name = f"OSA{stage_num}_{j + 1}"
                stage.add_module(
                    name,
                    OSAModule(
                        width,
                        config.stage_channels[i],
                        config.stage_out_channels[i],
                        config.layers_per_block,
                        name,
                        identity=j > 0,
                    ),
                )
                width = config.stage_out_channels[i]
            self.add_module(f"stage{stage_num}", stage)
            self.stage_names.append(f"stage{stage_num}")
        self.out_channels = tuple(config.stage_out_channels)

    def forward(self, x: Tensor) -> list[Tensor]:
        """(B, 3, H, W) -> 4 maps at strides 4, 8, 16, 32."""
        x = self.stem(x)
        outs = []
        for name in self.stage_names:
            x = getattr(self, name)(x)
            outs.append(x)
        return outs

    def frozen_modules(self, frozen_stages: int) -> list[nn.Module]:
        """Stem (0) and the first `frozen_stages` stages."""
        if frozen_stages < 0:
            return []
        return [self.stem] + [getattr(self, n) for n in self.stage_names[:frozen_stages]]


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs)."""

    expansion = 1

    def __init__(self, cin: int, width: int, stride: int) -> None:
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = _projection(cin, cout, stride)

    def forward(self, x: Tensor) -> Tensor:
        """(B, cin, H, W) -> (B, cout, H / stride, W / stride)."""
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class Bottleneck(nn.Module):
    """ResNet bottleneck block (1x1, 3x3 with the stride, 1x1 x4)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int) -> None:
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.downsample = _projection(cin, cout, stride)

    def forward(self, x: Tensor) -> Tensor:
        """(B, cin, H, W) -> (B, cout, H / stride, W / stride)."""
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


def _projection(cin: int, cout: int, stride: int) -> nn.Sequential | None:
    if cin == cout and stride == 1:
        return None
    return nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))


class ResNet(nn.Module):
    """ResNet with torchvision-style parameter names (conv1, bn1, layer1..layer4)."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        block: type[BasicBlock] | type[Bottleneck] = (
            BasicBlock if config.resnet_block == "basic" else Bottleneck
        )
        stem = config.stem_channels[0]
        self.conv1 = nn.Conv2d(3, stem, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        width_in = stem
        outs = []
        self.layers = nn.ModuleList()
        for i, (width, count) in enumerate(zip(config.stage_channels, config.blocks_per_stage, strict=True)):
            blocks = []
            for j in range(count):
                blocks.append(block(width_in, width, 2 if (j == 0 and i > 0) else 1))
                width_in = width * block.expansion
            self.layers.append(nn.Sequential(*blocks))
            outs.append(width_in)
        self.out_channels = tuple(outs)

    def forward(self, x: Tensor) -> list[Tensor]:
        """(B, 3, H, W) -> 4 maps at strides 4, 8, 16, 32."""
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        outs = []
        for layer in self.layers:
            x = layer(x)
            outs.append(x)
        return outs

    def frozen_modules(self, frozen_stages: int) -> list[nn.Module]:
        """Stem (0) and the first `frozen_stages` stages."""
        if frozen_stages < 0:
            return []
        return [self.conv1, self.bn1, *list(self.layers)[:frozen_stages]]


def build_backbone(config: BackboneConfig) -> VoVNet | ResNet:
    """The (randomly initialised) backbone of `config`; `load_backbone_checkpoint` loads its weights."""
    net: VoVNet | ResNet = VoVNet(config) if config.arch == "vovnet" else ResNet(config)
    for module in net.frozen_modules(config.frozen_stages):
        module.requires_grad_(False)
    return net


@dataclass(frozen=True)
class LoadReport:
    """What a checkpoint load matched.

    Attributes:
        loaded: parameter/buffer names taken from the checkpoint.
        missing: model names the checkpoint lacks (left at their initial values).
        unexpected: checkpoint names the model has no use for.
        mismatched: names present in both with different shapes (not loaded).
    """

    loaded: tuple[str, ...]
    missing: tuple[str, ...]
    unexpected: tuple[str, ...]
    mismatched: tuple[str, ...]


def load_backbone_checkpoint(net: nn.Module, path: str | Path) -> LoadReport:
    """Load backbone weights from a local checkpoint (a state dict, or a dict with `state_dict`/`model`).

    Keys of a whole detector are reduced to the backbone's: known prefixes (`img_backbone.`, `backbone.`,
    `module.`) are stripped; keys of other parts (necks, heads) are reported as unexpected. BatchNorm
    `num_batches_tracked` counters are not required.

    Raises:
        NotFound: no file at `path`.
        InvalidArgument: the file holds no state dict, or nothing of it matches the backbone.
    """
    file = Path(path)
    if not file.is_file():
        raise NotFound("checkpoint", f"no backbone checkpoint at {file}")
    raw = torch.load(file, map_location="cpu", weights_only=True)
    if isinstance(raw, dict) and "state_dict" in raw:
        raw = raw["state_dict"]
    elif isinstance(raw, dict) and "model" in raw and isinstance(raw["model"], dict):
        raw = raw["model"]
    if not isinstance(raw, dict):
        raise InvalidArgument("checkpoint", f"{file} holds no state dict")
    state: dict[str, Tensor] = {}
    for key, value in raw.items():
        name = str(key)
        stripped = True
        while stripped:
            stripped = False
            for prefix in CHECKPOINT_PREFIXES:
                if name.startswith(prefix):
                    name, stripped = name[len(prefix) :], True
        if isinstance(value, Tensor):
            state[name] = value
    own = net.state_dict()
    loaded = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    mismatched = tuple(sorted(k for k in state if k in own and own[k].shape != state[k].shape))
    if not loaded:
        raise InvalidArgument("checkpoint", f"no key of {file} matches the backbone")
    net.load_state_dict(loaded, strict=False)
    missing = tuple(sorted(k for k in own if k not in loaded and not k.endswith("num_batches_tracked")))
    unexpected = tuple(sorted(k for k in state if k not in own))
    return LoadReport(tuple(sorted(loaded)), missing, unexpected, mismatched)
