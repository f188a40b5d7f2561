"""Amodal completion from the objects' known shapes, after the network.

The network draws an object's visible region well (visible SQ near 88) and its occluded region
badly (occluded SQ near 29): a thin strip along a contact scores 0 unless drawn nearly pixel for
pixel, and the image shows no edge where an occluded region ends under another object
(records/RESULTS.md, the bounds). But each of the 40 objects is a known rigid shape (the catalog's
boxes and cylinders, `perception.shapes`), and the depth image shows where its visible surface
lies. So the object's solids are fitted to the visible depth points (ICP, point to plane, from
72 starting orientations, 18 for a plain box, narrowed in ROUNDS), the fit the image contradicts
least is kept, and the solids are rendered into the camera:

- where the camera sees their surface (the seen depth within DEPTH_TOLERANCE_M of the model's)
  the object is visible, which adds what the network's visible mask missed;
- where something lies in front of them, the object is occluded;
- when the image hardly contradicts the fit (TRUSTED_CONTRADICTED_SHARE), the network's visible
  mask is kept only on the model's silhouette, and not where the camera sees something well in
  front of the model's surface (IN_FRONT_M): the network's masks bleed a pixel or two onto the
  neighbours, and a trusted fit says where the object ends.

A fit is contradicted where the camera sees farther than the model's surface (the model would be
in view there), where the network's visible mask lies off the model, and where that mask lies
on the model but the camera sees it well in front (a model sunk behind the seen surface).
Instances whose visible mask is too small to fit keep the network's masks. When little of an object is in view, its
points leave it free to slide along the face they lie on: a fit the camera sees through is slid
along the object's axes and fitted again (SLIDE_PASSES), and the image judges once more.

The ICP, the rendering and the judging are plain loops compiled with numba: some 10 to 15 ms per
instance on two cores, more for one slid (`LearnedSegmenter(complete=True)`; records/RESULTS.md).

Beyond the paper, which draws both regions with the network alone. It uses the catalog's
geometry (what a picking cell knows of its objects), never the simulator's state.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from perception import shapes
from perception.data import OCCLUDED, VISIBLE
from scenes.catalog import by_id
from scenes.masks import mask_bbox
from scenes.observation import backproject_pixels

# numba tries an Intel TBB first, and warns of the too old one some wheels bring along before it
# falls back to OpenMP: ask for OpenMP first, unless the user chose (NUMBA_THREADING_LAYER...)
if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

MIN_VISIBLE_PX = 100  # visible pixels below which an instance keeps the network's masks
# The search narrows in rounds: every start briefly, the best of them longer, the best of those
# at the fine distance. Each round: (visible points, starts kept from the round before, ICP
# correspondence distance in m, iterations at most).
# The first distance is wide, as a start puts the seen surface's centroid at the object's
# centre, half its thickness away (2.25 cm for the binder).
ROUNDS = ((60, None, 0.05, 10), (60, None, 0.02, 10), (300, 6, 0.005, 15))
CONVERGED = 1e-6  # an ICP step this small (rad and m) ends a start's iterations
START_YAWS_DEG = (0.0, 30.0, 60.0)  # with the 24 turns of a cube: 72 starting orientations
DEPTH_TOLERANCE_M = 0.004  # a pixel seen this near the model's surface lies on it
SEEN_BEHIND_M = 0.01  # the camera seeing this far behind the model's surface contradicts it
BOX_MARGIN_PX = 2  # around the projected model, the pixels rendered
# two fits this close in rotation and position are one: starts that converged to the same pose
SAME_POSE_DEG, SAME_POSE_M = 3.0, 0.003
# A fit the camera sees through over more than this share of its silhouette is wrong: the
# network's masks are kept (a book two thirds under another, fitted tilted through it; on the 4
# validation piles mPQ 56.8 with this rule against 56.9 without)
MAX_CONTRADICTED_SHARE = 0.2
# A fit the camera sees through over no more than this share of its silhouette is trusted over
# the network: its visible mask is clipped to the silhouette, and pixels of it the camera sees
# more than IN_FRONT_M (m) nearer than the model's surface are something lying on the object
# (on the 30 validation piles mPQ 61.4 -> 63.6; shares 0.01 and 0.03 within 0.1, 7 and 14 mm
# within 0.2; clipping every fit that is not refused, 62.4; with the sunk pixels judged, 64.2)
TRUSTED_CONTRADICTED_SHARE = 0.02
IN_FRONT_M = 0.01
SCORE_STRIDE_PX = 2  # the refined fits are judged on every second row and column
# When only a face of an object is in view, its points fit wherever the face extends, and the
# fits the starts placed around them poke out where the camera sees past the object: such a fit
# is slid along its own axes and refitted, and the image judges again (on the 30 validation
# piles, the specks below dropped either way, mPQ 56.2 -> 60.2). Up to SLIDE_PASSES times,
# while the best fit is seen through over more than SLIDE_ABOVE_SHARE of its silhouette, the
# SLIDE_FITS best fits are each moved by +- these fractions of the object's extent along each
# of its axes, then ICP'd as the last round.
SLIDE_PASSES = 3
SLIDE_ABOVE_SHARE = 0.05
SLIDE_FITS = 6
SLIDE_STEPS = (0.25, 0.5)
SLIDE_ITERATIONS = 10
SLIDE_STRIDE_PX = 8  # the slid fits are judged coarser; the SLIDE_FITS best of them again
# Occluded specks smaller than this (px, 8-connected) are dropped from a completed mask: slivers
# along the fitted silhouette's edge, where a neighbour a few mm higher begins (on the 30
# validation piles +0.7 mPQ; 10 px +0.5, 100 px +0.2)
MIN_OCCLUDED_SPECK_PX = 30
# A fit against which more pixels speak than this share of the network's visible region does
# not explain what the network saw: the shape named is not the one in view. The robot drops
# such a detection when it also scores low (perception.decoding.UNEXPLAINED_MAX_SCORE): of the
# completed detections of the 30 validation piles, the median share is 0.05 for the true
# positives and 0.43 for the false positives of a class the pile holds.
UNEXPLAINED_SHARE = 0.4


@dataclass(frozen=True)
class ObjectModel:
    """An object's solids (`perception.shapes`), in its own frame (m)."""

    parts: np.ndarray  # P x shapes.ROW
    corners: np.ndarray  # 8P x 3: of the parts' bounding boxes, for the projected extent
    # one box centred on the object's frame and aligned with it: the half turns about its axes
    # map it onto itself, so a quarter of the starting orientations give every distinct fit
    box_symmetric: bool = False


