"""The camera's pose checked against the cell it looks at. A hand-eye calibration a few
millimetres or a fraction of a degree off moves every back-projected point by as much: the cup
then lands beside the crest of a can, or with its lip over the edge of a narrow face. The cell's
fixed surfaces are known (the table top, the source bin's floor and the inner faces of its
drafted walls), and the camera sees them around and between the objects. Every world point
back-projected through a wrong pose is off by one rigid motion, so the motion that brings the
seen fixed surfaces back onto their planes, found by point-to-plane least squares with the
points farthest from their plane left out, corrects the pose.

    fixed = FixedSurfaces.of(layout)       # from the cell's layout, once
    cam_pose = fixed.corrected(depth, K, cam_pose)

A correction that moves no corner of the bin by MIN_MOVE_M is not applied: a calibrated
camera, or one whose error is within the noise of the fit, is used as it is.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from scenes.observation import backproject_pixels, rotation_about

if TYPE_CHECKING:  # scenes.cell loads the simulator; the planner only reads a layout's numbers
    from scenes.cell import CellLayout, Container

SEARCH_M = (0.02, 0.01, 0.005, 0.003)  # points this near a plane count, pass by pass
KEEP_SHARE = 0.8  # of each pass's points, those nearest their plane
INSET_M = 0.015  # each surface's region, kept this far from its edges and corners
PIXEL_STEP = 4  # every 4th row and column of the image
MIN_POINTS = 200  # per surface, for it to count
MIN_CONDITION = 1e-6  # the least ratio of the normal equations' eigenvalues that fixes a motion
MIN_MOVE_M = 0.002  # the least correction applied: one that moves a corner of the bin 2 mm


@dataclass(frozen=True)
class Plane:
    """A fixed surface: n·p = offset on the points of the box lo..hi (world, m), less the box
    `hole` (the source bin, for the table around it)."""

    normal: np.ndarray
    offset: float
    lo: np.ndarray
    hi: np.ndarray
    hole: tuple[np.ndarray, np.ndarray] | None = None

    def near(self, points: np.ndarray, within_m: float) -> np.ndarray:
        """Which points lie in the region and within `within_m` of the plane."""
        ok = np.all((points >= self.lo) & (points <= self.hi), axis=1)
        if self.hole is not None:
            ok &= ~np.all((points >= self.hole[0]) & (points <= self.hole[1]), axis=1)
        return ok & (np.abs(points @ self.normal - self.offset) <= within_m)


@dataclass(frozen=True)
class FixedSurfaces:
    planes: tuple[Plane, ...]
    center: np.ndarray  # the correction turns about this point (the bin's floor centre)
    corners: np.ndarray  # (8, 3) the bin's inner corners at its floor and at its rim

    @classmethod
    def of(cls, layout: CellLayout) -> "FixedSurfaces":
        """The table top around the source bin, the bin's floor and its four inner wall faces."""
        box = layout.source_bin
        planes = [_table(layout, box), _floor(box)] + _walls(box)
        lo, hi = box.inner_bounds()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (box.floor_z, box.rim_z)])
        return cls(tuple(planes), np.array([*box.center_xy, box.floor_z]), corners)

    def correction(self, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray
                   ) -> np.ndarray | None:
        """The 4×4 rigid motion of the world that brings the fixed surfaces seen through
        `cam_pose` onto their planes; None when too few of them are seen to fix all six
        degrees of freedom."""
        rows, cols = np.mgrid[0:depth.shape[0]:PIXEL_STEP, 0:depth.shape[1]:PIXEL_STEP]
        rows, cols = rows.ravel(), cols.ravel()
        d = depth[rows, cols]
        ok = np.isfinite(d) & (d > 0)
        return self.fit(backproject_pixels(depth, K, cam_pose, rows[ok], cols[ok]))

    def fit(self, seen: np.ndarray) -> np.ndarray | None:
        """The 4×4 rigid motion that brings the points (N×3, world) lying on the fixed
        surfaces onto their planes, pass by pass on the points ever nearer them; None when
        the surfaces they lie on leave a motion free."""
        seen = seen[self._near_any(seen, 2.0 * SEARCH_M[0])]
        T = np.eye(4)
        for within in SEARCH_M:
            points = seen @ T[:3, :3].T + T[:3, 3]
            step = self._step(points, within)
            if step is None:
                return None
            T = step @ T
        return T

    def _near_any(self, points: np.ndarray, within_m: float) -> np.ndarray:
        """Which points lie near a fixed surface: the only ones the passes look at."""
        near = np.zeros(len(points), bool)
        for plane in self.planes:
            near |= plane.near(points, within_m)
        return near

    def _step(self, points: np.ndarray, within_m: float) -> np.ndarray | None:
        """One least-squares step of the linearised point-to-plane problem, on each plane's
        points within `within_m` and, of those, the KEEP_SHARE nearest it."""
        rows, rhs = [], []
        for plane in self.planes:
            p = points[plane.near(points, within_m)]
            if len(p) < MIN_POINTS:
                continue
            r = p @ plane.normal - plane.offset
            keep = np.abs(r) <= np.quantile(np.abs(r), KEEP_SHARE)
            p, r = p[keep], r[keep]
            # r + n·t + ((p − c) × n)·ω = 0, weighted so that each surface counts alike
            w = 1.0 / math.sqrt(len(p))
            rows.append(w * np.hstack([np.cross(p - self.center, plane.normal),
                                       np.broadcast_to(plane.normal, p.shape)]))
            rhs.append(-w * r)
        if not rows:
            return None
        A, b = np.vstack(rows), np.concatenate(rhs)
        AtA = A.T @ A  # the normal equations: 6×6, where a solver of the tall system is slow
        eig = np.linalg.eigvalsh(AtA)
        if eig[0] <= MIN_CONDITION * eig[-1]:
            return None  # the surfaces seen leave a motion free
        x = np.linalg.solve(AtA, A.T @ b)
        return _rigid(x[:3], x[3:], self.center)

    def corrected(self, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray) -> np.ndarray:
        """`cam_pose` corrected by the fixed surfaces seen, when the correction is at least
        MIN_MOVE_M at a corner of the bin; `cam_pose` itself otherwise."""
        T = self.correction(depth, K, cam_pose)
        if T is None or correction_size(T, self.corners)[0] < 1e3 * MIN_MOVE_M:
            return cam_pose
        return T @ cam_pose


