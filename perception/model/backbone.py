"""ResNet-C4: conv1 .. res4 (stride 16) as the shared backbone, and a builder of res5 for the heads.

Modules are named as in torchvision's ResNets (conv1, bn1, layer1.0.conv1, ..., layer4), so a
torchvision ResNet state_dict loads into the backbone and both res5s (`load_torchvision_resnet`).
"""
from __future__ import annotations

import torch
from torch import nn

from perception.model.config import ModelConfig

BLOCKS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3)}  # per stage, res2 .. res5


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm with fixed statistics and affine parameters (buffers, not parameters): with batches
    of one image, batch statistics are too noisy to update pretrained ones."""

    def __init__(self, n: int):
        super().__init__()
        for name, value in (("weight", 1.0), ("bias", 0.0), ("running_mean", 0.0),
                            ("running_var", 1.0)):
            self.register_buffer(name, torch.full((n,), value))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * torch.rsqrt(self.running_var + 1e-5)
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


def norm_layer(kind: str, n: int) -> nn.Module:
    if kind == "gn":
        return nn.GroupNorm(max(1, min(32, n // 8)), n)
    if kind == "bn":
        return nn.BatchNorm2d(n)
    return FrozenBatchNorm2d(n)


def _shortcut(c_in: int, c_out: int, stride: int, norm: str) -> nn.Module | None:
    """The projection of a residual block's input, where its shape changes (None: identity)."""
    if stride == 1 and c_in == c_out:
        return None
    return nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), norm_layer(norm, c_out))


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, c_in: int, planes: int, stride: int, dilation: int, norm: str):
        super().__init__()
        c_out = planes * self.expansion
        self.conv1 = nn.Conv2d(c_in, planes, 3, stride, dilation, dilation, bias=False)
        self.bn1 = norm_layer(norm, planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, dilation, dilation, bias=False)
        self.bn2 = norm_layer(norm, planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(c_in, c_out, stride, norm)

    def last_norm(self) -> nn.Module:
        return self.bn2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, c_in: int, planes: int, stride: int, dilation: int, norm: str):
        super().__init__()
        c_out = planes * self.expansion
        self.conv1 = nn.Conv2d(c_in, planes, 1, bias=False)
        self.bn1 = norm_layer(norm, planes)
        # the stride sits on the 3x3 convolution, as in torchvision ("ResNet v1.5")
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, dilation, dilation, bias=False)
        self.bn2 = norm_layer(norm, planes)
        self.conv3 = nn.Conv2d(planes, c_out, 1, bias=False)
        self.bn3 = norm_layer(norm, c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(c_in, c_out, stride, norm)

    def last_norm(self) -> nn.Module:
        return self.bn3

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + identity)


def _block_type(depth: int) -> type[nn.Module]:
    return Bottleneck if depth >= 50 else BasicBlock


def stage_channels(config: ModelConfig, stage: int) -> int:
    """Output channels of res{stage} (2..5)."""
    return config.width * 2 ** (stage - 2) * _block_type(config.depth).expansion


def make_stage(config: ModelConfig, stage: int, stride: int, dilation: int = 1) -> nn.Sequential:
    """res{stage} (2..5) with the block count of the configured depth."""
    block = _block_type(config.depth)
    planes = config.width * 2 ** (stage - 2)
    c_in = config.width if stage == 2 else stage_channels(config, stage - 1)
    layers = []
    for i in range(BLOCKS[config.depth][stage - 2]):
        layers.append(block(c_in, planes, stride if i == 0 else 1, dilation, config.norm))
        c_in = planes * block.expansion
    return nn.Sequential(*layers)


def init_weights(module: nn.Module) -> None:
    """He initialisation; the last norm of each residual block starts at zero so that every block
    starts as the identity, which lets a normalised ResNet train from scratch stably."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.GroupNorm, nn.BatchNorm2d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    for m in module.modules():
        if isinstance(m, (BasicBlock, Bottleneck)):
            norm = m.last_norm()
            if isinstance(norm, (nn.GroupNorm, nn.BatchNorm2d)):
                nn.init.zeros_(norm.weight)


LEVEL_STAGE = {4: 2, 8: 3, 16: 4}  # stride of a backbone level -> its res stage


class ResNetC4(nn.Module):
    """conv1, res2, res3, res4 of a ResNet: normalised images (RGB, or RGB and depth) ->
    stride-16 features."""

    stride = 16

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.conv1 = nn.Conv2d(config.in_channels, config.width, 7, 2, 3, bias=False)
        self.bn1 = norm_layer(config.norm, config.width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = make_stage(config, 2, 1)
        self.layer2 = make_stage(config, 3, 2)
        self.layer3 = make_stage(config, 4, 2)
        self.out_channels = stage_channels(config, 4)
        init_weights(self)

    def freeze_stem(self) -> None:
        """Freeze conv1 and res2, as when starting from ImageNet weights."""
        for m in (self.conv1, self.bn1, self.layer1):
            for p in m.parameters():
                p.requires_grad_(False)

    def levels(self, x: torch.Tensor) -> dict[int, torch.Tensor]:
        """Each stage's output by its stride: {4: res2, 8: res3, 16: res4}."""
        if not self.training:
            # At inference the CPU's convolutions run faster on channels-last tensors (the
            # backbone some 40%, res5 on the ROIs some 10 to 25%); the levels keep that layout,
            # and the heads' RoIAlign returns it. Training measured the same either way, and
            # keeps the default layout.
            x = x.contiguous(memory_format=torch.channels_last)
        c2 = self.layer1(self.maxpool(self.relu(self.bn1(self.conv1(x)))))
        c3 = self.layer2(c2)
        return {4: c2, 8: c3, 16: self.layer3(c3)}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.levels(x)[self.stride]