@functools.lru_cache(maxsize=None)
def object_model(label: int) -> ObjectModel:
    """The catalog's object `label` (1..40)."""
    parts = by_id(label).parts
    rows = shapes.encode(parts)
    symmetric = (len(parts) == 1 and parts[0].kind == "box" and not any(parts[0].offset)
                 and not any(parts[0].rpy))
    return ObjectModel(rows, shapes.corners(rows), symmetric)


def _rotation_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


HALF_TURNS = tuple(np.diag(d) for d in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)))


@functools.lru_cache(maxsize=2)
def start_rotations(box_symmetric: bool = False) -> tuple[np.ndarray, ...]:
    """The 24 proper rotations that map the axes onto the axes, each turned by START_YAWS_DEG
    about the world's vertical (object from world). For a box-symmetric object, one of each
    four that differ by a half turn of the object about one of its axes: 6 of the 24."""
    turns: list[np.ndarray] = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for signs in np.array(np.meshgrid([1, -1], [1, -1], [1, -1])).T.reshape(-1, 3):
            r = np.zeros((3, 3))
            r[np.arange(3), perm] = signs
            if np.linalg.det(r) > 0 and not (box_symmetric and any(
                    np.array_equal(h @ r, t) for t in turns for h in HALF_TURNS)):
                turns.append(r)
    return tuple(r @ _rotation_z(yaw) for r in turns for yaw in START_YAWS_DEG)


