"""Plain-torch CNN architectures whose ``state_dict`` keys match torchvision's (no torchvision)."""

from models.nets.mobilenet_v2 import MobileNetV2
from models.nets.vgg16 import VGG16

__all__ = ["VGG16", "MobileNetV2"]
