"""Where to put the suction cup on an object, from the depth image and the object's visible mask.

The visible mask selects depth pixels, which become a point cloud in the world frame. As in the
original system, the largest Euclidean cluster (2 cm tolerance, at least 10 points) is kept, which
drops stray pixels of a bleeding mask. Unlike the original, which sucked at the cluster's centroid
from straight above, the cup goes to the surface point nearest the centroid, along the surface
normal there when the surface is within 30° of horizontal; on a steeper surface, along the
nearest direction within 30° of vertical (or straight down, as the rule was first stated). The cup
is kept clear of the bin walls. A place is tried only where the cup would seal: met within its
lip's tilt, nothing in its way, its lip on the seen surface, and sealing where its rigid face
first touches the surface (not resting on a ridge or a curved crest); for a heavy object, near
enough to the seen centroid for the cup to bear its weight.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from scenes.catalog import GRAVITY_M_S2
from scenes.observation import backproject_pixels

CLUSTER_TOLERANCE_M = 0.02  # Euclidean clustering distance of the original
CLUSTER_MIN_POINTS = 10  # smallest cluster of the original, in depth pixels
MAX_TILT_DEG = 30.0  # steepest surface approached along its normal
STEEP_MAX_TILT_DEG = 45.0  # the tool's largest tilt from vertical on surfaces too steep for the
# cone of MAX_TILT_DEG, where such steep approaches are allowed (the target task)
STEEP_MARGIN_DEG = 5.0  # such a surface is met this far inside the seal's limit
SEAL_MAX_TILT_DEG = 20.0  # largest angle between the cup's axis and the surface that still seals
CUP_RADIUS_M = 0.015  # radius of the suction cup's lip
WALL_MARGIN_M = 0.005  # gap kept between the cup's lip and a bin wall
POINT_SPACING_M = 0.008  # the visible pixels are subsampled on a grid about this far apart...
MAX_POINTS = 600  # ...and to at most about this many points
MASK_ERODE_PX = 2  # mask pixels dropped at the border, where depth mixes two surfaces
MAX_POSITIONS = 16  # places on the object tried when the cup cannot seal at the first
LIP_RADIUS_M = 0.9 * CUP_RADIUS_M  # radius of the lip's circle that must lie on the surface
LIP_GAP_M = 0.005  # the lip's compliance: how far from the surface it may still seal
LIP_PROBES = 16  # points of that circle checked
LIP_FIT_SLACK = 0.85  # a place is tried when it lies this fraction of the lip's radius inside
MAX_DEPTH_STEP_M = 0.002  # depth change between neighbouring pixels beyond which a surface
# turns edge-on (about 67° from facing the camera, at this camera's pixel size)
CHAMFER_MIN_STEP = 0.955  # px: OpenCV's 3×3 distance transform per pixel of a straight step
OBSTACLE_MARGIN_M = 0.005  # gap kept around the cup's lip
OBSTACLE_TOLERANCE_M = 0.008  # a surface this much above the suction point is in the way
OBSTACLE_HEIGHT_M = 0.08  # how far up the tool's path is checked
FLATNESS_SCALE_M = 0.002  # RMS deviation from a plane at which quality falls to 1/e
TOUCH_DEPTH_M = 0.0005  # seen points this close to the cup's first touch, along its axis, touch too
TOUCH_FACE_RADIUS_M = 0.006  # the face under a touching point: its seen points this close
TOUCH_POINTS = 40  # touching points tried for a face, nearest the cup's axis first
# A touched face further than this from square with the cup's axis, on a surface under the cup
# further than CURVED_RMS_M (RMS) from a plane, is the side of a curved top
TOUCH_ALIGNED_DEG = 3.0
CURVED_RMS_M = 0.001
FLAT_PATCH_RMS_M = 0.0005  # a patch under the cup this flat (RMS from its plane)...
FLAT_PATCH_FILL = 0.95  # ...and filling this much of the cup's disc is a plane the cup touches


@dataclass(frozen=True)
class BinGeometry:
    """The inner volume of the bin the objects are picked from (world frame, m)."""

    lo_xy: tuple[float, float]
    hi_xy: tuple[float, float]
    floor_z: float
    rim_z: float

    @classmethod
    def from_container(cls, container) -> "BinGeometry":
        """From anything with `inner_bounds()`, `floor_z` and `rim_z` (scenes.cell.Container)."""
        lo, hi = container.inner_bounds()
        return cls(tuple(map(float, lo)), tuple(map(float, hi)), float(container.floor_z),
                   float(container.rim_z))

    def clearance_xy(self, xy: np.ndarray) -> np.ndarray:
        """Horizontal distance (m) from each point to the nearest wall; negative outside."""
        xy = np.atleast_2d(xy)
        x, y = xy[:, 0], xy[:, 1]
        (x0, y0), (x1, y1) = self.lo_xy, self.hi_xy
        return np.minimum(np.minimum(x - x0, x1 - x), np.minimum(y - y0, y1 - y))


@dataclass(frozen=True)
class SuctionPoint:
    position: np.ndarray  # (3,) world, m: a point of the observed surface
    normal: np.ndarray  # (3,) unit, out of the surface (towards the camera)
    approach: np.ndarray  # (3,) unit, the direction the cup travels onto the surface
    pixel: tuple[int, int]  # (row, col) of the position in the image
    quality: float  # in [0, 1]: tilt, flatness, how much of the cup's disc the object fills; 0
    # when the cup cannot seal (too oblique, something in its way, the lip off the surface)
    flatness_rms_m: float  # RMS distance of the surface under the cup from its plane
    cup_fill: float  # fraction of the cup's disc with surface points under it
    n_points: int  # depth pixels of the kept cluster
    obstructed: bool = False  # something stands in the cup's way (then quality is 0)
    lip_on: bool = True  # the lip's circle lies on the seen surface all round (else quality 0)
    # where the cup first touches the surface, on a face it can seal on (else quality 0); None
    # when not checked, the place failing another test
    touch_seals: bool | None = True
    cup: str = "large"  # the cup's lip that is to seal here (motion.suction.CUPS)

    @property
    def tilt_deg(self) -> float:
        """Angle between the surface normal and the vertical."""
        return float(np.degrees(np.arccos(np.clip(self.normal[2], -1.0, 1.0))))

    @property
    def top_down(self) -> bool:
        return bool(self.approach[2] <= -1.0 + 1e-9)

    @property
    def along_normal(self) -> bool:
        return bool(self.approach @ self.normal <= -1.0 + 1e-9)


@dataclass(frozen=True)
class SuctionParams:
    cluster_tolerance_m: float = CLUSTER_TOLERANCE_M
    cluster_min_points: int = CLUSTER_MIN_POINTS
    max_tilt_deg: float = MAX_TILT_DEG
    seal_max_tilt_deg: float = SEAL_MAX_TILT_DEG
    steep_approach: str = "cone"  # beyond max_tilt_deg: "cone" or "top_down"
    # with "cone": the wider cone of surfaces too steep for max_tilt_deg's (none when no wider)
    steep_max_tilt_deg: float = MAX_TILT_DEG
    cup_radius_m: float = CUP_RADIUS_M
    wall_margin_m: float = WALL_MARGIN_M
    point_spacing_m: float = POINT_SPACING_M
    max_points: int = MAX_POINTS
    mask_erode_px: int = MASK_ERODE_PX
    max_positions: int = MAX_POSITIONS
    lip_radius_m: float = LIP_RADIUS_M
    lip_gap_m: float = LIP_GAP_M
    lip_probes: int = LIP_PROBES
    # radius of the lip's own circle, checked where the cup first touches (`first_touch_seals`)
    touch_lip_radius_m: float = LIP_RADIUS_M
    # The moment (N·m) about the grasp that a held object's weight may take of the cup's peel
    # moment: told the object's mass, the search keeps the cup within this moment over its
    # weight of the seen surface's centroid, horizontally (its centre of mass, as far as the
    # camera sees). None: anywhere on the object.
    weight_moment_nm: float | None = None
    obstacle_margin_m: float = OBSTACLE_MARGIN_M
    obstacle_tolerance_m: float = OBSTACLE_TOLERANCE_M
    obstacle_height_m: float = OBSTACLE_HEIGHT_M
    cup: str = "large"  # the lip these radii are of, named in the suction points found
    # heaviest object (kg) the lip may lift; None: any (its weight moment still applies)
    max_mass_kg: float | None = None


def _erode(mask: np.ndarray, px: int) -> np.ndarray:
    """The mask shrunk by `px`, or the mask itself when shrinking would leave nothing."""
    if px <= 0:
        return mask
    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    eroded = cv2.erode(mask.astype(np.uint8), kernel, borderValue=0).astype(bool)
    return eroded if eroded.any() else mask


def surface_mask(visible: np.ndarray, depth: np.ndarray, params: SuctionParams) -> np.ndarray:
    """The pixels of a visible mask whose depth the suction point trusts: seen (finite,
    positive) and off the mask's border, where the depth mixes two surfaces."""
    return _erode(visible & np.isfinite(depth) & (depth > 0), params.mask_erode_px)


