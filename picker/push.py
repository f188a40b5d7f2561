"""Where to push an object the cup cannot seal on, so that it falls over onto a face it can.

An object stood on edge or leaning steeply (a soap bar on its side, a book against a wall) shows
the camera no surface the cup can seal on: its top is too narrow for the lip and its broad faces
too steep. Pushed sideways near its top, across its thin side, it topples onto a broad face. The
push is planned from the depth image and the object's visible mask only, for objects at least
`min_height_m` tall:

- the object's top: its highest seen points (within `TOP_BAND_M` of the highest);
- the directions tried: across the footprint's thin side first (its minor axis, from the
  visible points' horizontal spread), each way, then along it; each way first the one with more
  room to the bin's walls;
- the stroke starts behind the top, far enough for the cup to clear it, `below_top_m` under the
  top, where the depth image shows nothing within the cup's radius above the stroke's height,
  and runs `beyond_m` past the top's middle; both ends keep the cup clear of the walls. Where a
  wall is too near (a top leaning against it), the stroke's line is shifted sideways, up to the
  cup's radius less `TOP_OVERLAP_M`, so that the cup still meets the top; but not for a stroke
  above the rim (`BELOW_RIM_M`): in trials, a toothbrush pack leaning on a wall, pushed along it
  7 cm above the rim, fell out of the bin.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from picker.suction_point import BinGeometry, CUP_RADIUS_M
from scenes.observation import backproject_pixels

TOP_BAND_M = 0.01  # seen points this close below the highest are the object's top
MIN_HEIGHT_M = 0.04  # objects lower than this above the bin's floor are not pushed over
BELOW_TOP_M = 0.006  # the stroke's height under the top: near it, for the longest lever
MIN_STROKE_Z_M = 0.02  # the stroke's lowest height above the floor (the cup's rim off it)
BELOW_RIM_M = 0.01  # only strokes at least this far below the bin's rim are shifted sideways
BEHIND_MARGIN_M = 0.01  # gap between the cup and the top's edge where the stroke starts
BEYOND_M = 0.04  # how far past the top's middle the stroke runs
FREE_MARGIN_M = 0.01  # around the cup, what the depth image shows must lie below the stroke...
FREE_BELOW_M = 0.01  # ...by this much, where the cup goes down
SCENE_STRIDE_PX = 2  # the scene's point cloud is read on every other pixel
TOP_OVERLAP_M = 0.005  # a stroke shifted sideways still meets the top this far inside the cup...
MIN_TOP_MET = 10  # ...at this many of the top's seen points at least
PRESS_M = 0.004  # a drag's stroke runs this far under the top's seen height: the cup presses on it
DRAG_M = 0.05  # a drag's length: past the point where a standing object tips over...
MIN_DRAG_M = 0.025  # ...or, where a wall ahead is nearer, at least this (a 2 cm top tips)
WALL_BAND_M = 0.003  # points this near the walls (or beyond) are the walls'
OFFSET_STEP_M = 0.0025  # the drag's start is sought away from the wall in steps of this


@dataclass(frozen=True)
class PushParams:
    cup_radius_m: float = CUP_RADIUS_M
    wall_margin_m: float = 0.005
    min_height_m: float = MIN_HEIGHT_M
    below_top_m: float = BELOW_TOP_M
    beyond_m: float = BEYOND_M
    press_m: float = PRESS_M
    drag_m: float = DRAG_M


@dataclass(frozen=True)
class Push:
    start: np.ndarray  # (3,) world, m: the cup's tip where the stroke begins
    end: np.ndarray  # (3,) where it ends, at the same height
    direction: np.ndarray  # (3,) horizontal unit vector of the stroke
    top: np.ndarray  # (3,) middle of the object's seen top
    height_m: float  # of the top above the bin's floor
    press: bool = False  # a drag (`plan_drag`): the cup presses on the top and pulls it along

    @property
    def kind(self) -> str:
        return "drag" if self.press else "push"


def _directions(xy: np.ndarray, centre: np.ndarray, bin_geometry: BinGeometry) -> list[np.ndarray]:
    """Horizontal unit vectors to push along: the footprint's minor axis both ways, then its
    major axis both ways; of each pair, first the way with more room to the walls."""
    spread = np.cov((xy - xy.mean(axis=0)).T) if len(xy) > 2 else np.eye(2)
    _, axes = np.linalg.eigh(spread)  # ascending: minor axis first
    lo, hi = np.asarray(bin_geometry.lo_xy), np.asarray(bin_geometry.hi_xy)

    def room(d: np.ndarray) -> float:
        with np.errstate(divide="ignore"):
            t = np.where(d > 0, (hi - centre) / d, np.where(d < 0, (lo - centre) / d, np.inf))
        return float(t.min())

    out = []
    for k in (0, 1):
        pair = [axes[:, k], -axes[:, k]]
        out += sorted(pair, key=lambda d: -room(d))
    return out


@dataclass(frozen=True)
class _Top:
    """What a push is planned from: the object's seen points and its top."""

    points: np.ndarray  # (N, 3) world points of the visible mask
    top: np.ndarray  # (M, 3) those within TOP_BAND_M of the highest
    centre: np.ndarray  # (2,) the top's middle
    z_top: float
    height_m: float  # of the top above the bin's floor


