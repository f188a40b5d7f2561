"""Procedural textures: each object gets its colour, a pattern and its printed label, so that a
camera model can tell the 40 classes apart. Deterministic: the texture depends on the object only."""
from __future__ import annotations

import colorsys

import cv2
import numpy as np

from scenes.catalog import ObjectSpec

TEXTURE_SIZE_PX = 256
_PATTERNS = ("stripes", "checker", "dots", "band", "grid")


def _contrast(color: tuple[int, int, int]) -> tuple[int, int, int]:
    """A second colour far from `color`: its hue turned by 150°, lightness flipped."""
    h, l, s = colorsys.rgb_to_hls(*(c / 255.0 for c in color))
    r, g, b = colorsys.hls_to_rgb((h + 150 / 360) % 1.0, 0.2 if l > 0.5 else 0.85, max(s, 0.5))
    return int(r * 255), int(g * 255), int(b * 255)


def texture(spec: ObjectSpec) -> np.ndarray:
    """The object's texture, TEXTURE_SIZE_PX² RGB uint8."""
    n = TEXTURE_SIZE_PX
    img = np.empty((n, n, 3), np.uint8)
    img[:] = spec.color
    second = _contrast(spec.color)
    pattern = _PATTERNS[spec.id % len(_PATTERNS)]
    period = 24 + 8 * (spec.id % 4)  # px
    yy, xx = np.mgrid[0:n, 0:n]
    if pattern == "stripes":
        angle = np.deg2rad(15 * (spec.id % 12))
        on = ((xx * np.cos(angle) + yy * np.sin(angle)) // (period / 2)) % 2 == 0
        on &= ((xx + yy) % 3 == 0) | (spec.id % 2 == 0)  # thin or solid stripes
    elif pattern == "checker":
        on = ((xx // period) + (yy // period)) % 2 == 0
    elif pattern == "dots":
        on = ((xx % period - period / 2) ** 2 + (yy % period - period / 2) ** 2) < (period / 4) ** 2
    elif pattern == "band":
        on = (yy > n * 0.62) & (yy < n * 0.85)
    else:
        on = (xx % period < 4) | (yy % period < 4)
    img[on] = second
    # The printed label, in a plain box in the middle, as on a product package.
    cv2.rectangle(img, (12, n // 2 - 34), (n - 12, n // 2 + 30), (250, 250, 250), -1)
    scale = min(1.6, 9.0 / max(len(spec.label), 5))
    (tw, th), _ = cv2.getTextSize(spec.label, cv2.FONT_HERSHEY_DUPLEX, scale, 2)
    cv2.putText(img, spec.label, ((n - tw) // 2, n // 2 + th // 2), cv2.FONT_HERSHEY_DUPLEX,
                scale, spec.color if sum(spec.color) < 600 else second, 2, cv2.LINE_AA)
    cv2.putText(img, f"{spec.id:02d}", (16, 36), cv2.FONT_HERSHEY_SIMPLEX, 1.0, second, 2,
                cv2.LINE_AA)
    return img
