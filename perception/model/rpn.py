"""Region proposal network: anchors, objectness and box deltas on the stride-16 features,
proposals by NMS, and the anchor-target losses."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from perception import ops

RPN_POS_IOU, RPN_NEG_IOU = 0.7, 0.3  # anchor labelling thresholds (Faster R-CNN)
RPN_POS_FRACTION = 0.5
RPN_SMOOTH_L1_BETA = 1.0 / 9  # sigma = 3


def anchor_base(base: int, scales, ratios) -> torch.Tensor:
    """A x 4 anchors (y1, x1, y2, x2) centred on the first stride cell's centre (base/2, base/2):
    height base * scale * sqrt(ratio), width base * scale / sqrt(ratio), ratio = height / width;
    ordered ratio-major."""
    c = base / 2.0
    out = []
    for r in ratios:
        for s in scales:
            h, w = base * s * r ** 0.5, base * s / r ** 0.5
            out.append([c - h / 2, c - w / 2, c + h / 2, c + w / 2])
    return torch.tensor(out, dtype=torch.float32)


def grid_anchors(base_anchors: torch.Tensor, feat_size: tuple[int, int],
                 stride: int) -> torch.Tensor:
    """(H * W * A) x 4 anchors of a feature map, ordered (row, column, anchor)."""
    fh, fw = feat_size
    sy = torch.arange(fh, dtype=torch.float32) * stride
    sx = torch.arange(fw, dtype=torch.float32) * stride
    yy, xx = torch.meshgrid(sy, sx, indexing="ij")
    shifts = torch.stack([yy, xx, yy, xx], dim=2).reshape(-1, 1, 4)
    return (shifts + base_anchors[None]).reshape(-1, 4)


def sample_labels(labels: torch.Tensor, batch: int, pos_fraction: float) -> torch.Tensor:
    """Keep at most batch * pos_fraction positives (1) and fill the batch with negatives (0); the
    rest become ignored (-1). Random choice from torch's generator."""
    labels = labels.clone()
    pos = torch.nonzero(labels == 1).flatten()
    n_pos = min(int(batch * pos_fraction), pos.numel())
    if pos.numel() > n_pos:
        labels[pos[torch.randperm(pos.numel())[n_pos:]]] = -1
    neg = torch.nonzero(labels == 0).flatten()
    n_neg = batch - n_pos
    if neg.numel() > n_neg:
        labels[neg[torch.randperm(neg.numel())[n_neg:]]] = -1
    return labels


def anchor_targets(anchors: torch.Tensor, gt_boxes: torch.Tensor, image_size: tuple[int, int],
                   batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels (1 object, 0 background, -1 ignored) and matched gt boxes of each anchor. Anchors
    crossing the image border are ignored; every gt's best anchors are positive."""
    h, w = image_size
    labels = torch.full((len(anchors),), -1, dtype=torch.long)
    matched = torch.zeros_like(anchors)
    inside = torch.nonzero((anchors[:, 0] >= 0) & (anchors[:, 1] >= 0) &
                           (anchors[:, 2] <= h) & (anchors[:, 3] <= w)).flatten()
    if inside.numel() == 0:
        return labels, matched
    if gt_boxes.numel() == 0:
        labels[inside] = 0
        return sample_labels(labels, batch, RPN_POS_FRACTION), matched
    iou = ops.box_iou(anchors[inside], gt_boxes)  # n_inside x G
    best_iou, best_gt = iou.max(dim=1)
    lab = torch.full((len(inside),), -1, dtype=torch.long)
    lab[best_iou < RPN_NEG_IOU] = 0
    gt_best = iou.max(dim=0).values
    is_best = ((iou == gt_best[None]) & (gt_best[None] > 0)).any(dim=1)
    lab[is_best] = 1
    lab[best_iou >= RPN_POS_IOU] = 1
    labels[inside] = lab
    matched[inside] = gt_boxes[best_gt]
    return sample_labels(labels, batch, RPN_POS_FRACTION), matched


class RPNHead(nn.Module):
    def __init__(self, in_channels: int, hidden: int, n_anchors: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.cls_logits = nn.Conv2d(hidden, n_anchors, 1)
        self.bbox_pred = nn.Conv2d(hidden, 4 * n_anchors, 1)
        for layer in (self.conv, self.cls_logits, self.bbox_pred):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Objectness N x (H*W*A) and deltas N x (H*W*A) x 4, in grid_anchors' order."""
        t = F.relu(self.conv(x))
        n = x.shape[0]
        logits = self.cls_logits(t).permute(0, 2, 3, 1).reshape(n, -1)
        deltas = self.bbox_pred(t).permute(0, 2, 3, 1).reshape(n, -1, 4)
        return logits, deltas


class RegionProposalNetwork(nn.Module):
    def __init__(self, config, in_channels: int, stride: int):
        super().__init__()
        self.config = config
        self.stride = stride
        self.register_buffer("base_anchors", anchor_base(
            config.anchor_base, config.anchor_scales, config.anchor_ratios), persistent=False)
        self.head = RPNHead(in_channels, config.rpn_hidden, len(self.base_anchors))
        self.post_nms_test = config.rpn_post_nms_test  # may be changed for inference

    def proposals(self, anchors, logits, deltas, image_size) -> torch.Tensor:
        c = self.config
        pre, post = ((c.rpn_pre_nms_train, c.rpn_post_nms_train) if self.training
                     else (max(c.rpn_pre_nms_test, self.post_nms_test), self.post_nms_test))
        boxes = ops.clip_boxes(ops.decode_boxes(anchors, deltas), image_size)
        hs, ws = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
        keep = torch.nonzero((hs >= c.rpn_min_size) & (ws >= c.rpn_min_size)).flatten()
        boxes, logits = boxes[keep], logits[keep]
        top = torch.topk(logits, min(pre, len(logits))).indices
        boxes, logits = boxes[top], logits[top]
        keep = ops.nms(boxes, logits, c.rpn_nms_thresh, max_keep=post)
        return boxes[keep]

    def forward(self, features: torch.Tensor, image_sizes: list[tuple[int, int]],
                targets: list[dict] | None = None):
        logits, deltas = self.head(features)
        anchors = grid_anchors(self.base_anchors, tuple(features.shape[-2:]), self.stride)
        with torch.no_grad():
            proposals = [self.proposals(anchors, logits[i].detach(), deltas[i].detach(), size)
                         for i, size in enumerate(image_sizes)]
        losses = {}
        if self.training:
            cls_losses, box_losses = [], []
            for i, size in enumerate(image_sizes):
                labels, matched = anchor_targets(anchors, targets[i]["boxes"], size,
                                                 self.config.rpn_batch)
                sampled = labels >= 0
                n = max(int(sampled.sum()), 1)
                cls_losses.append(F.binary_cross_entropy_with_logits(
                    logits[i][sampled], labels[sampled].float(), reduction="sum") / n)
                pos = labels == 1
                reg = ops.encode_boxes(anchors[pos], matched[pos])
                box_losses.append(ops.smooth_l1(deltas[i][pos] - reg, RPN_SMOOTH_L1_BETA).sum() / n)
            losses = {"loss_rpn_cls": torch.stack(cls_losses).mean(),
                      "loss_rpn_box": torch.stack(box_losses).mean()}
        return proposals, losses