def _seen_top(visible: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
              bin_geometry: BinGeometry, params: PushParams) -> _Top | None:
    """The object's top, or None when too little of it is seen or it is too low to topple."""
    rows, cols = np.nonzero(np.asarray(visible, bool))
    ok = np.isfinite(depth[rows, cols]) & (depth[rows, cols] > 0)
    if np.count_nonzero(ok) < 10:
        return None
    pts = backproject_pixels(depth, K, cam_pose, rows[ok], cols[ok])
    z_top = float(pts[:, 2].max())
    height = z_top - bin_geometry.floor_z
    if height < params.min_height_m:
        return None
    top_pts = pts[pts[:, 2] >= z_top - TOP_BAND_M]
    return _Top(pts, top_pts, top_pts[:, :2].mean(axis=0), z_top, height)


def _scene_points(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                  exclude: np.ndarray | None = None) -> np.ndarray:
    """The scene's point cloud on every SCENE_STRIDE_PX-th pixel, less the `exclude` mask."""
    grid = np.indices(depth.shape)[:, ::SCENE_STRIDE_PX, ::SCENE_STRIDE_PX].reshape(2, -1)
    if exclude is not None:
        grid = grid[:, ~np.asarray(exclude, bool)[grid[0], grid[1]]]
    scene = backproject_pixels(depth, K, cam_pose, grid[0], grid[1])
    return scene[np.isfinite(scene).all(axis=1)]


def plan_topple(visible: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                bin_geometry: BinGeometry, params: PushParams = PushParams()) -> list[Push]:
    """Pushes that may topple the object seen through `visible`, best first; empty when it is too
    low to topple or no stroke has room."""
    seen = _seen_top(visible, depth, K, cam_pose, bin_geometry, params)
    if seen is None:
        return []
    pts, top_pts, centre, z_top, height = (seen.points, seen.top, seen.centre, seen.z_top,
                                           seen.height_m)
    z_stroke = max(z_top - params.below_top_m, bin_geometry.floor_z + MIN_STROKE_Z_M)
    scene = _scene_points(depth, K, cam_pose)
    reach = params.cup_radius_m + FREE_MARGIN_M
    wall = params.cup_radius_m + params.wall_margin_m
    # A top against a wall leaves no room for the cup on its line: the line may be shifted
    # sideways, away from the wall, as long as the cup still meets the top; not above the rim,
    # where a top pushed along the wall it leans on can be tipped over it.
    max_shift = params.cup_radius_m - TOP_OVERLAP_M
    shifts = ((0.0,) if z_stroke > bin_geometry.rim_z - BELOW_RIM_M else
              (0.0, 0.5 * max_shift, -0.5 * max_shift, max_shift, -max_shift))
    pushes = []
    for d in _directions(pts[:, :2], centre, bin_geometry):
        side = np.array([-d[1], d[0]])
        behind = float(np.max((centre - top_pts[:, :2]) @ d))  # the top's extent behind its middle
        for shift in shifts:
            through = centre + shift * side
            met = np.abs((top_pts[:, :2] - through) @ side) <= max_shift
            if np.count_nonzero(met) < MIN_TOP_MET:
                continue
            start_xy = through - (max(behind, 0.0) + params.cup_radius_m + BEHIND_MARGIN_M) * d
            end_xy = through + params.beyond_m * d
            if bin_geometry.clearance_xy(np.stack([start_xy, end_xy])).min() < wall:
                continue
            near = np.linalg.norm(scene[:, :2] - start_xy, axis=1) <= reach
            if near.any() and scene[near, 2].max() > z_stroke - FREE_BELOW_M:
                continue  # the way down is not free: the object itself, or a neighbour
            pushes.append(Push(start=np.array([*start_xy, z_stroke]),
                               end=np.array([*end_xy, z_stroke]),
                               direction=np.array([d[0], d[1], 0.0]),
                               top=np.array([*centre, z_top]), height_m=height))
            break  # one stroke a direction: the least shifted
    return pushes


