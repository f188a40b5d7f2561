"""Semantic occlusion segmentation on the shared res4 features: its own dilated res5, then visible
scores over background + classes (softmax) and occluded scores per class (sigmoid, since occluded
regions of different classes overlap), upsampled to the input."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from perception.model.backbone import init_weights, make_stage, stage_channels
from perception.model.config import ModelConfig
from perception.data import semantic_targets
from perception.model.transform import IGNORE, sample_labels


class SemanticHead(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        c5 = stage_channels(config, 5)
        self.res5 = make_stage(config, 5, stride=1, dilation=2)  # keeps stride 16
        init_weights(self.res5)
        self.conv = nn.Conv2d(c5, config.sem_hidden, 1)
        self.visible = nn.Conv2d(config.sem_hidden, config.n_fg_class + 1, 1)
        self.occluded = nn.Conv2d(config.sem_hidden, config.n_fg_class, 1)
        for m in (self.visible, self.occluded):
            nn.init.normal_(m.weight, std=0.01)
            nn.init.zeros_(m.bias)

    def forward(self, features: torch.Tensor, size: tuple[int, int]):
        """Visible logits N x (n_fg + 1) x H x W and occluded logits N x n_fg x H x W, upsampled
        bilinearly from the stride-16 features to `size`."""
        x = F.relu(self.conv(self.res5(features)))
        vis = F.interpolate(self.visible(x), size=size, mode="bilinear", align_corners=False)
        occ = F.interpolate(self.occluded(x), size=size, mode="bilinear", align_corners=False)
        return vis, occ


def semantic_losses(vis_logits: torch.Tensor, occ_logits: torch.Tensor, targets: list[dict],
                    stride: int, n_fg: int) -> dict[str, torch.Tensor]:
    """Softmax cross-entropy on the visible label map and sigmoid cross-entropy on the occluded
    channels, both ignoring padding. The logits lie on a grid of `stride` px of the resized image;
    the targets are built from the instance masks sampled at the centres of that grid."""
    vis_t, occ_t = [], []
    for t in targets:
        grid = (tuple(vis_logits.shape[-2:]), stride, t["size"])
        masks = sample_labels(t["masks"], t["scale"], *grid)
        pad = sample_labels(torch.zeros((1, *t["masks"].shape[-2:])), t["scale"], *grid)[0] < 0
        vis, occ = semantic_targets(t["labels"], masks.clamp(min=0), n_fg)
        vis, occ = vis.long(), occ.long()
        vis[pad] = IGNORE
        occ[:, pad] = IGNORE
        vis_t.append(vis)
        occ_t.append(occ)
    vis_t, occ_t = torch.stack(vis_t), torch.stack(occ_t)
    loss_vis = F.cross_entropy(vis_logits, vis_t, ignore_index=IGNORE)
    return {"loss_sem_vis": loss_vis, "loss_sem_occ": occluded_loss(occ_logits, occ_t)}


def occluded_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sigmoid cross-entropy on the occluded channels (N x C x H x W; target 0, 1 or IGNORE),
    balanced: in each channel of an image that has occluded pixels, their mean and that of the
    others weigh half each; the channels without any (most of the classes, in any image) add
    the mean over their pixels. Averaged over every pixel and channel, as first written, the
    rare occluded pixels weigh nothing, and the head learned to predict no occlusion at all."""
    valid = target != IGNORE
    pos, neg = (target == 1) & valid, (target == 0) & valid
    bce = F.binary_cross_entropy_with_logits(logits, target.clamp(min=0).float(),
                                             reduction="none")
    n_pos, n_neg = pos.sum((2, 3)), neg.sum((2, 3))
    pos_mean = (bce * pos).sum((2, 3)) / n_pos.clamp(min=1)
    neg_mean = (bce * neg).sum((2, 3)) / n_neg.clamp(min=1)
    present = n_pos > 0
    loss = logits.new_zeros(())
    if present.any():
        loss = loss + (0.5 * (pos_mean + neg_mean))[present].mean()
    absent = ~present & (n_neg > 0)
    if absent.any():
        loss = loss + neg_mean[absent].mean()
    return loss
