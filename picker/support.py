"""What rests on what: support relations read from the masks and the depth image.

The occlusion graph says what hides what from the camera. What a lift drags along is a narrower
relation: what rests on the object. The two differ both ways:
- a tall box standing beside a flat one, seen at a slant, hides part of it, yet lifting the flat
  one leaves the box where it is (the paper's rule then refuses the flat one);
- three objects on the corners of a large binder hide a few per cent of it, under the paper's
  10%, yet lifting the binder drags them along.

A rests on B where part of A's seen surface lies straight above B, higher than B's top. B's
footprint is drawn from its whole (visible and occluded) mask: its seen points where it is seen,
and where it is hidden, the camera's rays cut at the plane of its top. Only pairs in which A hides
some of B are judged: an object resting on another hides what it rests on.

`SupportGraph` is an `OcclusionGraph` whose edges are these relations, and whose occluded ratio
leaves out what is hidden by neighbours that do not rest on the object: the strategies read it as
they read the occlusion graph.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from picker.occlusion import COVER_THRESHOLD, FULLY_VISIBLE_MAX_OCCLUDED, Masked, OcclusionGraph
from scenes.observation import backproject_pixels

CELL_M = 0.0025  # grid of the footprints, on the horizontal plane
# A's points must lie this many cells inside B's footprint: a neighbour touching B's edge, seen
# over it, stands beside B, not on it
INSIDE_CELLS = 2
ABOVE_M = 0.003  # A's points must rise this far above B's top to lie on it
TOP_BAND_M = 0.015  # B's top: its seen points this close below its highest (its 95th percentile)
MIN_POINTS = 12  # seen points of B below which its top is not fitted (and A is taken to rest)
MIN_SUPPORT_PX = 40  # pixels of A above B's footprint that make A rest on B
MIN_EVIDENCE_PX = 1  # pixels of B's occluded region under A's visible mask to judge the pair
STRIDE_PX = 2  # every other pixel is read, in both directions


def _rays(K: np.ndarray, cam_pose: np.ndarray, rows: np.ndarray, cols: np.ndarray
          ) -> np.ndarray:
    """World directions (N×3) of the camera's rays through pixels (rows, cols)."""
    cam = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1],
                    np.ones(len(rows))], axis=1)
    return cam @ cam_pose[:3, :3].T


def _points(mask: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray
            ) -> np.ndarray:
    """World points of a mask's pixels with a depth reading, every STRIDE_PX-th pixel."""
    rows, cols = np.nonzero(mask[::STRIDE_PX, ::STRIDE_PX])
    rows, cols = rows * STRIDE_PX, cols * STRIDE_PX
    z = depth[rows, cols]
    ok = np.isfinite(z) & (z > 0)
    return backproject_pixels(depth, K, cam_pose, rows[ok], cols[ok])


def top_plane(points: np.ndarray) -> np.ndarray | None:
    """(a, b, c) of the plane z = a·x + b·y + c through an object's top: its seen points within
    TOP_BAND_M of its highest (a box's side faces, seen at a slant, are left out). A top tilted
    more than 45° (a fit to a curved or broken surface) is taken level, at the band's median.
    None for too few points."""
    if len(points) < MIN_POINTS:
        return None
    high = np.percentile(points[:, 2], 95)
    top = points[points[:, 2] >= high - TOP_BAND_M]
    if len(top) < MIN_POINTS:
        return None
    A = np.column_stack([top[:, 0], top[:, 1], np.ones(len(top))])
    coef = np.linalg.lstsq(A, top[:, 2], rcond=None)[0]
    if np.hypot(coef[0], coef[1]) > 1.0:
        return np.array([0.0, 0.0, float(np.median(top[:, 2]))])
    return coef


def footprint_xy(seen: np.ndarray, hidden: np.ndarray, plane: np.ndarray, K: np.ndarray,
                 cam_pose: np.ndarray) -> np.ndarray:
    """Horizontal points (N×2) of an object's footprint: its seen points, and where the camera's
    rays through its hidden pixels (rows, cols) meet the plane of its top."""
    rows, cols = hidden
    if len(rows) == 0:
        return seen[:, :2]
    d = _rays(K, cam_pose, rows.astype(float), cols.astype(float))
    c = cam_pose[:3, 3]
    a, b, h = plane
    # c + t·d on z = a·x + b·y + h
    denom = d[:, 2] - a * d[:, 0] - b * d[:, 1]
    t = (a * c[0] + b * c[1] + h - c[2]) / np.where(np.abs(denom) < 1e-9, -1e-9, denom)
    ok = t > 0
    return np.vstack([seen[:, :2], (c[None, :2] + t[ok, None] * d[ok, :2])])


