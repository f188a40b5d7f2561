"""The joint model: instance occlusion segmentation (Mask R-CNN C4 with 3-way masks) and, unless
instance-only, semantic occlusion segmentation on the same res4 features."""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from perception.model.backbone import ResNetC4
from perception.model.config import ModelConfig
from perception.model.roi_heads import RoIHeads
from perception.model.rpn import RegionProposalNetwork
from perception.model.semantic_head import SemanticHead, semantic_losses
from perception.model.transform import Transform, paste_masks

INSTANCE_LOSSES = ("loss_rpn_cls", "loss_rpn_box", "loss_cls", "loss_box", "loss_mask")
SEMANTIC_LOSSES = ("loss_sem_vis", "loss_sem_occ")


def as_image_tensor(img, channels: int = 3) -> torch.Tensor:
    """H x W x C numpy (the dataset's layout: RGB uint8, or the RGB-D float32 of
    `perception.data.model_image`) or a C x H x W tensor -> C x H x W tensor; C must be
    `channels`."""
    if isinstance(img, np.ndarray):
        if img.ndim != 3 or img.shape[2] != channels:
            raise ValueError(f"expected an H x W x {channels} image "
                             f"({'RGB-D' if channels == 4 else 'RGB'}), got shape {img.shape}")
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)
    if img.ndim != 3 or img.shape[0] != channels:
        raise ValueError(f"expected a {channels} x H x W image tensor, got shape "
                         f"{tuple(img.shape)}")
    return img


# Mirrors of the image for test-time augmentation, by the tensor dimensions they reverse.
MIRRORS = {"h": (-1,), "v": (-2,), "hv": (-2, -1)}


