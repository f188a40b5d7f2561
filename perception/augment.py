"""Training augmentation of the original, with OpenCV: colour gains, HSV gains, blur (image only)
and a random affine warp applied alike to the image (bilinear) and to every instance mask
(nearest neighbour), in this order."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.data import clean_instances


@dataclass(frozen=True)
class AugmentConfig:
    colour: bool = True
    geometric: bool = True
    p_rg_gain: float = 0.3
    rg_gains: tuple[float, ...] = (1.0, 1.5)  # one gain for both R and G
    p_hsv_gain: float = 0.3
    sv_gains: tuple[float, ...] = (0.5, 2.0)  # one gain for both S and V
    p_blur: float = 0.3
    blur_sigmas: tuple[float, ...] = (0.0, 1.0)  # px
    p_affine: float = 0.8
    scale: tuple[float, float] = (0.5, 2.0)
    translate_px: int = 16
    rotate_deg: float = 180.0
    shear_deg: float = 16.0


def affine_matrix(size: tuple[int, int], scale: float, rotate_deg: float, shear_deg: float,
                  translate: tuple[float, float]) -> np.ndarray:
    """2 x 3 matrix in OpenCV's pixel coordinates (x, y; pixel centres at integers) that scales,
    shears and rotates about the image centre, then translates by (tx, ty) px."""
    h, w = size
    c = np.array([[1, 0, (w - 1) / 2.0], [0, 1, (h - 1) / 2.0], [0, 0, 1]])
    a = np.deg2rad(rotate_deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    shear = np.array([[1, np.tan(np.deg2rad(shear_deg)), 0], [0, 1, 0], [0, 0, 1]])
    s = np.diag([scale, scale, 1.0])
    t = np.array([[1, 0, translate[0]], [0, 1, translate[1]], [0, 0, 1]])
    return (t @ c @ rot @ shear @ s @ np.linalg.inv(c))[:2]


def warp_frame(frame: dict, matrix: np.ndarray) -> dict:
    """The image warped bilinearly, the masks and the depth image (if any) by nearest neighbour
    (a depth blended across an edge would be a surface that is not there), borders 0 (no depth);
    instances left without pixels are dropped and boxes recomputed."""
    h, w = frame["img"].shape[:2]
    out = dict(frame)
    for key in ("K", "cam_pose"):  # the camera no longer fits the warped image
        out.pop(key, None)
    out["img"] = cv2.warpAffine(frame["img"], matrix, (w, h), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    masks = [cv2.warpAffine(m, matrix, (w, h), flags=cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0) for m in frame["masks"]]
    out["masks"] = np.stack(masks) if masks else frame["masks"]
    if "depth" in frame:
        out["depth"] = cv2.warpAffine(frame["depth"], matrix, (w, h), flags=cv2.INTER_NEAREST,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return clean_instances(out, drop_invisible=False)


def augment(frame: dict, rng: np.random.Generator, config: AugmentConfig = AugmentConfig()) -> dict:
    frame = dict(frame)
    img = frame["img"]
    if config.colour:
        if rng.random() < config.p_rg_gain:
            g = float(rng.choice(config.rg_gains))
            img = img.astype(np.float32)
            img[..., :2] *= g
            img = np.clip(img, 0, 255).astype(np.uint8)
        if rng.random() < config.p_hsv_gain:
            g = float(rng.choice(config.sv_gains))
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.float32)
            hsv[..., 1:] *= g
            img = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
        if rng.random() < config.p_blur:
            sigma = float(rng.choice(config.blur_sigmas))
            if sigma > 0:
                img = cv2.GaussianBlur(img, (0, 0), sigma)
    frame["img"] = img
    if config.geometric and rng.random() < config.p_affine:
        m = affine_matrix(img.shape[:2], scale=float(rng.uniform(*config.scale)),
                          rotate_deg=float(rng.uniform(-config.rotate_deg, config.rotate_deg)),
                          shear_deg=float(rng.uniform(-config.shear_deg, config.shear_deg)),
                          translate=tuple(rng.integers(-config.translate_px,
                                                       config.translate_px + 1, size=2)))
        frame = warp_frame(frame, m)
    return frame
