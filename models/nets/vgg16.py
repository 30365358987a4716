"""VGG16 (Simonyan & Zisserman, 2015, configuration D) in plain torch, laid out like torchvision.

Module paths match ``torchvision.models.vgg16()`` (no batch norm), so a torchvision ``state_dict``
file loads with ``strict=True``: ``features.{0,2,5,7,10,12,14,17,19,21,24,26,28}.weight/bias`` and
``classifier.{0,3,6}.weight/bias`` (32 entries).
"""

from __future__ import annotations

import torch
from torch import nn

# Output channels of each 3x3 conv, stage by stage; every stage ends with a 2x2 max-pool.
VGG16_STAGES: tuple[tuple[int, ...], ...] = (
    (64, 64),
    (128, 128),
    (256, 256, 256),
    (512, 512, 512),
    (512, 512, 512),
)
FEATURE_CHANNELS = 512
DOWNSAMPLING = 32
"""Five 2x2 max-pools: the conv feature map is (S / 32) x (S / 32)."""


def feature_dim(image_size: int) -> int:
    """Length of the flattened ``features`` output for a square input of side ``image_size``."""
    return FEATURE_CHANNELS * (image_size // DOWNSAMPLING) ** 2


class VGG16(nn.Module):
    """VGG16 with torchvision's module names; ``forward`` gives ImageNet logits.

    Inputs are what torchvision's ImageNet weights expect: RGB in [0, 1] normalised with the
    ImageNet mean and std.
    """

    def __init__(
        self, num_classes: int = 1000, dropout: float = 0.5, init_weights: bool = True
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_channels = 3
        for stage in VGG16_STAGES:
            for channels in stage:
                layers += [
                    nn.Conv2d(in_channels, channels, kernel_size=3, padding=1),
                    nn.ReLU(inplace=True),
                ]
                in_channels = channels
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        self.features = nn.Sequential(*layers)
        self.avgpool = nn.AdaptiveAvgPool2d((7, 7))
        self.classifier = nn.Sequential(
            nn.Linear(FEATURE_CHANNELS * 7 * 7, 4096),
            nn.ReLU(True),
            nn.Dropout(p=dropout),
            nn.Linear(4096, 4096),
            nn.ReLU(True),
            nn.Dropout(p=dropout),
            nn.Linear(4096, num_classes),
        )
        if init_weights:  # False when the weights will be loaded (e.g. built on meta)
            _init_like_torchvision(self)

    def feature_extractor(self) -> nn.Module:
        """``features`` (through the last max-pool), flattened: input -> (B, 512 * (S/32)^2).

        It shares this model's modules but not the 120M-parameter classifier, so a caller that
        keeps only the extractor lets the classifier be freed.
        """
        return nn.Sequential(self.features, nn.Flatten(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """ImageNet logits (B, num_classes)."""
        x = torch.flatten(self.avgpool(self.features(x)), 1)
        out: torch.Tensor = self.classifier(x)
        return out


def _init_like_torchvision(model: nn.Module) -> None:
    # torchvision's initialisation, so a randomly initialised model behaves like theirs.
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0, 0.01)
            nn.init.zeros_(m.bias)