class OcclusionSegmentationModel(nn.Module):
    """Training mode: `model(images, targets)` -> dict of named losses. Eval mode: `model(images)`
    -> one dict per image: boxes (N x 4, y1 x1 y2 x2 px), labels (N, 1..n_fg), scores (N), masks
    (N x H x W uint8, 0 background / 1 visible / 2 occluded) and, with the semantic branch,
    sem_visible (H x W long, 0 background) and sem_occluded (n_fg x H x W bool).

    Images are H x W x 3 uint8 arrays or 3 x H x W tensors; an RGB-D model (`config.rgbd`) reads
    H x W x 4 float32 arrays with the depth (m) as the fourth channel
    (`perception.data.model_image`). A target holds boxes (N x 4), labels (N), masks (N x H x W,
    0/1/2) and, for the semantic branch, sem_visible (H x W) and sem_occluded (n_fg x H x W), as
    `perception.data` builds them."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.transform = Transform(config.min_size, config.max_size)
        self.backbone = ResNetC4(config)
        c4 = self.backbone.out_channels
        self.rpn = RegionProposalNetwork(config, c4, self.backbone.stride)
        self.roi_heads = RoIHeads(config, c4, self.backbone.stride)
        self.semantic_head = SemanticHead(config) if config.semantic else None
        self.predict_semantic = True  # eval: also return the semantic maps (costs time)
        # eval: average each detection's mask with those predicted on mirrored copies of the
        # image (test-time augmentation: one more pass of the backbone and the mask head each)
        self.mask_mirrors: tuple[str, ...] = ()

    def total_loss(self, losses: dict[str, torch.Tensor]) -> torch.Tensor:
        """l = l_ins + lambda * l_sem."""
        total = sum(losses[k] for k in INSTANCE_LOSSES)
        if self.semantic_head is not None:
            total = total + self.config.sem_lambda * sum(losses[k] for k in SEMANTIC_LOSSES)
        return total

    def set_inference(self, score_thresh: float | None = None, nms_thresh: float | None = None,
                      max_detections: int | None = None, proposals: int | None = None,
                      mask_mirrors: tuple[str, ...] | None = None) -> None:
        """Override the evaluation settings (the robot uses a higher score threshold; a mAP
        evaluation may want more proposals than the fast default). `mask_mirrors` names the
        mirrors of the image (of MIRRORS) whose masks are averaged with the image's own.
        The convolutions' weights are laid out channels-last, as inference runs
        (`ResNetC4.levels`), so that no convolution converts its weights on every call."""
        self.to(memory_format=torch.channels_last)
        if mask_mirrors is not None:
            unknown = set(mask_mirrors) - set(MIRRORS)
            if unknown:
                raise ValueError(f"unknown mirrors {sorted(unknown)}; valid: {sorted(MIRRORS)}")
            self.mask_mirrors = tuple(mask_mirrors)
        if proposals is not None:
            self.rpn.post_nms_test = proposals
        h = self.roi_heads
        h.score_thresh = h.score_thresh if score_thresh is None else score_thresh
        h.nms_thresh = h.nms_thresh if nms_thresh is None else nms_thresh
        h.max_detections = h.max_detections if max_detections is None else max_detections

    def forward(self, images, targets: list[dict] | None = None):
        if self.training and targets is None:
            raise ValueError("training mode needs targets")
        images = [as_image_tensor(im, self.config.in_channels) for im in images]
        original_sizes = [tuple(im.shape[-2:]) for im in images]
        batch, sizes, scales, targets = self.transform(images, targets)
        levels = self.backbone.levels(batch)
        features = levels[self.backbone.stride]
        proposals, losses = self.rpn(features, sizes, targets)
        detections, roi_losses = self.roi_heads(levels, proposals, sizes, targets)
        losses.update(roi_losses)
        if not self.training and self.mask_mirrors:
            self._add_mirrored_masks(batch, detections, self.mask_mirrors)
        sem = None
        if self.semantic_head is not None and (self.training or self.predict_semantic):
            hp, wp = batch.shape[-2:]
            s = self.config.sem_loss_stride if self.training else 1
            sem = self.semantic_head(features, (hp // s, wp // s))
            if self.training:
                losses.update(semantic_losses(*sem, targets, s, self.config.n_fg_class))
        if self.training:
            return losses
        return self._postprocess(detections, sem, sizes, scales, original_sizes)

    @torch.no_grad()
    def _add_mirrored_masks(self, batch: torch.Tensor, detections: list[dict],
                            mirrors: tuple[str, ...]) -> None:
        """Each detection's mask probabilities averaged with those of its box mirrored in each
        mirrored batch, mirrored back. The whole padded image is mirrored: its sides are
        multiples of every level's stride, so that cell j of a level covers the mirror image of
        what cell n − 1 − j covers."""
        hp, wp = batch.shape[-2:]
        sums = [det["mask_probs"].clone() for det in detections]
        for name in mirrors:
            dims = MIRRORS[name]
            levels = self.backbone.levels(batch.flip(dims))
            for i, det in enumerate(detections):
                if len(det["boxes"]) == 0:
                    continue
                y1, x1, y2, x2 = det["boxes"].unbind(1)
                if -1 in dims:
                    x1, x2 = wp - x2, wp - x1
                if -2 in dims:
                    y1, y2 = hp - y2, hp - y1
                mirrored = torch.stack([y1, x1, y2, x2], dim=1)
                probs = self.roi_heads.mask_probs(levels, mirrored, det["labels"], i)
                sums[i] += probs.flip(dims)
        for det, s in zip(detections, sums):
            det["mask_probs"] = s / (1 + len(mirrors))

    @torch.no_grad()
    def _postprocess(self, detections, sem, sizes, scales, original_sizes):
        out = []
        for i, (det, size, (sy, sx), osize) in enumerate(
                zip(detections, sizes, scales, original_sizes)):
            boxes = det["boxes"] / det["boxes"].new_tensor([sy, sx, sy, sx])
            r = {"boxes": boxes, "labels": det["labels"], "scores": det["scores"],
                 "masks": paste_masks(det["mask_probs"], boxes, osize)}
            if sem is not None:
                vis = sem[0][i:i + 1, :, :size[0], :size[1]]
                occ = sem[1][i:i + 1, :, :size[0], :size[1]]
                if tuple(size) != tuple(osize):
                    vis = F.interpolate(vis, size=osize, mode="bilinear", align_corners=False)
                    occ = F.interpolate(occ, size=osize, mode="bilinear", align_corners=False)
                r["sem_visible"] = vis[0].argmax(0)
                r["sem_occluded"] = occ[0] > 0
            out.append(r)
        return out