@numba.njit(cache=True)
def _rodrigues(wx, wy, wz):
    """The rotation matrix of the rotation vector w (rad)."""
    theta = np.sqrt(wx * wx + wy * wy + wz * wz)
    if theta < 1e-12:
        return np.array([[1.0, -wz, wy], [wz, 1.0, -wx], [-wy, wx, 1.0]])
    x, y, z = wx / theta, wy / theta, wz / theta
    c, s = np.cos(theta), np.sin(theta)
    v = 1 - c
    return np.array([[c + x * x * v, x * y * v - z * s, x * z * v + y * s],
                     [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
                     [z * x * v - y * s, z * y * v + x * s, c + z * z * v]])


@numba.njit(cache=True)
def _solve_spd(a, b):
    """x with a x = b, for a symmetric positive definite (Cholesky, a = L L^T)."""
    n = b.shape[0]
    low = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = a[i, j]
            for k in range(j):
                acc -= low[i, k] * low[j, k]
            low[i, j] = np.sqrt(acc) if i == j else acc / low[j, j]
    y = np.empty(n)
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= low[i, k] * y[k]
        y[i] = acc / low[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for k in range(i + 1, n):
            acc -= low[k, i] * x[k]
        x[i] = acc / low[i, i]
    return x


@numba.njit(cache=True)
def _icp_start(parts, points, r, t, max_distance, iterations):
    """`icp` from one start (r 3 x 3, t 3): (r, t, fitness, rmse)."""
    n = points.shape[0]
    fitness, rmse = 0.0, 0.0
    j = np.empty(6)
    for step in range(iterations + 1):
        a, b = np.zeros((6, 6)), np.zeros(6)
        paired, squares = 0, 0.0
        for i in range(n):
            p = points[i]
            x = r[0, 0] * p[0] + r[0, 1] * p[1] + r[0, 2] * p[2] + t[0]
            y = r[1, 0] * p[0] + r[1, 1] * p[1] + r[1, 2] * p[2] + t[1]
            z = r[2, 0] * p[0] + r[2, 1] * p[1] + r[2, 2] * p[2] + t[2]
            qx, qy, qz, nx, ny, nz, d = shapes.closest_point(parts, x, y, z)
            if d >= max_distance:
                continue
            paired += 1
            squares += d * d
            res = nx * (x - qx) + ny * (y - qy) + nz * (z - qz)
            # d res / d (small rotation w, translation v) of x -> x + w × x + v
            j[0], j[1], j[2] = y * nz - z * ny, z * nx - x * nz, x * ny - y * nx
            j[3], j[4], j[5] = nx, ny, nz
            for u in range(6):
                b[u] -= j[u] * res
                for v in range(u, 6):
                    a[u, v] += j[u] * j[v]
        fitness = paired / n
        rmse = np.sqrt(squares / paired) if paired else 0.0
        if step == iterations or paired < 6:
            break
        for u in range(6):
            for v in range(u):
                a[u, v] = a[v, u]
        # what a flat face leaves free (turning about its normal, sliding along it): damped
        # to stay put rather than guessed
        damping = 1e-9 + 1e-6 * np.trace(a)
        for u in range(6):
            a[u, u] += damping
        delta = _solve_spd(a, b)
        dr = _rodrigues(delta[0], delta[1], delta[2])
        r_new, t_new = np.zeros((3, 3)), delta[3:].copy()
        for u in range(3):
            for v in range(3):
                t_new[u] += dr[u, v] * t[v]
                for w in range(3):
                    r_new[u, v] += dr[u, w] * r[w, v]
        r, t = r_new, t_new
        if np.sqrt(np.sum(delta * delta)) < CONVERGED:
            break
    return r, t, fitness, rmse


@numba.njit(cache=True, parallel=True)
def icp(parts, points, rotations, translations, max_distance, iterations):
    """Point-to-plane ICP of the world `points` (N x 3) onto the solids `parts`, from each of S
    starts (object from world: rotations S x 3 x 3, translations S x 3). Each step pairs the
    points within `max_distance` (m) of the surface with their closest surface points, and
    solves the linearised least squares of their distances along the surface's normals.
    Returns the final rotations and translations, and of each its fitness (the fraction of
    points paired) and the RMS distance of the paired points (m)."""
    n_starts = rotations.shape[0]
    out_r, out_t = np.empty_like(rotations), np.empty_like(translations)
    fitness, rmse = np.zeros(n_starts), np.zeros(n_starts)
    for s in numba.prange(n_starts):  # the starts are independent: as many at once as cores
        r, t, f, e = _icp_start(parts, points, rotations[s].copy(), translations[s].copy(),
                                max_distance, iterations)
        out_r[s], out_t[s], fitness[s], rmse[s] = r, t, f, e
    return out_r, out_t, fitness, rmse


@numba.njit(cache=True, inline="always")  # in the pixel loops: a call per pixel costs 15%
def _pixel_depth(parts, to_object, ox, oy, oz, row, col, fx, fy, cx, cy):
    """The depth (m, along the camera's axis) of the solids at pixel (row, col), inf off them:
    its ray, of unit length along the camera's axis, from the camera's centre (ox, oy, oz in
    the object's frame), turned by to_object (camera to object)."""
    u, v, m = (col - cx) / fx, (row - cy) / fy, to_object
    return shapes.ray_hit(parts, ox, oy, oz, m[0, 0] * u + m[0, 1] * v + m[0, 2],
                          m[1, 0] * u + m[1, 1] * v + m[1, 2], m[2, 0] * u + m[2, 1] * v + m[2, 2])


@numba.njit(cache=True, parallel=True)
def _render(parts, to_object, origin, fx, fy, cx, cy, r0, r1, c0, c1, stride):
    """Depth (m, along the camera's axis) of the solids over the pixels rows r0:r1:stride,
    columns c0:c1:stride; inf off the silhouette. to_object: rotation camera to object;
    origin: the camera's centre in the object's frame."""
    rows, cols = (r1 - r0 + stride - 1) // stride, (c1 - c0 + stride - 1) // stride
    out = np.empty((rows, cols))
    for i in numba.prange(rows):
        for k in range(cols):
            out[i, k] = _pixel_depth(parts, to_object, origin[0], origin[1], origin[2],
                                     r0 + i * stride, c0 + k * stride, fx, fy, cx, cy)
    return out


@numba.njit(cache=True, parallel=True)
def _judge_poses(parts, corners, rotations, translations, cam_r, cam_p, fx, fy, cx, cy, depth,
                 visible, stride, margin, seen_behind):
    """For each of S poses (object from world: rotations S x 3 x 3, translations S x 3): the
    pixel box the solids project into, grown by `margin` (row0, row1, col0, col1; row1 = 0 when
    out of view), and over its every `stride`-th row and column the counts of the silhouette's
    pixels, of those where the seen `depth` lies more than `seen_behind` (m) beyond the model's
    surface, of those in `visible`, and of those in `visible` seen more than `seen_behind` in
    front of it. cam_r, cam_p: the camera's rotation and centre, world."""
    n = rotations.shape[0]
    h, w = depth.shape
    boxes = np.zeros((n, 4), dtype=np.int64)
    # silhouette, contradicted, visible on it, visible on it but seen in front of the surface
    counts = np.zeros((n, 4), dtype=np.int64)
    for s in numba.prange(n):
        r, t = rotations[s], translations[s]
        # the corners in the camera: x_c = cam_r^T (r^T (x_o - t) - cam_p)
        umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
        behind = False
        for q in range(corners.shape[0]):
            d0, d1, d2 = corners[q, 0] - t[0], corners[q, 1] - t[1], corners[q, 2] - t[2]
            wx = r[0, 0] * d0 + r[1, 0] * d1 + r[2, 0] * d2 - cam_p[0]
            wy = r[0, 1] * d0 + r[1, 1] * d1 + r[2, 1] * d2 - cam_p[1]
            wz = r[0, 2] * d0 + r[1, 2] * d1 + r[2, 2] * d2 - cam_p[2]
            xc = cam_r[0, 0] * wx + cam_r[1, 0] * wy + cam_r[2, 0] * wz
            yc = cam_r[0, 1] * wx + cam_r[1, 1] * wy + cam_r[2, 1] * wz
            zc = cam_r[0, 2] * wx + cam_r[1, 2] * wy + cam_r[2, 2] * wz
            if zc <= 1e-3:
                behind = True
                break
            u, v = fx * xc / zc + cx, fy * yc / zc + cy
            umin, umax, vmin, vmax = min(umin, u), max(umax, u), min(vmin, v), max(vmax, v)
        if behind:
            continue
        r0, r1 = max(int(vmin) - margin, 0), min(int(vmax) + margin + 1, h)
        c0, c1 = max(int(umin) - margin, 0), min(int(umax) + margin + 1, w)
        if r1 <= r0 or c1 <= c0:
            continue
        boxes[s, 0], boxes[s, 1], boxes[s, 2], boxes[s, 3] = r0, r1, c0, c1
        # rays in the object's frame: the camera's centre r cam_p + t, directions r cam_r (u v 1)
        ox = r[0, 0] * cam_p[0] + r[0, 1] * cam_p[1] + r[0, 2] * cam_p[2] + t[0]
        oy = r[1, 0] * cam_p[0] + r[1, 1] * cam_p[1] + r[1, 2] * cam_p[2] + t[1]
        oz = r[2, 0] * cam_p[0] + r[2, 1] * cam_p[1] + r[2, 2] * cam_p[2] + t[2]
        m = np.zeros((3, 3))  # r cam_r, written out: numba's matmul needs scipy's BLAS
        for a in range(3):
            for b in range(3):
                for c in range(3):
                    m[a, b] += r[a, c] * cam_r[c, b]
        on = contradicted = seen = in_front = 0
        for row in range(r0, r1, stride):
            for col in range(c0, c1, stride):
                z = _pixel_depth(parts, m, ox, oy, oz, row, col, fx, fy, cx, cy)
                if z < np.inf:
                    on += 1
                    if depth[row, col] > z + seen_behind:
                        contradicted += 1
                    if visible[row, col]:
                        seen += 1
                        if depth[row, col] < z - seen_behind:
                            in_front += 1
        counts[s, 0], counts[s, 1], counts[s, 2], counts[s, 3] = on, contradicted, seen, in_front
    return boxes, counts


def render_depth(model: ObjectModel, pose: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                 box: tuple[int, int, int, int], stride: int = 1) -> np.ndarray:
    """The camera's depth (m, along its axis) of the model at `pose` (world from object) over
    the pixels box (row0, row1, col0, col1), every `stride`-th row and column; inf where the
    model is not in view."""
    r0, r1, c0, c1 = box
    rotation, position = pose[:3, :3], pose[:3, 3]
    return _render(model.parts, rotation.T @ cam_pose[:3, :3],
                   rotation.T @ (cam_pose[:3, 3] - position), K[0, 0], K[1, 1], K[0, 2],
                   K[1, 2], r0, r1, c0, c1, stride)


@dataclass(frozen=True)
class Fit:
    """An object model placed in the world to match an instance's visible depth points."""

    pose: np.ndarray  # 4 x 4, world from object
    fitness: float  # fraction of the visible points paired in the last ICP round
    rmse_m: float  # of those points
    contradicted_px: int  # pixels where the camera sees farther than the model's surface
    missed_px: int  # visible pixels off the model's silhouette
    # visible pixels on it that the camera sees more than SEEN_BEHIND_M in front of its surface:
    # a model sunk behind what was seen is never seen through, yet explains none of it (on the
    # 30 validation piles, with the trusted fits' clipping: mPQ 63.6 -> 64.2)
    sunk_px: int
    box: tuple[int, int, int, int]  # pixels rendered (row0, row1, col0, col1)
    silhouette_px: int  # pixels of the model's silhouette

    @property
    def against_px(self) -> int:
        """The pixels that speak against the fit: the one the image contradicts least is kept."""
        return self.contradicted_px + self.missed_px + self.sunk_px


def _as_icp(fits: list[Fit]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The fits as ICP gives them: rotations S x 3 x 3 and translations S x 3 (object from
    world), fitness and RMS distance S."""
    rotations = np.array([f.pose[:3, :3].T for f in fits]).reshape(-1, 3, 3)
    positions = np.array([f.pose[:3, 3] for f in fits]).reshape(-1, 3)
    translations = -np.einsum("sij,sj->si", rotations, positions)
    return (rotations, translations, np.array([f.fitness for f in fits]),
            np.array([f.rmse_m for f in fits]))


def _evenly(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over range(n) (all of them when k >= n)."""
    return np.arange(n) if k >= n else np.linspace(0, n - 1, k).round().astype(int)


def _pixels(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """np.nonzero(mask), in its order, searched within the mask's bounding box only."""
    if not mask.any():
        return np.nonzero(mask)
    r0, c0, r1, c1 = (int(v) for v in mask_bbox(mask))
    r, c = np.nonzero(mask[r0:r1, c0:c1])
    return r + r0, c + c0


def _judge(model: ObjectModel, rotations: np.ndarray, translations: np.ndarray, fitness,
           rmse, visible: np.ndarray, n_visible: int, depth: np.ndarray, K: np.ndarray,
           cam_pose: np.ndarray, stride: int = SCORE_STRIDE_PX) -> list[Fit]:
    """The fits of ICP's poses (object from world: rotations S x 3 x 3, translations S x 3) in
    view, the image contradicting least first, with the pixels that speak against each
    (contradicted, missed of the `n_visible` pixels of `visible`, sunk) counted on every `stride`-th
    row and column and scaled back."""
    if len(rotations) == 0:
        return []
    rotations, translations = np.asarray(rotations, float), np.asarray(translations, float)
    boxes, counts = _judge_poses(model.parts, model.corners, rotations, translations,
                                 cam_pose[:3, :3], cam_pose[:3, 3], K[0, 0], K[1, 1], K[0, 2],
                                 K[1, 2], depth, visible, stride, BOX_MARGIN_PX, SEEN_BEHIND_M)
    fits = []
    for r, t, f, e, box, (on, contradicted, seen, sunk) in zip(
            rotations, translations, fitness, rmse, boxes, counts * stride * stride):
        if box[1] == 0:
            continue
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = r.T, -r.T @ t
        fits.append(Fit(pose, float(f), float(e), int(contradicted),
                        max(n_visible - int(seen), 0), int(sunk), tuple(int(b) for b in box),
                        int(on)))
    return sorted(fits, key=lambda f: f.against_px)  # stable: ties keep ICP's order


def slid_starts(rotations: np.ndarray, translations: np.ndarray, extent: np.ndarray,
                steps: tuple[float, ...] = SLIDE_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Each fit (object from world: rotations S x 3 x 3, translations S x 3) moved along each of
    the object's own axes by +- each step times its `extent` (m, along that axis): 6 x len(steps)
    starts per fit, the fits' order kept. Moving the object by d along its axis k moves the
    world, seen from the object, by -d along k: the rotation stays, the translation loses d e_k."""
    shifts = np.array([sign * step * extent[k] * np.eye(3)[k]
                       for k in range(3) for step in steps for sign in (-1.0, 1.0)])
    out_t = translations[:, None, :] - shifts[None]
    out_r = np.repeat(rotations[:, None], len(shifts), axis=1)
    return out_r.reshape(-1, 3, 3), out_t.reshape(-1, 3)


def _distinct_best(rotations, translations, fitness, rmse, keep):
    """Indices of the `keep` best fits (all when None), by fitness to 0.01 then RMS, leaving
    out any within SAME_POSE_DEG and SAME_POSE_M of a better one: starts that converged to the
    same pose."""
    order = np.lexsort((np.arange(len(fitness)), rmse, -np.round(fitness, 2)))
    origins = -np.einsum("sji,sj->si", rotations, translations)  # the objects' centres, world
    # the angle between two rotations: trace(Ra Rb^T) = 1 + 2 cos(angle)
    cos = (np.einsum("aij,bij->ab", rotations, rotations) - 1) / 2
    apart = np.linalg.norm(origins[:, None] - origins[None], axis=-1)
    same = (cos > np.cos(np.radians(SAME_POSE_DEG))) & (apart < SAME_POSE_M)
    chosen: list[int] = []
    for i in order:
        if not same[i, chosen].any():
            chosen.append(int(i))
            if keep is not None and len(chosen) == keep:
                break
    return np.asarray(chosen, dtype=int)


def fit_object(label: int, visible: np.ndarray, depth: np.ndarray, K: np.ndarray,
               cam_pose: np.ndarray) -> Fit | None:
    """The pose of object `label` that fits the depth points of its `visible` mask and that the
    image contradicts least, of ICP's rounds and of the slides of the fits the camera sees
    through; None when the mask is too small to fit."""
    model = object_model(label)
    rows, cols = _pixels(visible)
    if len(rows) < MIN_VISIBLE_PX:
        return None
    most = max(n for n, *_ in ROUNDS)
    pick = _evenly(len(rows), most)
    points = backproject_pixels(depth, K, cam_pose, rows[pick], cols[pick])
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 6:  # the depth image holes that mask: fewer points than unknowns
        return None
    # ICP moves the seen points onto the model: the transforms are object from world
    rotations = np.array(start_rotations(model.box_symmetric))
    translations = -rotations @ points.mean(axis=0)
    fitness = rmse = None
    for n_points, keep, distance, iterations in ROUNDS:
        if fitness is not None:  # after the first round, the best distinct fits go on
            order = _distinct_best(rotations, translations, fitness, rmse, keep)
            rotations, translations = rotations[order], translations[order]
        rotations, translations, fitness, rmse = icp(
            model.parts, points[_evenly(len(points), n_points)], rotations, translations,
            distance, iterations)

    def judged(rotations, translations, fitness, rmse, stride=SCORE_STRIDE_PX) -> list[Fit]:
        return _judge(model, rotations, translations, fitness, rmse, visible, len(rows), depth,
                      K, cam_pose, stride)

    fits = judged(rotations, translations, fitness, rmse)
    extent = np.ptp(model.corners, axis=0)
    last_points, last_distance = points[_evenly(len(points), ROUNDS[-1][0])], ROUNDS[-1][2]
    tried: list[Fit] = []  # the fits slid already: sliding them again gives the same
    for _ in range(SLIDE_PASSES):
        if not fits or fits[0].contradicted_px <= SLIDE_ABOVE_SHARE * fits[0].silhouette_px:
            break
        todo = [f for f in fits if not any(f is g for g in tried)][:SLIDE_FITS]
        if not todo:
            break
        tried += todo
        rotations, translations, *_ = _as_icp(todo)
        slid = icp(model.parts, last_points, *slid_starts(rotations, translations, extent),
                   last_distance, SLIDE_ITERATIONS)
        coarse = judged(*slid, stride=SLIDE_STRIDE_PX)[:SLIDE_FITS]
        fits = sorted(fits + judged(*_as_icp(coarse)), key=lambda f: f.against_px)
    return fits[0] if fits else None


def without_specks(mask: np.ndarray, min_px: int) -> np.ndarray:
    """The boolean `mask` without its 8-connected parts of fewer than `min_px` pixels."""
    if min_px <= 1 or not mask.any():
        return mask
    _, parts, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= min_px
    big[0] = False  # the background
    return big[parts]


def complete_mask(mask: np.ndarray, label: int, depth: np.ndarray, K: np.ndarray,
                  cam_pose: np.ndarray) -> np.ndarray:
    """`completed` without its fit."""
    return completed(mask, label, depth, K, cam_pose)[0]


def completed(mask: np.ndarray, label: int, depth: np.ndarray, K: np.ndarray,
              cam_pose: np.ndarray) -> tuple[np.ndarray, Fit | None]:
    """One instance's H x W 0/1/2 mask completed from its fitted model: visible where the
    network drew it or where the camera sees the model's surface, occluded where something lies
    in front of the model (but for specks under MIN_OCCLUDED_SPECK_PX). A trusted fit
    (TRUSTED_CONTRADICTED_SHARE) keeps of the network's visible mask only what lies on its
    silhouette and not IN_FRONT_M in front of its surface. The mask itself when no model can be
    fitted, or when the camera sees through the fit over more than MAX_CONTRADICTED_SHARE of its
    silhouette."""
    visible = mask == VISIBLE
    fit = fit_object(label, visible, depth, K, cam_pose)
    if fit is None:
        return mask, None
    r0, r1, c0, c1 = fit.box
    z = render_depth(object_model(label), fit.pose, K, cam_pose, fit.box)
    on = np.isfinite(z)
    n_on = np.count_nonzero(on)
    if fit.contradicted_px > MAX_CONTRADICTED_SHARE * n_on:
        return mask, fit
    seen = depth[r0:r1, c0:c1]
    if fit.contradicted_px <= TRUSTED_CONTRADICTED_SHARE * n_on:
        kept = np.zeros_like(visible)
        kept[r0:r1, c0:c1] = on & ~(seen < z - IN_FRONT_M)
        visible = visible & kept
    else:
        visible = visible.copy()
    visible[r0:r1, c0:c1] |= on & (np.abs(seen - z) <= DEPTH_TOLERANCE_M)
    hidden = on & (seen < z - DEPTH_TOLERANCE_M) & ~visible[r0:r1, c0:c1]
    out = np.zeros_like(mask)
    out[r0:r1, c0:c1][without_specks(hidden, MIN_OCCLUDED_SPECK_PX)] = OCCLUDED
    out[visible] = VISIBLE
    return out, fit


def complete_masks(masks: np.ndarray, labels, depth: np.ndarray, K: np.ndarray,
                   cam_pose: np.ndarray) -> np.ndarray:
    """`complete_mask` of each of N instances (masks N x H x W 0/1/2, labels N)."""
    return completed_masks(masks, labels, depth, K, cam_pose)[0]


def completed_masks(masks: np.ndarray, labels, depth: np.ndarray, K: np.ndarray,
                    cam_pose: np.ndarray) -> tuple[np.ndarray, list[Fit | None]]:
    """`completed` of each of N instances (masks N x H x W 0/1/2, labels N): the N completed
    masks and the N fits."""
    if not len(masks):
        return masks.copy(), []
    pairs = [completed(m, int(lab), depth, K, cam_pose) for m, lab in zip(masks, labels)]
    return np.stack([m for m, _ in pairs]), [f for _, f in pairs]


def unexplained(fit: Fit | None, mask: np.ndarray) -> bool:
    """Whether the object's best fit leaves the network's visible region of `mask` (0/1/2, as
    the network drew it) unexplained: more pixels speak against the fit (`Fit.against_px`) than
    UNEXPLAINED_SHARE of that region. False when nothing could be fitted."""
    return fit is not None and fit.against_px > UNEXPLAINED_SHARE * np.count_nonzero(mask == VISIBLE)