def _grid_stride(mask: np.ndarray, depth: np.ndarray, K: np.ndarray, spacing_m: float,
                 max_points: int, min_points: int = 50) -> int:
    """Block size (px) of the clustering grid: blocks about `spacing_m` wide on a surface facing
    the camera, at most about `max_points` of them, and at least about `min_points` for a small
    mask. The clustering's cost grows with the number of neighbours within its tolerance, so the
    density of the points is what must be bounded."""
    n = int(np.count_nonzero(mask))
    z = _median(depth[mask])
    stride = max(int(round(spacing_m * K[0, 0] / z)), int(np.ceil(np.sqrt(n / max_points))))
    return max(1, min(stride, int(np.sqrt(n / min_points))))


def _median(values: np.ndarray) -> float:
    """np.median of a non-empty 1-D array, by one partial sort."""
    n = values.size
    k = n // 2
    part = np.partition(values, k if n % 2 else [k - 1, k])
    return float(part[k]) if n % 2 else float((part[k - 1] + part[k]) / 2.0)


def project_point(point: np.ndarray, K: np.ndarray, cam_pose: np.ndarray
                  ) -> tuple[tuple[int, int], float] | None:
    """((row, col), depth in m) of the pixel a world point falls on, the inverse of
    `backproject_pixels`; None for a point behind the camera."""
    with np.errstate(divide="ignore", invalid="ignore"):  # a pixel behind is discarded
        rows, cols, z = _pixels_of(np.asarray(point, float)[None], K, cam_pose)
    if z[0] <= 1e-6:
        return None
    return (int(rows[0]), int(cols[0])), float(z[0])


