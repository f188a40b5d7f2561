"""The instance + semantic occlusion segmentation model, in the shape of torchvision's detection
code: a transform, a ResNet-C4 backbone, an RPN and ROI heads, and a semantic head."""
from perception.model.config import ModelConfig
from perception.model.occlsegm import OcclusionSegmentationModel

__all__ = ["ModelConfig", "OcclusionSegmentationModel"]