def footprint_grid(footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(corner, cells) of a footprint (M×2 points) on a grid of CELL_M: the cells its points
    fall in, their gaps closed, less INSIDE_CELLS along its edge."""
    lo = footprint.min(axis=0) - 2 * CELL_M
    cells = np.floor((footprint - lo) / CELL_M).astype(int)
    grid = np.zeros(tuple(cells.max(axis=0) + 3), np.uint8)
    grid[cells[:, 0], cells[:, 1]] = 1
    # close the gaps between the sampled points, then keep the footprint's inside
    grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    k = 2 * INSIDE_CELLS + 1
    return lo, cv2.erode(grid, np.ones((k, k), np.uint8), borderValue=0).astype(bool)


def rests_on(above: np.ndarray, corner: np.ndarray, grid: np.ndarray, plane: np.ndarray) -> int:
    """How many of the points `above` (N×3, world) lie straight above a footprint's grid
    (`footprint_grid`), higher than the plane of its top by ABOVE_M: in pixels, each point
    standing for the STRIDE_PX² pixels it was read for."""
    far = corner + CELL_M * np.array(grid.shape)
    xy = above[:, :2]
    pts = above[np.all((xy >= corner) & (xy < far), axis=1)]
    if len(pts) == 0:
        return 0
    at = np.minimum(((pts[:, :2] - corner) / CELL_M).astype(int), np.array(grid.shape) - 1)
    over = grid[at[:, 0], at[:, 1]]
    higher = pts[:, 2] > pts[:, :2] @ plane[:2] + plane[2] + ABOVE_M
    return int(np.count_nonzero(over & higher)) * STRIDE_PX ** 2


def support_pixels(instances: Sequence[Masked], overlap: np.ndarray, depth: np.ndarray,
                   K: np.ndarray, cam_pose: np.ndarray) -> np.ndarray:
    """P[a, b]: pixels of a's seen surface straight above b (`rests_on`), judged for the pairs
    in which a hides some of b (`overlap`, the occlusion graph's pixels of evidence). An object
    whose top cannot be fitted (too little of it seen) is taken to carry whatever hides it."""
    n = len(instances)
    S = np.zeros((n, n), int)
    seen = [_points(np.asarray(it.visible, bool), depth, K, cam_pose) for it in instances]
    for b in range(n):
        hiders = [a for a in range(n) if overlap[a, b] >= MIN_EVIDENCE_PX]
        if not hiders:
            continue
        plane = top_plane(seen[b])
        if plane is None:
            S[hiders, b] = MIN_SUPPORT_PX
            continue
        hidden = np.nonzero(np.asarray(instances[b].occluded, bool)[::STRIDE_PX, ::STRIDE_PX])
        foot = footprint_xy(seen[b], (hidden[0] * STRIDE_PX, hidden[1] * STRIDE_PX), plane,
                            K, cam_pose)
        corner, grid = footprint_grid(foot)
        for a in hiders:
            S[a, b] = rests_on(seen[a], corner, grid, plane)
    return S


def support_matrix(instances: Sequence[Masked], overlap: np.ndarray, depth: np.ndarray,
                   K: np.ndarray, cam_pose: np.ndarray) -> np.ndarray:
    """S[a, b]: a rests on b (at least MIN_SUPPORT_PX of it straight above b)."""
    return support_pixels(instances, overlap, depth, K, cam_pose) >= MIN_SUPPORT_PX


class SupportGraph(OcclusionGraph):
    """The occlusion graph with the support relations as its edges: A → B when A rests on B.
    `occluded_ratio(i)` counts only what is hidden by nothing detected or by what rests on i; a
    neighbour that hides i without resting on it (a tall box beside it) hides nothing a lift
    would drag along. `occlusion_ratio(i)` keeps the camera's whole occluded ratio."""

    def __init__(self, instances: Sequence[Masked], depth: np.ndarray, K: np.ndarray,
                 cam_pose: np.ndarray, cover_threshold: float = COVER_THRESHOLD,
                 fully_visible_max_occluded: float = FULLY_VISIBLE_MAX_OCCLUDED):
        self._view = (depth, K, cam_pose)
        super().__init__(instances, cover_threshold, fully_visible_max_occluded)
        self._camera_ratio = self._ratio
        self._ratio = [self._load_ratio(i) for i in range(len(self))]

    def _related(self) -> np.ndarray:
        """The support relations, in place of the occlusion graph's."""
        self.resting_px = support_pixels(self.instances, self.overlap, *self._view)
        self.supports = self.resting_px >= MIN_SUPPORT_PX
        return self.supports

    def _load_ratio(self, i: int) -> float:
        """Of i's pixels, the share hidden other than by neighbours that do not rest on it."""
        occ = int(np.count_nonzero(self.instances[i].occluded))
        vis = int(np.count_nonzero(self.instances[i].visible))
        if occ + vis == 0:
            return 0.0
        beside = sum(int(self.overlap[a, i]) for a in range(len(self))
                     if a != i and not self.supports[a, i])
        return max(occ - beside, 0) / (occ + vis)

    def load_px(self, i: int) -> int:
        """Pixels of what rests on i, seen straight above it: how much a lift would drag."""
        return int(sum(self.resting_px[a, i] for a in self.occluders(i)))

    def occlusion_ratio(self, i: int) -> float:
        """The camera's occluded ratio of i, whatever hides it."""
        return self._camera_ratio[i]
