"""ROI heads of the C4 Mask R-CNN: RoIAlign on res4, the head's own res5, class scores and
per-class boxes, and the occlusion mask branch (per class, 3-way softmax: background / visible /
occluded)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from perception import ops
from perception.model.backbone import LEVEL_STAGE, init_weights, make_stage, stage_channels
from perception.model.config import ModelConfig

N_MASK_CLASSES = 3  # 0 background, 1 visible, 2 occluded
MIN_BOX_SIZE = 1e-2  # px; degenerate detections are dropped


def mask_targets(gt_masks: torch.Tensor, gt_index: torch.Tensor, rois: torch.Tensor,
                 size: int) -> torch.Tensor:
    """The label map (0/1/2) of each ROI's matched instance cropped to the ROI and resized to
    size x size by nearest sampling at the centres of the bins. gt_masks: G x H x W; rois in the
    masks' pixel coordinates."""
    H, W = gt_masks.shape[-2:]
    t = (torch.arange(size, dtype=torch.float32) + 0.5) / size
    ys = rois[:, 0:1] + t[None] * (rois[:, 2:3] - rois[:, 0:1])  # R x size
    xs = rois[:, 1:2] + t[None] * (rois[:, 3:4] - rois[:, 1:2])
    yi = ys.floor().long().clamp(0, H - 1)
    xi = xs.floor().long().clamp(0, W - 1)
    return gt_masks[gt_index[:, None, None], yi[:, :, None], xi[:, None, :]].long()


def init_nearest_upsampling(deconv: nn.ConvTranspose2d) -> None:
    """A 2 x 2 stride-2 deconvolution that copies each input channel to the 2 x 2 output pixels
    it covers (nearest upsampling): a head grown from 14 x 14 to 28 x 28 starts out computing
    what the 14 x 14 head computed, and training refines it from there."""
    with torch.no_grad():
        deconv.weight.zero_()
        n = min(deconv.in_channels, deconv.out_channels)
        deconv.weight[torch.arange(n), torch.arange(n)] = 1.0
        deconv.bias.zero_()


def sample_rois(proposals: torch.Tensor, gt_boxes: torch.Tensor, gt_labels: torch.Tensor,
                config: ModelConfig):
    """Proposals plus the gt boxes, sampled to `roi_batch` with at most `roi_pos_fraction`
    foreground (IoU >= roi_fg_iou). Returns rois, class labels (0 background), matched gt index."""
    rois = torch.cat([proposals, gt_boxes], dim=0)
    if gt_boxes.numel() == 0:
        perm = torch.randperm(len(rois))[:config.roi_batch]
        return rois[perm], torch.zeros(len(perm), dtype=torch.long), torch.zeros(len(perm),
                                                                                  dtype=torch.long)
    iou = ops.box_iou(rois, gt_boxes)
    best_iou, best_gt = iou.max(dim=1)
    fg = torch.nonzero(best_iou >= config.roi_fg_iou).flatten()
    bg = torch.nonzero(best_iou < config.roi_fg_iou).flatten()
    n_fg = min(int(round(config.roi_batch * config.roi_pos_fraction)), fg.numel())
    fg = fg[torch.randperm(fg.numel())[:n_fg]]
    bg = bg[torch.randperm(bg.numel())[:config.roi_batch - n_fg]]
    keep = torch.cat([fg, bg])
    labels = gt_labels[best_gt[keep]].long().clone()
    labels[n_fg:] = 0
    return rois[keep], labels, best_gt[keep]