def plan_drag(visible: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
              bin_geometry: BinGeometry, params: PushParams = PushParams()) -> list[Push]:
    """Drags that may topple the object seen through `visible` away from what it stands
    against, best first: where a wall leaves no room behind its top for a push, the cup
    presses on the top instead, as near its middle as the walls let the cup come, and strokes
    across the top's thin side, pulling it along by friction: `drag_m` long, or as far as the
    walls ahead allow, at least MIN_DRAG_M. Empty when the object is too low to topple, or no
    stroke has room or a free way."""
    seen = _seen_top(visible, depth, K, cam_pose, bin_geometry, params)
    if seen is None:
        return []
    z = seen.z_top - params.press_m
    if z < bin_geometry.floor_z + MIN_STROKE_Z_M:
        return []
    r, wall = params.cup_radius_m, params.cup_radius_m + params.wall_margin_m
    others = _scene_points(depth, K, cam_pose, exclude=visible)
    # the walls are the motion planner's to keep clear of (wall_margin_m); the free way is
    # checked against what lies inside them
    others = others[bin_geometry.clearance_xy(others[:, :2]) > WALL_BAND_M]
    drags = []
    for d in _directions(seen.top[:, :2], seen.centre, bin_geometry)[:2]:
        ahead = float(np.max((seen.top[:, :2] - seen.centre) @ d))  # the top's extent along d
        # the cup's rim must stay TOP_OVERLAP_M on the top
        offsets = np.arange(0.0, ahead + r - TOP_OVERLAP_M, OFFSET_STEP_M)
        start = next((seen.centre + o * d for o in offsets
                      if bin_geometry.clearance_xy(seen.centre + o * d)[0] >= wall), None)
        if start is None:
            continue
        # as long as the walls let it be, down to MIN_DRAG_M
        lengths = np.arange(params.drag_m, MIN_DRAG_M - 1e-9, -OFFSET_STEP_M)
        end = next((start + n * d for n in lengths
                    if bin_geometry.clearance_xy(start + n * d)[0] >= wall), None)
        if end is None:
            continue
        if _blocked(others, start, end, r + FREE_MARGIN_M, z - FREE_BELOW_M):
            continue
        drags.append(Push(start=np.array([*start, z]), end=np.array([*end, z]),
                          direction=np.array([d[0], d[1], 0.0]),
                          top=np.array([*seen.centre, seen.z_top]), height_m=seen.height_m,
                          press=True))
    return drags


def _blocked(scene: np.ndarray, start: np.ndarray, end: np.ndarray, reach: float,
             z_free: float) -> bool:
    """Does any scene point within `reach` of the horizontal segment start-end rise above
    `z_free`?"""
    seg = end - start
    t = np.clip((scene[:, :2] - start) @ seg / float(seg @ seg), 0.0, 1.0)
    near = np.linalg.norm(scene[:, :2] - (start + t[:, None] * seg), axis=1) <= reach
    return bool(near.any() and scene[near, 2].max() > z_free)
