"""Detection primitives in plain torch: box geometry and coding, NMS, RoIAlign.

Boxes are (y1, x1, y2, x2) in continuous pixel coordinates: pixel (r, c) covers [r, r + 1) x
[c, c + 1), so a box's height is y2 - y1 (no +1), as `perception.types.mask_bbox` writes them.
"""
from __future__ import annotations

import math

import numpy as np
import torch

# exp() of a predicted log-scale delta is clamped here, as in Faster R-CNN: log(1000 / 16).
_MAX_LOG_SCALE = math.log(1000.0 / 16)


def smooth_l1(x: torch.Tensor, beta: float) -> torch.Tensor:
    """Huber loss per element: quadratic below `beta`, linear above (Fast R-CNN's sigma is
    1 / sqrt(beta))."""
    ax = x.abs()
    return torch.where(ax < beta, 0.5 * ax ** 2 / beta, ax - 0.5 * beta)


def box_area(boxes: torch.Tensor) -> torch.Tensor:
    return (boxes[:, 2] - boxes[:, 0]).clamp(min=0) * (boxes[:, 3] - boxes[:, 1]).clamp(min=0)


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU matrix (len(a) x len(b)); 0 where both boxes are empty."""
    ih = (torch.minimum(a[:, None, 2], b[None, :, 2]) - torch.maximum(a[:, None, 0], b[None, :, 0]))
    iw = (torch.minimum(a[:, None, 3], b[None, :, 3]) - torch.maximum(a[:, None, 1], b[None, :, 1]))
    inter = ih.clamp_(min=0) * iw.clamp_(min=0)
    union = box_area(a)[:, None] + box_area(b)[None, :] - inter
    return inter / union.clamp(min=1e-12)


def clip_boxes(boxes: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    h, w = size
    return torch.stack([boxes[:, 0].clamp(0, h), boxes[:, 1].clamp(0, w),
                        boxes[:, 2].clamp(0, h), boxes[:, 3].clamp(0, w)], dim=1)


def encode_boxes(src: torch.Tensor, dst: torch.Tensor,
                 std: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)) -> torch.Tensor:
    """Deltas (dy, dx, dh, dw) that move `src` onto `dst`, divided by `std` (Faster R-CNN's
    coding: centre shifts in units of the source size, log size ratios)."""
    sh, sw = src[:, 2] - src[:, 0], src[:, 3] - src[:, 1]
    sy, sx = src[:, 0] + 0.5 * sh, src[:, 1] + 0.5 * sw
    dh, dw = dst[:, 2] - dst[:, 0], dst[:, 3] - dst[:, 1]
    dy, dx = dst[:, 0] + 0.5 * dh, dst[:, 1] + 0.5 * dw
    eps = torch.finfo(src.dtype).eps
    sh, sw = sh.clamp(min=eps), sw.clamp(min=eps)
    deltas = torch.stack([(dy - sy) / sh, (dx - sx) / sw,
                          torch.log(dh.clamp(min=eps) / sh), torch.log(dw.clamp(min=eps) / sw)], 1)
    return deltas / deltas.new_tensor(std)


def decode_boxes(src: torch.Tensor, deltas: torch.Tensor,
                 std: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)) -> torch.Tensor:
    """Inverse of `encode_boxes`; `deltas` may carry extra leading groups of 4 (per-class boxes)."""
    shape = deltas.shape
    deltas = deltas.reshape(shape[0], -1, 4) * deltas.new_tensor(std)
    sh, sw = (src[:, 2] - src[:, 0])[:, None], (src[:, 3] - src[:, 1])[:, None]
    sy, sx = src[:, 0, None] + 0.5 * sh, src[:, 1, None] + 0.5 * sw
    cy, cx = sy + deltas[..., 0] * sh, sx + deltas[..., 1] * sw
    h = sh * torch.exp(deltas[..., 2].clamp(max=_MAX_LOG_SCALE))
    w = sw * torch.exp(deltas[..., 3].clamp(max=_MAX_LOG_SCALE))
    out = torch.stack([cy - 0.5 * h, cx - 0.5 * w, cy + 0.5 * h, cx + 0.5 * w], dim=2)
    return out.reshape(shape)


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_thresh: float,
        max_keep: int | None = None) -> torch.Tensor:
    """Greedy non-maximum suppression: indices of the kept boxes, by decreasing score. A box is
    dropped when its IoU with a kept, higher-scoring box is > `iou_thresh`. Stops after
    `max_keep`."""
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.argsort(scores.detach(), descending=True, stable=True)
    over = (box_iou(boxes.detach()[order], boxes.detach()[order]) > iou_thresh).cpu().numpy()
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        if max_keep is not None and len(keep) >= max_keep:
            break
        suppressed |= over[i]
    return order[torch.as_tensor(keep, dtype=torch.long, device=boxes.device)]


def batched_nms(boxes: torch.Tensor, scores: torch.Tensor, groups: torch.Tensor,
                iou_thresh: float, max_keep: int | None = None) -> torch.Tensor:
    """NMS within each group (class) only: boxes of different groups never suppress each other.
    Indices of the kept boxes by decreasing score, at most `max_keep` of them."""
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    kept = []
    for g in torch.unique(groups).tolist():
        idx = torch.nonzero(groups == g).flatten()
        kept.append(idx[nms(boxes[idx], scores[idx], iou_thresh, max_keep)])
    kept = torch.cat(kept)
    order = torch.argsort(scores[kept], descending=True, stable=True)
    return kept[order[:max_keep]] if max_keep is not None else kept[order]


def _interp_matrix(lo: torch.Tensor, hi: torch.Tensor, bins: int, sampling_ratio: int,
                   size: int) -> torch.Tensor:
    """K x bins x size weights along one axis: row i averages the linear interpolation weights of
    `sampling_ratio` samples at the centres of the sub-cells of bin i of [lo, hi) (feature index
    space, cell j at coordinate j). A sample more than one cell outside [0, size - 1] weighs 0;
    one within a cell of the border takes the border value."""
    K, s = lo.shape[0], sampling_ratio
    t = (torch.arange(bins * s, dtype=lo.dtype, device=lo.device) + 0.5) / s
    u = lo[:, None] + t[None, :] * ((hi - lo) / bins)[:, None]  # K x bins*s
    valid = ((u >= -1.0) & (u <= size)).to(lo.dtype) / s
    u = u.clamp(0, size - 1)
    low = u.floor().long().clamp(max=size - 1)
    high = (low + 1).clamp(max=size - 1)
    frac = u - low.to(u.dtype)
    w = torch.zeros((K, bins, size), dtype=lo.dtype, device=lo.device)
    row = torch.arange(bins * s, device=lo.device) // s
    w.view(K, -1).scatter_add_(1, row[None] * size + low, (1 - frac) * valid)
    w.view(K, -1).scatter_add_(1, row[None] * size + high, frac * valid)
    return w


def roi_align(features: torch.Tensor, boxes: torch.Tensor, batch_index: torch.Tensor,
              output_size: tuple[int, int], spatial_scale: float,
              sampling_ratio: int = 2) -> torch.Tensor:
    """RoIAlign (Mask R-CNN) with the half-pixel ("aligned=True") convention: a box in image
    coordinates is scaled by `spatial_scale` and shifted by -0.5, so that feature cell j, whose
    centre lies at j + 0.5, is sampled exactly at its value. Each output bin averages
    `sampling_ratio`^2 bilinear samples at the centres of a regular sub-grid. A sample more than one
    cell outside the map is 0; one within a cell of the border takes the border value (as
    torchvision's roi_align).

    Bilinear weights and the validity rule both factor into a row part and a column part, so each
    ROI is Wy @ F @ Wx^T with small interpolation matrices: two matrix products, cheaper on a CPU
    than gathering every sample, backward included.

    features: N x C x H x W; boxes: K x 4 (y1, x1, y2, x2, image px); batch_index: K (long).
    Returns K x C x oh x ow, in the features' memory layout (channels-last or the default).
    """
    K = boxes.shape[0]
    _, C, H, W = features.shape
    oh, ow = output_size
    if K == 0:
        return features.new_zeros((0, C, oh, ow))
    b = boxes.detach().to(features.dtype) * spatial_scale - 0.5
    wy = _interp_matrix(b[:, 0], b[:, 2], oh, sampling_ratio, H)  # K x oh x H
    wx = _interp_matrix(b[:, 1], b[:, 3], ow, sampling_ratio, W)  # K x ow x W
    layout = (torch.channels_last if features.is_contiguous(memory_format=torch.channels_last)
              and not features.is_contiguous() else torch.contiguous_format)
    out = features.new_zeros((K, C, oh, ow))
    for img in torch.unique(batch_index).tolist():
        sel = torch.nonzero(batch_index == img).flatten()
        f = features[img].permute(1, 0, 2).reshape(H, C * W)  # H x (C W)
        t = (wy[sel].reshape(-1, H) @ f).reshape(len(sel), oh * C, W)  # rows interpolated
        r = torch.bmm(t, wx[sel].transpose(1, 2))  # k x (oh C) x ow
        r = r.reshape(len(sel), oh, C, ow).permute(0, 2, 1, 3)
        if len(sel) == K:
            return r.contiguous(memory_format=layout)
        out[sel] = r
    return out.contiguous(memory_format=layout)
