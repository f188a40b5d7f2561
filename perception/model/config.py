"""Every hyper-parameter of the model, in one record that a checkpoint carries."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass(frozen=True)
class ModelConfig:
    n_fg_class: int = 40  # foreground classes; labels are 1..n_fg_class, 0 is background
    # backbone: ResNet-C4 (conv1 .. res4 shared, stride 16); res5 of each head has this depth
    depth: int = 18  # 18, 34 or 50
    width: int = 24  # channels of conv1 / res2 input; torchvision's ResNets have 64
    norm: str = "gn"  # "gn" (from scratch), "bn" or "frozen_bn" (ImageNet-initialised)
    # the camera's depth image as a fourth input channel beside RGB (the paper: RGB only); the
    # depth step at an edge tells which of two touching objects lies on top
    rgbd: bool = False
    # transform: shorter side resized to min_size, longer side at most max_size (px)
    min_size: int = 360  # the paper: 600 / 1000; the camera's 480 x 640 becomes 360 x 480
    max_size: int = 480
    # RPN
    rpn_hidden: int = 256  # the paper: 512, with a 1024-channel res4
    anchor_base: int = 16  # px
    anchor_scales: tuple[float, ...] = (4.0, 8.0, 16.0, 32.0)
    anchor_ratios: tuple[float, ...] = (0.5, 1.0, 2.0)  # height / width
    rpn_pre_nms_train: int = 1000  # the paper: 12000 (chainercv's default)
    rpn_post_nms_train: int = 300  # the paper: 2000
    rpn_pre_nms_test: int = 600  # the paper: 6000
    rpn_post_nms_test: int = 64  # the paper: 1000; the box head runs on each
    rpn_nms_thresh: float = 0.7
    rpn_min_size: float = 8.0  # px of the resized image; smaller proposals are dropped
    rpn_batch: int = 256  # anchors sampled per image
    # ROI heads
    roi_size: int = 14  # RoIAlign output; res5 halves it to 7
    sampling_ratio: int = 2
    roi_batch: int = 128  # ROIs sampled per image (the paper: 512)
    roi_pos_fraction: float = 0.25
    roi_fg_iou: float = 0.5
    box_std: tuple[float, float, float, float] = (0.1, 0.1, 0.2, 0.2)
    mask_size: int = 14  # 14: one deconvolution doubles res5's 7 x 7 (the paper); 28: a second
    # one doubles that again, for finer boundaries (a thin occluded strip spans few 14 x 14 bins)
    mask_hidden: int = 128  # the paper: 256
    # 0: none; 4 or 8: the backbone's res2 (stride 4) or res3 (stride 8) is RoIAligned at the
    # mask's size and added to the mask head through a residual that starts at zero, so masks
    # can follow boundaries finer than the 16 px cells of res4
    mask_fine_stride: int = 0
    mask_fine_hidden: int = 32
    # inference
    score_thresh: float = 0.05
    nms_thresh: float = 0.3  # per class
    max_detections: int = 100
    # semantic branch: weight of its loss; 0 builds no branch (the instance-only baseline)
    sem_lambda: float = 0.25
    sem_hidden: int = 256  # the paper: 1024
    # the semantic losses are taken on logits upsampled to 1/sem_loss_stride of the input (targets
    # sampled at the same pixels); the paper: 1 (full input size), 16x the cost on a CPU
    sem_loss_stride: int = 4

    def __post_init__(self) -> None:
        if self.depth not in (18, 34, 50):
            raise ValueError(f"depth must be 18, 34 or 50, got {self.depth}")
        if self.norm not in ("gn", "bn", "frozen_bn"):
            raise ValueError(f"norm must be gn, bn or frozen_bn, got {self.norm!r}")
        if self.width < 8 or self.width % 8:
            raise ValueError(f"width must be a multiple of 8 (>= 8), got {self.width}")
        if self.sem_lambda < 0:
            raise ValueError(f"sem_lambda must be >= 0, got {self.sem_lambda}")
        if self.sem_loss_stride not in (1, 2, 4, 8, 16):
            raise ValueError(f"sem_loss_stride must be 1, 2, 4, 8 or 16, "
                             f"got {self.sem_loss_stride}")
        if self.mask_size not in (14, 28):
            raise ValueError(f"mask_size must be 14 or 28, got {self.mask_size}")
        if self.mask_fine_stride not in (0, 4, 8):
            raise ValueError(f"mask_fine_stride must be 0, 4 or 8, got {self.mask_fine_stride}")
        if self.n_fg_class < 1:
            raise ValueError(f"n_fg_class must be >= 1, got {self.n_fg_class}")

    @property
    def in_channels(self) -> int:
        return 4 if self.rgbd else 3

    @property
    def semantic(self) -> bool:
        return self.sem_lambda > 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config keys: {', '.join(unknown)}")
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**d)