def _block_samples(mask: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """One pixel of the mask in every stride × stride block that holds any (a thin sliver keeps
    its samples, unlike a regular grid of pixels), as a boolean image, and the number of mask
    pixels of each block, stored at its sample."""
    h, w = mask.shape
    hb, wb = -(-h // stride), -(-w // stride)
    padded = np.zeros((hb * stride, wb * stride), bool)
    padded[:h, :w] = mask
    blocks = padded.reshape(hb, stride, wb, stride).transpose(0, 2, 1, 3).reshape(hb, wb, -1)
    counts = blocks.sum(axis=-1)
    bi, bj = np.nonzero(counts)
    first = blocks[bi, bj].argmax(axis=-1)
    samples = np.zeros_like(mask)
    weight = np.zeros(mask.shape, int)
    r, c = bi * stride + first // stride, bj * stride + first % stride
    samples[r, c] = True
    weight[r, c] = counts[bi, bj]
    return samples, weight


def largest_cluster(points: np.ndarray, tolerance_m: float, min_size: float = 1,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """Indices of the largest Euclidean cluster (points joined when closer than `tolerance_m`),
    its size the sum of the points' `weights` (1 each by default); empty when no cluster reaches
    `min_size`. DBSCAN with one point per core is exactly single-linkage Euclidean clustering."""
    if len(points) == 0:
        return np.zeros(0, int)
    weights = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(cloud.cluster_dbscan(eps=tolerance_m, min_points=1))
    sizes = np.bincount(labels[labels >= 0], weights=weights[labels >= 0])
    best = int(np.argmax(sizes))
    if sizes[best] < min_size:
        return np.zeros(0, int)
    return np.flatnonzero(labels == best)


def find_suction_point(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                       visible: np.ndarray, bin_geometry: BinGeometry | None = None,
                       params: SuctionParams = SuctionParams(),
                       avoid: tuple[tuple[int, int], float] | None = None,
                       mass_kg: float | None = None) -> SuctionPoint | None:
    """The suction point on the surface seen through `visible`, or None when the mask leaves no
    usable cluster or no surface point keeps the cup clear of the bin walls. With `avoid`
    ((row, col), radius in px), the point lies farther than that from that pixel: another
    place on the same surface, when the arm could not reach the first one. With the object's
    `mass_kg` (and `params.weight_moment_nm`), the point lies near enough to the centroid for
    the cup to bear the object's weight there."""
    if mass_kg is not None and params.max_mass_kg is not None and mass_kg > params.max_mass_kg:
        return None  # too heavy for this lip
    surface = SeenSurface.of(depth, K, cam_pose, visible, params)
    if surface is None:
        return None
    return _PlaceSearch(surface, bin_geometry, params, avoid, mass_kg).run()


@dataclass(frozen=True)
class SeenSurface:
    """The object's surface as the suction point searches it: the mask's box of the depth image
    (`d`, its intrinsics `Kc`, at `offset` (row, col) in the image), the pixels of its largest
    cluster (`member`), the cluster's grid points, and its centroid."""

    depth: np.ndarray  # the whole image, and its intrinsics and camera pose
    K: np.ndarray
    cam_pose: np.ndarray
    d: np.ndarray
    Kc: np.ndarray
    offset: tuple[int, int]
    member: np.ndarray  # (h, w) bool over d
    grid_points: np.ndarray  # (N, 3) world points of the cluster's grid...
    grid_px: np.ndarray  # ...and their (row, col) in d
    points: np.ndarray  # (M, 3) the cluster on the finer grid the centroid is taken over...
    px: np.ndarray  # ...and their (row, col) in d
    centroid: np.ndarray
    fine_stride: int
    n_cluster_px: int

    @classmethod
    def of(cls, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, visible: np.ndarray,
           params: SuctionParams) -> "SeenSurface | None":
        """The surface seen through `visible`; None when it leaves no cluster of enough points."""
        visible = np.asarray(visible, bool)
        rows_any, cols_any = np.flatnonzero(visible.any(axis=1)), np.flatnonzero(visible.any(axis=0))
        if rows_any.size == 0:
            return None
        # Work in the mask's box only; pixel coordinates are shifted back at the end.
        r0, c0 = int(rows_any[0]), int(cols_any[0])
        r1, c1 = int(rows_any[-1]) + 1, int(cols_any[-1]) + 1
        d = depth[r0:r1, c0:c1]
        Kc = crop_intrinsics(K, r0, c0)
        mask = surface_mask(visible[r0:r1, c0:c1], d, params)
        if not mask.any():
            return None
        stride = _grid_stride(mask, d, Kc, params.point_spacing_m, params.max_points)
        samples, weight = _block_samples(mask, stride)
        rows, cols = np.nonzero(samples)
        points = backproject_pixels(d, Kc, cam_pose, rows, cols)
        keep = largest_cluster(points, params.cluster_tolerance_m, params.cluster_min_points,
                               weights=weight[rows, cols])
        if keep.size == 0:
            return None
        member = _cluster_pixels(mask, stride, rows[keep], cols[keep])
        fine_stride = max(1, stride // 3)
        px = _fine_grid(member, fine_stride)
        pts = backproject_pixels(d, Kc, cam_pose, px[:, 0], px[:, 1])
        return cls(depth, K, cam_pose, d, Kc, (r0, c0), member, points[keep],
                   np.stack([rows[keep], cols[keep]], axis=1), pts, px, pts.mean(axis=0),
                   fine_stride, int(weight[rows[keep], cols[keep]].sum()))


def _cluster_pixels(mask: np.ndarray, stride: int, rows: np.ndarray, cols: np.ndarray
                    ) -> np.ndarray:
    """The mask's pixels in the stride × stride blocks of the cluster's samples (rows, cols)."""
    blocks = np.zeros((-(-mask.shape[0] // stride), -(-mask.shape[1] // stride)), bool)
    blocks[rows // stride, cols // stride] = True
    return mask & blocks.repeat(stride, axis=0).repeat(stride, axis=1)[:mask.shape[0],
                                                                        :mask.shape[1]]


def _fine_grid(member: np.ndarray, stride: int) -> np.ndarray:
    """(row, col) of the member pixels on every `stride`-th row and column (all of them when
    that grid misses the mask). The centroid is taken over a grid three times finer than the
    clustering's, since on a curved surface a coarse centroid moves the nearest surface point
    a long way."""
    fine = np.zeros_like(member)
    fine[::stride, ::stride] = member[::stride, ::stride]
    return np.argwhere(fine if fine.any() else member)


class _PlaceSearch:
    """The places on a seen surface tried for the cup, in order: the surface point nearest the
    centroid, then the cluster's grid points nearest it first, each where the cup stays clear
    of the walls, bears the object's weight and keeps off the avoided pixel."""

    def __init__(self, surface: SeenSurface, bin_geometry: BinGeometry | None,
                 params: SuctionParams, avoid: tuple[tuple[int, int], float] | None,
                 mass_kg: float | None):
        self.s, self.bin, self.params, self.avoid = surface, bin_geometry, params, avoid
        self.clear = params.cup_radius_m + params.wall_margin_m
        self.max_offset = (params.weight_moment_nm / (mass_kg * GRAVITY_M_S2)
                           if mass_kg and params.weight_moment_nm is not None else None)
        self._inside_px: np.ndarray | None = None  # the crop's edge distances, once needed

    def run(self) -> SuctionPoint | None:
        """The first place that seals; else the first judged (quality 0); None when no place
        is allowed."""
        nearest = self.nearest()
        if nearest is None:
            return None
        first = None
        if self.lip_may_fit_at(nearest[1]):
            first = self.evaluate(*nearest)
            if first.quality > 0.0:
                return first
        # The cup cannot seal there (something in its way, the lip over an edge, too oblique).
        for point, pixel in self.grid_places()[:self.params.max_positions - 1]:
            sp = self.evaluate(point, pixel)
            if sp.quality > 0.0:
                return sp
            first = first or sp
        return first or self.evaluate(*nearest)  # the lip fits nowhere: judged for its record

    def allowed(self, world_pts: np.ndarray, crop_px: np.ndarray) -> np.ndarray:
        """Which places keep the cup clear of the walls, near enough to the centroid for the
        object's weight, and away from the avoided pixel."""
        ok = np.ones(len(world_pts), bool)
        if self.bin is not None:
            ok &= self.bin.clearance_xy(world_pts[:, :2]) >= self.clear
        if self.max_offset is not None:
            ok &= np.linalg.norm(world_pts[:, :2] - self.s.centroid[:2], axis=1) <= self.max_offset
        if self.avoid is not None:
            (ar, ac), radius_px = self.avoid
            r0, c0 = self.s.offset
            ok &= (crop_px[:, 0] + r0 - ar) ** 2 + (crop_px[:, 1] + c0 - ac) ** 2 > radius_px ** 2
        return ok

    def nearest(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The allowed surface point nearest the centroid and its pixel, refined on the
        full-resolution pixels around the nearest point of the fine grid."""
        s = self.s
        ok = self.allowed(s.points, s.px)
        if not ok.any():
            return None
        pts, px = s.points[ok], s.px[ok]
        k = int(np.argmin(np.linalg.norm(pts - s.centroid, axis=1)))
        near, near_px = _window_points(s.d, s.Kc, s.cam_pose, s.member, px[k], s.fine_stride)
        ok = self.allowed(near, near_px)
        near, near_px = near[ok], near_px[ok]
        j = int(np.argmin(np.linalg.norm(near - s.centroid, axis=1)))
        return near[j], near_px[j]

    def grid_places(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The cluster's allowed grid points, nearest the centroid first, among those where the
        lip may fit and a coarse height map finds nothing in the way."""
        s = self.s
        ok = self.allowed(s.grid_points, s.grid_px)
        pts, px = s.grid_points[ok], s.grid_px[ok]
        fits = self.lip_may_fit(px)
        pts, px = pts[fits], px[fits]
        clear = _clear_from_above(s.depth, s.K, s.cam_pose, pts, px + list(s.offset),
                                  self.params)
        order = np.argsort(np.linalg.norm(pts - s.centroid, axis=1))
        return [(pts[g], px[g]) for g in order if clear[g]]

    def evaluate(self, point: np.ndarray, pixel: np.ndarray) -> SuctionPoint:
        s = self.s
        return _evaluate(s.depth, s.K, s.cam_pose, s.d, s.Kc, s.member, point, tuple(pixel),
                         s.offset, self.bin, self.params, s.n_cluster_px)

    # How far each pixel lies from the edges of the object's seen surface (the mask's border,
    # and steps in depth such as a box's side faces seen edge-on): the lip's circle can only fit
    # where that is about its radius. Cheap, and only used to order the places tried.
    def need_px(self, px: np.ndarray) -> np.ndarray:
        """The distance from the edges (px) at which the lip's circle may fit at each pixel."""
        d = self.s.d
        return (LIP_FIT_SLACK * self.params.lip_radius_m * self.s.Kc[0, 0]
                / d[px[:, 0], px[:, 1]].astype(np.float64)).astype(np.float32)

    def lip_may_fit(self, px: np.ndarray) -> np.ndarray:
        """For each (row, col) of px (N×2), whether the lip's circle may fit there."""
        if self._inside_px is None:
            d = self.s.d
            self._inside_px = _edge_distance_px(d, self.s.member, (0, d.shape[0], 0, d.shape[1]))
        return self._inside_px[px[:, 0], px[:, 1]] >= self.need_px(px)

    def lip_may_fit_at(self, pixel: np.ndarray) -> bool:
        """lip_may_fit of one pixel, from the distances of a window around it only: the 3×3
        chamfer distance is at least CHAMFER_MIN_STEP per pixel of the larger offset, so edges
        outside a window that wide cannot bring the distance under the need."""
        d = self.s.d
        need = float(self.need_px(pixel[None])[0])
        half = int(np.ceil(need / CHAMFER_MIN_STEP)) + 1
        r, c = int(pixel[0]), int(pixel[1])
        box = (max(r - half, 0), min(r + half + 1, d.shape[0]),
               max(c - half, 0), min(c + half + 1, d.shape[1]))
        window = _edge_distance_px(d, self.s.member, box)
        return bool(window[r - box[0], c - box[2]] >= np.float32(need))


def _edge_distance_px(d: np.ndarray, member: np.ndarray, box: tuple[int, int, int, int]
                      ) -> np.ndarray:
    """For the pixels of the box (row0, row1, col0, col1) of the depth image d: the 3×3
    chamfer distance (px) to the nearest pixel off the seen surface: out of `member`, or where
    the depth steps by more than MAX_DEPTH_STEP_M to the next row or column."""
    r0, r1, c0, c1 = box
    sub = d[r0:min(r1 + 1, d.shape[0]), c0:min(c1 + 1, d.shape[1])]  # with the next row, column
    step = np.zeros(sub.shape, np.float32)
    step[:-1] = np.abs(np.diff(sub, axis=0))
    step[:, :-1] = np.maximum(step[:, :-1], np.abs(np.diff(sub, axis=1)))
    smooth = member[r0:r1, c0:c1] & (step[:r1 - r0, :c1 - c0] < MAX_DEPTH_STEP_M)
    return cv2.distanceTransform(smooth.astype(np.uint8), cv2.DIST_L2, 3)


def _evaluate(depth, K, cam_pose, d, Kc, member, position, pixel, offset, bin_geometry,
              params: SuctionParams, n_cluster_px: int) -> SuctionPoint:
    """The suction point at `position` (pixel (row, col) of the crop `d` at `offset`): the local
    plane fit, the approach, whether anything stands in the cup's way, and the quality."""
    pr, pc = int(pixel[0]), int(pixel[1])
    # The local fit uses every pixel under the cup, not the subsampled grid, which leaves too
    # few rows on a thin sliver of visible surface.
    half = int(np.ceil(params.cup_radius_m * Kc[0, 0] / max(float(d[pr, pc]) - params.cup_radius_m,
                                                            1e-3))) + 1
    local, _ = _window_points(d, Kc, cam_pose, member, (pr, pc), half)
    local = local[np.linalg.norm(local - position, axis=1) <= params.cup_radius_m]
    normal, rms = _plane_fit(local, towards=cam_pose[:3, 3] - position)

    down = np.array([0.0, 0.0, -1.0])
    approach = approach_direction(normal, params.max_tilt_deg, params.steep_approach)
    too_steep = _misalign_deg(approach, normal) > params.seal_max_tilt_deg
    if (params.steep_approach == "cone" and too_steep
            and params.steep_max_tilt_deg > params.max_tilt_deg):
        # Too steep for the usual cone's edge to seal: a leaning book, a box on its side. The
        # tool tilts further, as little as sealing needs (within a margin), up to its limit.
        tilt = np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0)))
        wider = tilt - (params.seal_max_tilt_deg - STEEP_MARGIN_DEG)
        approach = approach_direction(normal, min(wider, params.steep_max_tilt_deg))
    if bin_geometry is not None and not _approach_clear(position, approach, bin_geometry, params):
        approach = down
    full_px = (pr + int(offset[0]), pc + int(offset[1]))
    obstructed = _obstructed(depth, K, cam_pose, position, approach, full_px, params)
    lip_on = _lip_on(d, Kc, cam_pose, member, position, normal, params)

    # Quality: the cup seals best on a flat, level surface that fills its whole lip, and not at
    # all when it meets the surface more obliquely than its lip allows, or when something stands
    # in its way. A full disc of radius r on a surface tilted by θ shows
    # π r² cos θ / (pixel size)² pixels.
    pixel_m = float(d[pr, pc]) / float(Kc[0, 0])
    expected = np.pi * params.cup_radius_m**2 * max(normal[2], 0.2) / pixel_m**2
    fill = float(min(1.0, len(local) / expected))
    misalign = _misalign_deg(approach, normal)
    # A plane that fills the cup's disc, met well within the lip's tilt, is where the cup first
    # touches, and its lip lies on it: the full check is for ridges, edges and curved tops (on
    # the 1,405 places searched for 550 oracle picks, it never judged such a plane otherwise).
    on_plane = (rms <= FLAT_PATCH_RMS_M and fill >= FLAT_PATCH_FILL
                and misalign <= params.seal_max_tilt_deg - STEEP_MARGIN_DEG)
    seals = misalign <= params.seal_max_tilt_deg and not obstructed and lip_on
    touch_seals = None  # the costliest test, made only of a place that passes the others
    if seals:
        touch_seals = on_plane or first_touch_seals(d, Kc, cam_pose, member, position, approach,
                                                    (pr, pc), params)
        seals = touch_seals
    quality = float(seals * max(normal[2], 0.0) * np.exp(-rms / FLATNESS_SCALE_M) * fill)
    return SuctionPoint(position=np.asarray(position, float), normal=normal, approach=approach,
                        pixel=full_px, quality=quality, flatness_rms_m=rms, cup_fill=fill,
                        n_points=n_cluster_px, obstructed=obstructed, lip_on=lip_on,
                        touch_seals=touch_seals, cup=params.cup)


def _misalign_deg(approach: np.ndarray, normal: np.ndarray) -> float:
    """Angle between the cup's axis coming in along `approach` and the surface's normal."""
    return float(np.degrees(np.arccos(np.clip(-approach @ normal, -1.0, 1.0))))


def _lip_on(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, member: np.ndarray,
            position: np.ndarray, normal: np.ndarray, params: SuctionParams) -> bool:
    """Whether a circle of the lip's radius about `position`, in the plane fitted there, lies
    on the object's seen surface all round: each probe point projects into the object's pixels
    (`member`, of the image `depth` with intrinsics K) and the depth seen there is within the
    lip's compliance of the probe's. A lip over an edge or off a small or tightly curved
    surface leaks, and the cup does not seal."""
    probes = _circle(position, normal, params.lip_radius_m, params.lip_probes)
    rows, cols, _ = _pixels_of(probes, K, cam_pose)
    h, w = member.shape
    if np.any((rows < 1) | (rows >= h - 1) | (cols < 1) | (cols >= w - 1)):
        return False
    if not member[rows, cols].all():
        return False
    # The probe's distance to the surface seen along its ray: its offset from the observed point
    # there, along the surface's normal at that point (from the neighbouring pixels).
    offsets = np.array([(0, 0), (0, 1), (0, -1), (1, 0), (-1, 0)])
    r = (rows[None, :] + offsets[:, :1]).ravel()
    c = (cols[None, :] + offsets[:, 1:]).ravel()
    here, right, left, down, up = backproject_pixels(depth, K, cam_pose, r, c).reshape(5, -1, 3)
    n_seen = _cross(right - left, down - up)
    n_seen /= np.maximum(np.linalg.norm(n_seen, axis=1, keepdims=True), 1e-12)
    gap = np.abs(np.sum((probes - here) * n_seen, axis=1))
    return bool(np.all(gap <= params.lip_gap_m))


def first_touch_seals(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                      member: np.ndarray, position: np.ndarray, approach: np.ndarray,
                      pixel: tuple[int, int], params: SuctionParams) -> bool:
    """Whether the cup, coming down `approach` onto `position` (at `pixel` of the image `depth`
    with intrinsics K), seals where it first touches the object's seen surface (`member`).

    The cup's face is a rigid disc, and it stops where it first meets the surface: on a ridge
    between two faces, on an edge, or on the crest of a curved top, that is not where its axis
    meets the surface, and the lip may hang in the air beyond. Of the seen points the face then
    touches (within TOUCH_DEPTH_M of the first, along the axis), the one nearest the axis whose
    face is within the seal's tilt of the axis holds the lip: a circle of the lip's radius about
    the axis, in that face's plane, must lie within the lip's compliance of the seen surface all
    round. On a ridge the face touches nothing but the ridge line, whose points lie on two faces
    at once, both too steep or with half the circle off the surface. On a curved top the face
    rests where the surface is square with the axis, which may lie off it."""
    axis = -np.asarray(approach, float)
    r, c = int(pixel[0]), int(pixel[1])
    reach = params.cup_radius_m + params.lip_gap_m
    half = int(np.ceil(reach * K[0, 0] / max(float(depth[r, c]) - reach, 1e-3))) + 1
    # every other pixel (1.3 mm apart at 0.7 m from this camera): dense enough to find the touch
    pts, _ = _window_points(depth, K, cam_pose, member, (r, c), half, step=2)
    rel = pts - position
    along = rel @ axis
    radial = np.linalg.norm(rel - along[:, None] * axis, axis=1)
    under = radial <= params.cup_radius_m
    if not under.any():
        return False
    touching = np.flatnonzero(under & (along >= along[under].max() - TOUCH_DEPTH_M))
    cos_max = np.cos(np.radians(params.seal_max_tilt_deg))
    for k in touching[np.argsort(radial[touching])][:TOUCH_POINTS]:
        face = pts[np.linalg.norm(pts - pts[k], axis=1) <= TOUCH_FACE_RADIUS_M]
        if len(face) < 3:
            continue
        normal, _ = _plane_fit(face, towards=axis)
        if normal @ axis < cos_max:
            continue  # too steep for the lip where it touches: the next touching point
        if (normal @ axis < np.cos(np.radians(TOUCH_ALIGNED_DEG))
                and _plane_fit(pts[under], axis)[1] > CURVED_RMS_M):
            # A curved top (a bottle on its side) meets the rigid face where it is square with
            # the axis, not at the touching point nearest it: the lip's circle lies in the
            # face's own plane, at the height of the first touch.
            k, normal = int(np.flatnonzero(under)[np.argmax(along[under])]), axis
        # the lip's circle about the axis, in this face's plane
        centre = position + axis * float((pts[k] - position) @ normal) / float(axis @ normal)
        probes = _circle(centre, normal, params.touch_lip_radius_m, params.lip_probes)
        gaps = _gap_to_surface(depth, K, cam_pose, member, probes, params.lip_gap_m)
        return bool(np.all(gaps <= params.lip_gap_m))
    return False


def seals_off_centre(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                     member: np.ndarray, sp: SuctionPoint, params: SuctionParams,
                     offset_m: float) -> bool:
    """Whether the cup, coming down its approach `offset_m` to either side of the suction point
    along the two directions across it, still seals where it first touches (`first_touch_seals`):
    the seal survives a cup that lands where the camera's calibration did not put it."""
    axis = -np.asarray(sp.approach, float)
    across = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    across /= np.linalg.norm(across)
    for e in (across, np.cross(axis, across)):
        for sign in (1.0, -1.0):
            position = sp.position + sign * offset_m * e
            seen = project_point(position, K, cam_pose)
            if seen is None or not first_touch_seals(depth, K, cam_pose, member, position,
                                                     sp.approach, seen[0], params):
                return False
    return True


def _pixels_of(points: np.ndarray, K: np.ndarray, cam_pose: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, depths in m) of the pixels world points (N×3) fall on: `project_point` for
    many points, in front of the camera."""
    cam = (points - cam_pose[:3, 3]) @ cam_pose[:3, :3]  # world -> camera: Rᵀ (p - t)
    rows = np.round(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(int)
    cols = np.round(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(int)
    return rows, cols, cam[:, 2]


def _circle(centre: np.ndarray, normal: np.ndarray, radius_m: float, n: int) -> np.ndarray:
    """n points (n×3) evenly round a circle about `centre`, in the plane of that normal."""
    normal = np.asarray(normal, float)
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _cross(normal, ref)
    u /= np.linalg.norm(u)
    v = _cross(normal, u)
    angles = 2.0 * np.pi * np.arange(n) / n
    return centre + radius_m * (np.outer(np.cos(angles), u) + np.outer(np.sin(angles), v))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross of 3-vectors (or of N×3 rows), without its overhead on small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _clear_from_above(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, points: np.ndarray,
                      pixels: np.ndarray, params: SuctionParams, pool: int = 2) -> np.ndarray:
    """For many candidate points at once, whether no surface within the cup's radius + margin
    rises above them by more than the tolerance, for a straight-down approach: a height map of
    the surroundings, max-pooled by `pool` pixels (which only widens the check) and dilated by
    the radius, read on every other pixel. The exact check (`_obstructed`) still judges the
    point finally chosen."""
    if len(points) == 0:
        return np.zeros(0, bool)
    radius = params.cup_radius_m + params.obstacle_margin_m
    z_near = float(np.min(depth[pixels[:, 0], pixels[:, 1]])) - params.obstacle_height_m
    r_px = int(np.ceil(radius * K[0, 0] / max(z_near, 0.05)))
    r0, c0 = np.maximum(pixels.min(axis=0) - r_px - pool, 0)
    r1, c1 = np.minimum(pixels.max(axis=0) + r_px + pool + 1, depth.shape)
    win = depth[r0:r1:2, c0:c1:2].astype(np.float64)  # every other pixel: gaps of 2 mm at most
    u = (np.arange(c0, c1, 2) - K[0, 2]) / K[0, 0]
    v = (np.arange(r0, r1, 2) - K[1, 2]) / K[1, 1]
    R = cam_pose[2, :3]  # world z of a camera ray (u, v, 1) scaled by the depth
    height = cam_pose[2, 3] + win * (R[0] * u[None, :] + R[1] * v[:, None] + R[2])
    height[~np.isfinite(height)] = -np.inf
    h, w = height.shape
    hp, wp = -(-h // pool), -(-w // pool)
    padded = np.full((hp * pool, wp * pool), -np.inf)
    padded[:h, :w] = height
    coarse = padded.reshape(hp, pool, wp, pool).max(axis=(1, 3)).astype(np.float32)
    k = 2 * int(np.ceil(r_px / (2 * pool))) + 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    top = cv2.dilate(coarse, disc, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    rr, cc = (pixels[:, 0] - r0) // (2 * pool), (pixels[:, 1] - c0) // (2 * pool)
    return top[rr, cc] <= points[:, 2] + params.obstacle_tolerance_m


def _obstructed(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, position: np.ndarray,
                approach: np.ndarray, pixel: tuple[int, int], params: SuctionParams) -> bool:
    """Whether any surface of the depth image (of whatever object) rises more than
    `obstacle_tolerance_m` above the suction point inside the cylinder the cup sweeps on its way
    in: radius cup + margin around the approach axis, up to `obstacle_height_m` above the point."""
    radius = params.cup_radius_m + params.obstacle_margin_m
    axis = -np.asarray(approach, float)  # from the surface back along the tool
    # The cylinder's footprint in the image: its radius, plus how far its upper end leans out.
    lean = params.obstacle_height_m * float(np.linalg.norm(axis[:2]))
    r, c = pixel
    half = int(np.ceil((radius + lean) * K[0, 0] / max(float(depth[r, c]) - params.obstacle_height_m,
                                                       0.05)))
    r0, r1 = max(r - half, 0), min(r + half + 1, depth.shape[0])
    c0, c1 = max(c - half, 0), min(c + half + 1, depth.shape[1])
    # every other pixel is dense enough for a 5 mm margin; each one's offset from the suction
    # point, in the world, as (camera ray · depth) rotated into the world, minus the point
    z = depth[r0:r1:2, c0:c1:2].astype(np.float64)
    z[~np.isfinite(z)] = np.nan  # no depth seen: compares False below
    x = ((np.arange(c0, c1, 2) - K[0, 2]) / K[0, 0])[None, :] * z
    y = ((np.arange(r0, r1, 2) - K[1, 2]) / K[1, 1])[:, None] * z
    R, t = cam_pose[:3, :3], cam_pose[:3, 3] - position
    v = [R[k, 0] * x + R[k, 1] * y + R[k, 2] * z + t[k] for k in range(3)]
    along = v[0] * axis[0] + v[1] * axis[1] + v[2] * axis[2]
    radial2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] - along * along
    hit = ((radial2 <= radius * radius) & (along > params.obstacle_tolerance_m)
           & (along < params.obstacle_height_m))
    return bool(hit.any())


def approach_direction(normal: np.ndarray, max_tilt_deg: float, steep: str = "cone") -> np.ndarray:
    """The direction the cup travels onto a surface of this normal: along the normal when the
    surface is within `max_tilt_deg` of level. On a steeper one, `"top_down"` goes straight down
    (the rule as first stated), `"cone"` goes along the edge of the cone of allowed approaches
    nearest to the normal, which leaves the cup `tilt − max_tilt_deg` off the surface instead of
    the whole tilt: a lip that seals up to 20° off then still holds surfaces up to 50°."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    tilt = np.arccos(np.clip(n[2], -1.0, 1.0))
    if tilt <= np.radians(max_tilt_deg):
        return -n
    down = np.array([0.0, 0.0, -1.0])
    if steep == "top_down":
        return down
    if steep != "cone":
        raise ValueError(f"unknown steep approach {steep!r}; valid: cone, top_down")
    horizontal = np.array([n[0], n[1], 0.0])
    horizontal /= np.linalg.norm(horizontal)
    a = np.radians(max_tilt_deg)  # the approach is -(cos a · z + sin a · horizontal)
    return -(np.cos(a) * np.array([0.0, 0.0, 1.0]) + np.sin(a) * horizontal)


def approach_variants(sp: SuctionPoint, seal_max_tilt_deg: float = SEAL_MAX_TILT_DEG,
                      margin_deg: float = 5.0) -> list[np.ndarray]:
    """Approaches to try at a suction point, the chosen one first: then the least tilted one
    that still meets the surface within the lip's limit (less `margin_deg`), in the vertical
    plane of the normal; a tilted approach the arm cannot plan may be planned less tilted."""
    out = [np.asarray(sp.approach, float)]
    tilt = np.radians(sp.tilt_deg)
    least = max(0.0, tilt - np.radians(seal_max_tilt_deg - margin_deg))
    horizontal = np.array([sp.normal[0], sp.normal[1], 0.0])
    norm = np.linalg.norm(horizontal)
    h = horizontal / norm if norm > 1e-9 else np.zeros(3)
    alt = -(np.cos(least) * np.array([0.0, 0.0, 1.0]) + np.sin(least) * h)
    if np.degrees(np.arccos(np.clip(alt @ out[0], -1.0, 1.0))) > 3.0:
        out.append(alt)
    return out


def crop_intrinsics(K: np.ndarray, r0: int, c0: int) -> np.ndarray:
    """Intrinsics of the image cropped at row r0, column c0 (the principal point moves)."""
    Kc = np.array(K, dtype=float)
    Kc[0, 2] -= c0
    Kc[1, 2] -= r0
    return Kc


def _window_points(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, mask: np.ndarray,
                   pixel: tuple[int, int], half: int, step: int = 1
                   ) -> tuple[np.ndarray, np.ndarray]:
    """World points and (row, col) pixels of the mask in the (2·half + 1)² window at `pixel`
    (on every `step`-th row and column)."""
    r, c = int(pixel[0]), int(pixel[1])
    r0, c0 = max(r - half, 0), max(c - half, 0)
    px = np.argwhere(mask[r0:r + half + 1:step, c0:c + half + 1:step]) * step + [r0, c0]
    return backproject_pixels(depth, K, cam_pose, px[:, 0], px[:, 1]), px


def _gap_to_surface(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, mask: np.ndarray,
                    points: np.ndarray, reach_m: float) -> np.ndarray:
    """Distance (m) from each world point to the nearest seen point of the mask, searched among
    the pixels around the point's own pixel that a surface within `reach_m` can project to;
    inf where the mask has none there."""
    rows, cols, z = _pixels_of(points, K, cam_pose)
    w = int(np.ceil(reach_m * K[0, 0] / max(float(z.min()) - reach_m, 1e-3)))
    dr, dc = np.mgrid[-w:w + 1, -w:w + 1].reshape(2, 1, -1)
    rr, cc = rows[:, None] + dr, cols[:, None] + dc
    h, wd = mask.shape
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < wd)
    rr, cc = np.where(inside, rr, 0), np.where(inside, cc, 0)
    seen = inside & mask[rr, cc]
    k, j = np.nonzero(seen)  # probe, pixel of its window: only seen pixels have a depth
    near = backproject_pixels(depth, K, cam_pose, rr[k, j], cc[k, j])
    d2 = np.full(seen.shape, np.inf)
    d2[k, j] = ((near - points[k]) ** 2).sum(axis=-1)
    return np.sqrt(d2.min(axis=1))


def _plane_fit(points: np.ndarray, towards: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit normal of the least-squares plane through `points`, turned to face `towards`, and
    the RMS distance of the points from that plane. Vertical for fewer than three points."""
    if len(points) < 3:
        return np.array([0.0, 0.0, 1.0]), 0.0
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, cov = cloud.compute_mean_and_covariance()
    eigval, eigvec = np.linalg.eigh(cov)  # ascending: the first axis is the plane's normal
    normal = eigvec[:, 0]
    if normal @ towards < 0:
        normal = -normal
    return normal / np.linalg.norm(normal), float(np.sqrt(max(eigval[0], 0.0)))


def _approach_clear(position: np.ndarray, approach: np.ndarray, bin_geometry: BinGeometry,
                    params: SuctionParams) -> bool:
    """Whether the cup, coming down `approach` onto `position`, stays inside the bin's walls on
    its way from the rim's height."""
    if approach[2] > -1e-6:
        return False
    rise = max(bin_geometry.rim_z - position[2], 0.0)
    entry = position - approach * (rise / -approach[2])  # where the cup's axis crosses the rim
    clear = params.cup_radius_m + params.wall_margin_m
    return bool(bin_geometry.clearance_xy(entry[:2])[0] >= clear)
