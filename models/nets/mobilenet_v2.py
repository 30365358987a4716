"""MobileNetV2 (Sandler et al., 2018) in plain torch, laid out like torchvision's ``mobilenet_v2``.

torchvision cannot be used in this project, but the ImageNet weights people have are torchvision
``state_dict`` files. Every module here therefore sits at the same attribute path as in
``torchvision.models.mobilenet_v2(width_mult=1.0)``, so such a file loads with ``strict=True``:
``features.0.0.weight`` ... ``features.18.1.num_batches_tracked``, ``classifier.1.weight/bias``
(314 entries). Only width 1.0 is built: it is the one with published ImageNet weights.
"""

from __future__ import annotations

import torch
from torch import nn

# (expansion t, output channels c, repeats n, first stride s): Table 2 of the paper, and
# torchvision's ``inverted_residual_setting``.
INVERTED_RESIDUAL_SETTING: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)
STEM_CHANNELS = 32
LAST_CHANNELS = 1280
"""Width of ``features[18]``: the dimension of the pooled feature vector."""


class ConvBNReLU6(nn.Sequential):
    """Conv (no bias) -> BatchNorm -> ReLU6; torchvision's ``Conv2dNormActivation`` (keys 0, 1)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        groups: int = 1,
    ) -> None:
        padding = (kernel_size - 1) // 2
        super().__init__(
            nn.Conv2d(
                in_channels, out_channels, kernel_size, stride, padding, groups=groups, bias=False
            ),
            nn.BatchNorm2d(out_channels),  # eps 1e-5, torchvision's default
            nn.ReLU6(inplace=True),
        )


class InvertedResidual(nn.Module):
    """Expand 1x1 -> depthwise 3x3 -> linear project 1x1, with a skip when shapes allow."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, expand_ratio: int) -> None:
        super().__init__()
        hidden = round(in_channels * expand_ratio)
        self.use_res_connect = stride == 1 and in_channels == out_channels
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers.append(ConvBNReLU6(in_channels, hidden, kernel_size=1))
        layers += [
            ConvBNReLU6(hidden, hidden, stride=stride, groups=hidden),
            nn.Conv2d(hidden, out_channels, 1, 1, 0, bias=False),
            nn.BatchNorm2d(out_channels),
        ]
        self.conv = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block."""
        out: torch.Tensor = self.conv(x)
        return x + out if self.use_res_connect else out


class MobileNetV2(nn.Module):
    """MobileNetV2 width 1.0 with torchvision's module names; ``forward`` gives ImageNet logits.

    Inputs are what torchvision's ImageNet weights expect: RGB in [0, 1] normalised with the
    ImageNet mean and std.
    """

    def __init__(
        self, num_classes: int = 1000, dropout: float = 0.2, init_weights: bool = True
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = [ConvBNReLU6(3, STEM_CHANNELS, stride=2)]
        in_channels = STEM_CHANNELS
        for t, c, n, s in INVERTED_RESIDUAL_SETTING:
            for i in range(n):
                layers.append(InvertedResidual(in_channels, c, s if i == 0 else 1, t))
                in_channels = c
        layers.append(ConvBNReLU6(in_channels, LAST_CHANNELS, kernel_size=1))
        self.features = nn.Sequential(*layers)
        self.classifier = nn.Sequential(
            nn.Dropout(p=dropout), nn.Linear(LAST_CHANNELS, num_classes)
        )
        if init_weights:  # False when the weights will be loaded (e.g. built on meta)
            _init_like_torchvision(self)

    def feature_extractor(self) -> nn.Module:
        """The convolutional part plus global average pooling: input -> (B, 1280).

        It shares this model's modules but not the classifier, so a caller that keeps only the
        extractor lets the classifier be freed.
        """
        return nn.Sequential(self.features, nn.AdaptiveAvgPool2d(1), nn.Flatten(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet logits (B, num_classes)."""
        x = torch.flatten(nn.functional.adaptive_avg_pool2d(self.features(x), 1), 1)
        out: torch.Tensor = self.classifier(x)
        return out


def _init_like_torchvision(model: nn.Module) -> None:
    # The same initialisation as torchvision, so a randomly initialised model (tests, training a
    # custom backbone from scratch) behaves like theirs.
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0, 0.01)
            nn.init.zeros_(m.bias)
