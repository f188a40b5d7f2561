"""Images in, a padded normalised batch out (and the targets resized alike); detections back to
the input's size."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# ImageNet statistics of RGB in [0, 1], so that torchvision-trained weights see what they expect.
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
IGNORE = -1  # label of padding and unknown pixels in the semantic targets
# The depth channel of an RGB-D input: metres from the frame's median depth, in units of this, so
# that it does not depend on the camera's height and spans about as much as a normalised colour.
DEPTH_UNIT_M = 0.05


def normalise_depth(depth: torch.Tensor) -> torch.Tensor:
    """H x W depth (m) -> (depth - its median) / DEPTH_UNIT_M; pixels without a depth (not
    finite, or <= 0, as a sensor's holes and a warp's border) get 0, the median's value."""
    valid = torch.isfinite(depth) & (depth > 0)
    if not valid.any():
        return torch.zeros_like(depth)
    median = depth[valid].median()
    return torch.where(valid, (depth - median) / DEPTH_UNIT_M, torch.zeros_like(depth))


def resized_size(h: int, w: int, min_size: int, max_size: int) -> tuple[tuple[int, int], float]:
    """Shorter side to `min_size` unless the longer side would exceed `max_size`."""
    scale = min(min_size / min(h, w), max_size / max(h, w))
    return (int(round(h * scale)), int(round(w * scale))), scale


def sample_labels(labels: torch.Tensor, scale: tuple[float, float], out_size: tuple[int, int],
                  step: int, valid_size: tuple[int, int]) -> torch.Tensor:
    """Sample (..., H, W) integer maps of the original image at the centres of the pixels of a
    grid of `step` px over the resized image (nearest neighbour); grid pixels whose centre lies
    beyond `valid_size` (the resized image, without padding) get IGNORE."""
    sy, sx = scale
    H, W = labels.shape[-2:]
    cy = (torch.arange(out_size[0], dtype=torch.float32) + 0.5) * step
    cx = (torch.arange(out_size[1], dtype=torch.float32) + 0.5) * step
    rows = (cy / sy).floor().long().clamp(0, H - 1)
    cols = (cx / sx).floor().long().clamp(0, W - 1)
    out = labels[..., rows, :][..., cols].long()
    out[..., cy >= valid_size[0], :] = IGNORE
    out[..., cx >= valid_size[1]] = IGNORE
    return out


class Transform(nn.Module):
    def __init__(self, min_size: int, max_size: int, size_divisible: int = 16):
        super().__init__()
        self.min_size, self.max_size, self.size_divisible = min_size, max_size, size_divisible
        self.register_buffer("mean", torch.tensor(IMAGE_MEAN)[:, None, None], persistent=False)
        self.register_buffer("std", torch.tensor(IMAGE_STD)[:, None, None], persistent=False)

    def forward(self, images: list[torch.Tensor], targets: list[dict] | None = None):
        """images: 3 x H x W uint8 (or float in 0..255), or 4 x H x W float with the depth in
        metres as the fourth channel. Returns (batch N x C x Hp x Wp, resized sizes, scales (sy,
        sx), targets with boxes in resized pixels). Masks stay at the original resolution (with
        their `scale`): the heads sample them where they need them."""
        sizes, scales, out_images, out_targets = [], [], [], []
        for i, img in enumerate(images):
            h, w = img.shape[-2:]
            size, scale = resized_size(h, w, self.min_size, self.max_size)
            x = (img[:3].float() / 255.0 - self.mean) / self.std
            if img.shape[0] == 4:
                x = torch.cat([x, normalise_depth(img[3].float())[None]])
            if size != (h, w):
                x = F.interpolate(x[None], size=size, mode="bilinear", align_corners=False)[0]
            out_images.append(x)
            sizes.append(size)
            sy, sx = size[0] / h, size[1] / w
            scales.append((sy, sx))
            if targets is not None:
                t = dict(targets[i])
                t["boxes"] = t["boxes"].float() * torch.tensor([sy, sx, sy, sx])
                t["scale"] = (sy, sx)
                t["size"] = size
                out_targets.append(t)
        d = self.size_divisible
        hp = max(s[0] for s in sizes)
        wp = max(s[1] for s in sizes)
        hp, wp = (hp + d - 1) // d * d, (wp + d - 1) // d * d
        batch = out_images[0].new_zeros((len(images), out_images[0].shape[0], hp, wp))
        for i, x in enumerate(out_images):
            batch[i, :, :x.shape[1], :x.shape[2]] = x
        return batch, sizes, scales, (out_targets if targets is not None else None)


def paste_masks(mask_probs: torch.Tensor, boxes: torch.Tensor,
                size: tuple[int, int]) -> torch.Tensor:
    """Per-ROI 3-class mask probabilities (D x 3 x M x M) -> D x H x W uint8 label maps (0
    background, 1 visible, 2 occluded): each pixel centre inside its box samples the
    probabilities bilinearly (the M x M grid spans the box exactly) and takes the argmax; pixels
    outside stay 0."""
    H, W = size
    out = torch.zeros((len(boxes), H, W), dtype=torch.uint8)
    for i, (y1, x1, y2, x2) in enumerate(boxes.tolist()):
        r0, r1 = max(int(y1), 0), min(int(-(-y2 // 1)), H)
        c0, c1 = max(int(x1), 0), min(int(-(-x2 // 1)), W)
        if r1 <= r0 or c1 <= c0 or y2 - y1 <= 0 or x2 - x1 <= 0:
            continue
        ry = torch.arange(r0, r1, dtype=torch.float32) + 0.5
        cx = torch.arange(c0, c1, dtype=torch.float32) + 0.5
        gy = 2 * (ry - y1) / (y2 - y1) - 1
        gx = 2 * (cx - x1) / (x2 - x1) - 1
        grid = torch.stack([gx[None, :].expand(len(gy), -1), gy[:, None].expand(-1, len(gx))], 2)
        bg, vis, occ = F.grid_sample(mask_probs[i:i + 1].float(), grid[None], mode="bilinear",
                                     padding_mode="border", align_corners=False)[0]
        # the argmax over (bg, vis, occ), first index on ties
        is_vis = (vis > bg) & (vis >= occ)
        is_occ = (occ > bg) & (occ > vis)
        inside = (gy.abs() <= 1)[:, None] & (gx.abs() <= 1)[None, :]
        out[i, r0:r1, c0:c1] = ((is_vis * 1 + is_occ * 2) * inside).to(torch.uint8)
    return out