def correction_size(T: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """How far the rigid motion T moves the farthest moved of `points` (N×3; mm), and by how
    much it turns (degrees)."""
    moved = np.linalg.norm(points @ T[:3, :3].T + T[:3, 3] - points, axis=1).max()
    turn = math.degrees(math.acos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return round(1e3 * float(moved), 2), round(turn, 3)


def _rigid(omega: np.ndarray, t: np.ndarray, center: np.ndarray) -> np.ndarray:
    """p ↦ R(p − c) + c + t, R the rotation by the vector `omega` (rad)."""
    angle = float(np.linalg.norm(omega))
    R = rotation_about(omega / angle, angle) if angle > 0 else np.eye(3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = center + t - R @ center
    return T


def _table(layout: CellLayout, box: Container) -> Plane:
    """The table top (z = 0) around the source bin."""
    c, half = np.asarray(layout.table_center_xy), np.asarray(layout.table_size_xy) / 2
    lo, hi = box.inner_bounds(-(box.wall_thickness + _lean(box) + INSET_M))
    return Plane(np.array([0.0, 0.0, 1.0]), 0.0, np.array([*(c - half + INSET_M), -0.05]),
                 np.array([*(c + half - INSET_M), 0.05]),
                 (np.array([*lo, -1.0]), np.array([*hi, 1.0])))


def _floor(box: Container) -> Plane:
    """The source bin's inner floor, where the objects leave it in view."""
    lo, hi = box.inner_bounds(INSET_M)
    return Plane(np.array([0.0, 0.0, 1.0]), box.floor_z, np.array([*lo, box.floor_z - 0.05]),
                 np.array([*hi, box.floor_z + 0.05]))


def _walls(box: Container) -> list[Plane]:
    """The inner faces of the source bin's four walls, leaning out by its draft from their
    bottom edges on the table, each away from its corners, its floor and its rim."""
    a = math.radians(box.draft_deg)
    lo, hi = box.inner_bounds()
    z_lo, z_hi = box.floor_z + INSET_M, box.rim_z - INSET_M
    lean, reach = _lean(box), 0.03  # the region reaches this far either side of the face
    planes = []
    for axis in (0, 1):
        other = 1 - axis
        for sign, edge in ((-1.0, lo[axis]), (1.0, hi[axis])):
            n = np.zeros(3)
            n[axis], n[2] = -sign * math.cos(a), math.sin(a)  # into the bin, and up
            foot = np.zeros(3)
            foot[axis] = edge
            r_lo, r_hi = np.zeros(3), np.zeros(3)
            r_lo[axis] = min(edge, edge + sign * lean) - reach
            r_hi[axis] = max(edge, edge + sign * lean) + reach
            r_lo[other], r_hi[other] = lo[other] + INSET_M, hi[other] - INSET_M
            r_lo[2], r_hi[2] = z_lo, z_hi
            planes.append(Plane(n, float(n @ foot), r_lo, r_hi))
    return planes


def _lean(box: Container) -> float:
    """How far the top of a drafted wall's inner face stands out from its foot (m)."""
    return box.wall_height * math.tan(math.radians(box.draft_deg))