class FineMaskFeatures(nn.Module):
    """Adds a fine backbone level (res2 or res3, RoIAligned at the mask's size) to the mask head's
    features: m + conv1x1(relu(conv3x3([m, fine]))). The last convolution starts at zero, so a
    head grown from a checkpoint without it starts out computing what it computed."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        c_fine = stage_channels(config, LEVEL_STAGE[config.mask_fine_stride])
        self.fuse = nn.Conv2d(config.mask_hidden + c_fine, config.mask_fine_hidden, 3, padding=1)
        self.out = nn.Conv2d(config.mask_fine_hidden, config.mask_hidden, 1)
        nn.init.kaiming_normal_(self.fuse.weight, mode="fan_out", nonlinearity="relu")
        nn.init.zeros_(self.fuse.bias)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, m: torch.Tensor, fine: torch.Tensor) -> torch.Tensor:
        return F.relu(m + self.out(F.relu(self.fuse(torch.cat([m, fine], dim=1)))))


class RoIHeads(nn.Module):
    def __init__(self, config: ModelConfig, in_channels: int, stride: int):
        super().__init__()
        self.config = config
        self.stride = stride  # of the level the box head pools (res4)
        self.spatial_scale = 1.0 / stride
        self.score_thresh = config.score_thresh
        self.nms_thresh = config.nms_thresh
        self.max_detections = config.max_detections
        n_fg = config.n_fg_class
        c5 = stage_channels(config, 5)
        self.res5 = make_stage(config, 5, stride=2)
        init_weights(self.res5)
        self.cls_score = nn.Linear(c5, n_fg + 1)
        self.bbox_pred = nn.Linear(c5, 4 * (n_fg + 1))
        self.mask_deconv = nn.ConvTranspose2d(c5, config.mask_hidden, 2, 2)
        self.mask_deconv2 = (nn.ConvTranspose2d(config.mask_hidden, config.mask_hidden, 2, 2)
                             if config.mask_size == 28 else None)
        self.mask_fine = FineMaskFeatures(config) if config.mask_fine_stride else None
        self.mask_logits = nn.Conv2d(config.mask_hidden, N_MASK_CLASSES * n_fg, 1)
        nn.init.normal_(self.cls_score.weight, std=0.01)
        nn.init.normal_(self.bbox_pred.weight, std=0.001)
        for m in (self.cls_score, self.bbox_pred, self.mask_deconv, self.mask_logits):
            nn.init.zeros_(m.bias)
        nn.init.kaiming_normal_(self.mask_deconv.weight, mode="fan_out", nonlinearity="relu")
        nn.init.kaiming_normal_(self.mask_logits.weight, mode="fan_out", nonlinearity="relu")
        if self.mask_deconv2 is not None:
            init_nearest_upsampling(self.mask_deconv2)

    def _res5(self, features, boxes, batch_index):
        x = ops.roi_align(features, boxes, batch_index, (self.config.roi_size,) * 2,
                          self.spatial_scale, self.config.sampling_ratio)
        return self.res5(x)

    def _masks(self, x5: torch.Tensor, labels: torch.Tensor, fine: torch.Tensor | None = None
               ) -> torch.Tensor:
        """Mask logits (R x 3 x M x M) of each ROI's class; `fine`: the ROIs' fine backbone
        features at M x M (with mask_fine_stride)."""
        m = F.relu(self.mask_deconv(x5))
        if self.mask_deconv2 is not None:
            m = F.relu(self.mask_deconv2(m))
        if self.mask_fine is not None:
            m = self.mask_fine(m, fine)
        m = self.mask_logits(m)
        m = m.reshape(len(m), self.config.n_fg_class, N_MASK_CLASSES, *m.shape[-2:])
        return m[torch.arange(len(m)), labels - 1]

    def _fine(self, levels, boxes, batch_index):
        """The fine level RoIAligned at the mask's size (None without mask_fine_stride)."""
        if self.mask_fine is None:
            return None
        stride = self.config.mask_fine_stride
        return ops.roi_align(levels[stride], boxes, batch_index, (self.config.mask_size,) * 2,
                             1.0 / stride, self.config.sampling_ratio)

    def forward(self, levels, proposals, image_sizes, targets=None):
        """levels: the backbone's outputs by stride; the box head pools res4, the mask head's
        fine level (with mask_fine_stride) is another of them."""
        features = levels[self.stride]
        if self.training:
            return [], self._losses(features, proposals, targets, levels)
        return self._detect(features, proposals, image_sizes, levels), {}

    def _losses(self, features, proposals, targets, levels):
        c = self.config
        rois, labels, batch_index, reg_targets, m_targets = [], [], [], [], []
        for i, (props, t) in enumerate(zip(proposals, targets)):
            r, lab, g = sample_rois(props, t["boxes"], t["labels"], c)
            rois.append(r)
            labels.append(lab)
            batch_index.append(torch.full((len(r),), i, dtype=torch.long))
            gt_boxes = t["boxes"][g] if len(t["boxes"]) else torch.zeros_like(r)
            reg_targets.append(ops.encode_boxes(r, gt_boxes, c.box_std))
            pos = lab > 0
            if pos.any():
                sy, sx = t["scale"]
                r_orig = r[pos] / torch.tensor([sy, sx, sy, sx])
                m_targets.append(mask_targets(t["masks"], g[pos], r_orig, c.mask_size))
        rois, labels = torch.cat(rois), torch.cat(labels)
        batch_index, reg_targets = torch.cat(batch_index), torch.cat(reg_targets)
        x5 = self._res5(features, rois, batch_index)
        pooled = x5.mean(dim=(2, 3))
        cls_logits = self.cls_score(pooled)
        box_deltas = self.bbox_pred(pooled).reshape(len(rois), -1, 4)
        loss_cls = F.cross_entropy(cls_logits, labels)
        pos = torch.nonzero(labels > 0).flatten()
        d = box_deltas[pos, labels[pos]] - reg_targets[pos]
        loss_box = ops.smooth_l1(d, 1.0).sum() / max(len(rois), 1)
        if len(pos):
            fine = self._fine(levels, rois[pos], batch_index[pos])
            mask_logits = self._masks(x5[pos], labels[pos], fine)
            loss_mask = F.cross_entropy(mask_logits, torch.cat(m_targets))
        else:
            loss_mask = x5.sum() * 0.0
        return {"loss_cls": loss_cls, "loss_box": loss_box, "loss_mask": loss_mask}

    @torch.no_grad()
    def _detect(self, features, proposals, image_sizes, levels):
        c = self.config
        n_fg = c.n_fg_class
        out = []
        for i, (props, size) in enumerate(zip(proposals, image_sizes)):
            bi = torch.full((len(props),), i, dtype=torch.long)
            pooled = self._res5(features, props, bi).mean(dim=(2, 3))
            scores = F.softmax(self.cls_score(pooled), dim=1)[:, 1:]  # R x n_fg
            boxes = ops.decode_boxes(props, self.bbox_pred(pooled), c.box_std)
            boxes = boxes.reshape(len(props), n_fg + 1, 4)[:, 1:]
            boxes = ops.clip_boxes(boxes.reshape(-1, 4), size).reshape(len(props), n_fg, 4)
            labels = torch.arange(1, n_fg + 1)[None].expand(len(props), -1)
            boxes, scores, labels = boxes.reshape(-1, 4), scores.reshape(-1), labels.reshape(-1)
            keep = torch.nonzero(scores > self.score_thresh).flatten()
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
            hs, ws = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
            keep = torch.nonzero((hs > MIN_BOX_SIZE) & (ws > MIN_BOX_SIZE)).flatten()
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
            keep = ops.batched_nms(boxes, scores, labels, self.nms_thresh, self.max_detections)
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
            out.append({"boxes": boxes, "scores": scores, "labels": labels,
                        "mask_probs": self.mask_probs(levels, boxes, labels, i)})
        return out

    @torch.no_grad()
    def class_probs(self, levels, boxes: torch.Tensor, image: int = 0) -> torch.Tensor:
        """Softmax class probabilities (R x (1 + n_fg), column 0 background) of boxes in image
        `image` of the levels' batch, as the box head scores a proposal."""
        bi = torch.full((len(boxes),), image, dtype=torch.long)
        return F.softmax(self.cls_score(self._res5(levels[self.stride], boxes, bi)
                                        .mean(dim=(2, 3))), dim=1)

    @torch.no_grad()
    def mask_probs(self, levels, boxes: torch.Tensor, labels: torch.Tensor, image: int = 0
                   ) -> torch.Tensor:
        """Softmax mask probabilities (R x 3 x M x M) of boxes of the given classes in image
        `image` of the levels' batch."""
        c = self.config
        if len(boxes) == 0:
            return torch.zeros((0, N_MASK_CLASSES, c.mask_size, c.mask_size))
        bi = torch.full((len(boxes),), image, dtype=torch.long)
        x5 = self._res5(levels[self.stride], boxes, bi)
        return F.softmax(self._masks(x5, labels, self._fine(levels, boxes, bi)), dim=1)

