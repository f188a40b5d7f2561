"""Amodal completion from the objects' known shapes, after the network.

The network draws an object's visible region well (visible SQ near 88) and its occluded region
badly (occluded SQ near 29): a thin strip along a contact scores 0 unless drawn nearly pixel for
pixel, and the image shows no edge where an occluded region ends under another object
(docs/RESULTS.md, the bounds). But each of the 40 objects is a known rigid shape (the catalog's
primitives), and the depth image shows where its visible surface lies. So the object's model is
fitted to the visible depth points (ICP, point to plane, from 72 starting orientations, 18 for
a plain box), the fit the image contradicts least is kept, and the model is rendered into the
camera:

- where the camera sees its surface (the seen depth within DEPTH_TOLERANCE_M of the model's) the
  object is visible, which adds what the network's visible mask missed;
- where something lies in front of it, the object is occluded.

A fit is contradicted where the camera sees farther than the model's surface (the model would be
in view there) and where the network's visible mask lies off the model. Instances whose visible
mask is too small to fit keep the network's masks.

Beyond the paper, which draws both regions with the network alone. It uses the catalog's
geometry (what a picking cell knows of its objects), never the simulator's state.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from perception.data import OCCLUDED, VISIBLE
from scenes.assets import part_mesh
from scenes.catalog import by_id
from scenes.observation import backproject_pixels

MIN_VISIBLE_PX = 100  # visible pixels below which an instance keeps the network's masks
COARSE_POINTS = 300  # visible points of the ICP from every start (1000: the same mean occluded
# IoU with the true visible masks, 0.68 on 31 instances, in 2.3 times the time; validation mPQ
# 52.6 against 53.2)...
FINE_POINTS = 1000  # ...and of the fine ICP of the best starts
REFINED_STARTS = 6  # coarse fits refined, and judged against the image
# ICP pairs points this close: wide first, as a start puts the seen surface's centroid at the
# object's centre, half its thickness away (2.25 cm for the binder); then coarse, then fine
WIDE_CORRESPONDENCE_M = 0.05  # (without it: 0.57 against 0.74 mean occluded IoU, 14 instances
# of 3 validation frames, their true visible masks)
COARSE_CORRESPONDENCE_M = 0.02
FINE_CORRESPONDENCE_M = 0.005
COARSE_ITERATIONS, FINE_ITERATIONS = 15, 20
SURFACE_SPACING_M = 0.003  # points sampled on the model's surface for ICP, about this far apart:
# closer than the fine correspondence distance (3000 points on any object left the binder's
# 8 mm apart, and its fits at a fitness of 0.2)
START_YAWS_DEG = (0.0, 30.0, 60.0)  # with the 24 turns of a cube: 72 starting orientations
DEPTH_TOLERANCE_M = 0.004  # a pixel seen this near the model's surface lies on it
SEEN_BEHIND_M = 0.01  # the camera seeing this far behind the model's surface contradicts it
BOX_MARGIN_PX = 2  # around the projected model, the pixels rendered


@dataclass(frozen=True)
class ObjectModel:
    """An object's triangle mesh in its own frame (m), and points sampled on it with normals."""

    vertices: np.ndarray  # V x 3
    triangles: np.ndarray  # T x 3 int
    surface: o3d.geometry.PointCloud
    # one box centred on the object's frame and aligned with it: the half turns about its axes
    # map it onto itself, so a quarter of the starting orientations give every distinct fit
    box_symmetric: bool = False


@functools.lru_cache(maxsize=None)
def object_model(label: int) -> ObjectModel:
    """The catalog's object `label` (1..40) as one mesh: its primitives merged."""
    parts = by_id(label).parts
    vertices, triangles, base = [], [], 0
    for part in parts:
        v, _, t = part_mesh(part)
        vertices.append(v)
        triangles.append(t + base)
        base += len(v)
    v, t = np.concatenate(vertices).astype(np.float64), np.concatenate(triangles).astype(np.int32)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))
    mesh.compute_triangle_normals()
    # Poisson-disk sampling would be more even; uniform sampling with a fixed seed is enough
    # for ICP and keeps the model the same from run to run.
    o3d.utility.random.seed(0)
    n = max(int(mesh.get_surface_area() / SURFACE_SPACING_M ** 2), 500)
    surface = mesh.sample_points_uniformly(n, use_triangle_normal=True)
    symmetric = (len(parts) == 1 and parts[0].kind == "box" and not any(parts[0].offset)
                 and not any(parts[0].rpy))
    return ObjectModel(v, t, surface, symmetric)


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


def render_depth(model: ObjectModel, pose: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                 box: tuple[int, int, int, int]) -> np.ndarray:
    """The camera's depth (m, along its axis) of the model at `pose` (world from object) over
    the pixels box (row0, row1, col0, col1); inf where the model is not in view."""
    r0, r1, c0, c1 = box
    world = model.vertices @ pose[:3, :3].T + pose[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(world.astype(np.float32)),
                        o3d.core.Tensor(model.triangles.astype(np.uint32)))
    rows, cols = np.mgrid[r0:r1, c0:c1]
    # a ray per pixel, of unit length along the camera's axis: its hit distance is the depth
    rays_cam = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1],
                         np.ones(rows.shape)], axis=-1)
    rays = rays_cam @ cam_pose[:3, :3].T
    origins = np.broadcast_to(cam_pose[:3, 3], rays.shape)
    hits = scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, rays], -1)
                                           .astype(np.float32)))
    return hits["t_hit"].numpy()


def _projected_box(model: ObjectModel, pose: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                   shape: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """The pixel box the model at `pose` projects into, or None when it is not in front of the
    camera and in the image."""
    world = model.vertices @ pose[:3, :3].T + pose[:3, 3]
    cam = (world - cam_pose[:3, 3]) @ cam_pose[:3, :3]
    if np.any(cam[:, 2] <= 1e-3):
        return None
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
    r0, r1 = max(int(v.min()) - BOX_MARGIN_PX, 0), min(int(v.max()) + BOX_MARGIN_PX + 1, shape[0])
    c0, c1 = max(int(u.min()) - BOX_MARGIN_PX, 0), min(int(u.max()) + BOX_MARGIN_PX + 1, shape[1])
    return (r0, r1, c0, c1) if r1 > r0 and c1 > c0 else None


@dataclass(frozen=True)
class Fit:
    """An object model placed in the world to match an instance's visible depth points."""

    pose: np.ndarray  # 4 x 4, world from object
    fitness: float  # fraction of the visible points within FINE_CORRESPONDENCE_M of the model
    rmse_m: float  # of those points
    contradicted_px: int  # pixels where the camera sees farther than the model's surface
    missed_px: int  # visible pixels off the model's silhouette
    box: tuple[int, int, int, int]  # pixels rendered (row0, row1, col0, col1)
    depth: np.ndarray  # the model's depth over the box (inf off its silhouette)


def _evenly(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over range(n) (all of them when k >= n)."""
    return np.arange(n) if k >= n else np.linspace(0, n - 1, k).round().astype(int)


def fit_object(label: int, visible: np.ndarray, depth: np.ndarray, K: np.ndarray,
               cam_pose: np.ndarray) -> Fit | None:
    """The pose of object `label` that fits the depth points of its `visible` mask and that the
    image contradicts least; None when the mask is too small to fit."""
    model = object_model(label)
    rows, cols = np.nonzero(visible)
    if len(rows) < MIN_VISIBLE_PX:
        return None
    pick = _evenly(len(rows), FINE_POINTS)
    points = backproject_pixels(depth, K, cam_pose, rows[pick], cols[pick])
    points = points[np.isfinite(points).all(axis=1)]
    fine = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    coarse = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        points[_evenly(len(points), COARSE_POINTS)]))
    centre = points.mean(axis=0)
    reg = o3d.pipelines.registration
    to_plane = reg.TransformationEstimationPointToPlane()
    starts = []
    for rotation in start_rotations(model.box_symmetric):
        # ICP moves the seen points onto the model: the transform is object from world
        init = np.eye(4)
        init[:3, :3], init[:3, 3] = rotation, -rotation @ centre
        r = reg.registration_icp(coarse, model.surface, WIDE_CORRESPONDENCE_M, init, to_plane,
                                 reg.ICPConvergenceCriteria(max_iteration=COARSE_ITERATIONS))
        r = reg.registration_icp(coarse, model.surface, COARSE_CORRESPONDENCE_M, r.transformation,
                                 to_plane,
                                 reg.ICPConvergenceCriteria(max_iteration=COARSE_ITERATIONS))
        starts.append((-round(r.fitness, 2), r.inlier_rmse, len(starts), r.transformation))
    starts.sort(key=lambda s: s[:3])
    best = None
    for *_, transform in starts[:REFINED_STARTS]:
        r = reg.registration_icp(fine, model.surface, FINE_CORRESPONDENCE_M, transform, to_plane,
                                 reg.ICPConvergenceCriteria(max_iteration=FINE_ITERATIONS))
        pose = np.linalg.inv(np.asarray(r.transformation))
        box = _projected_box(model, pose, K, cam_pose, depth.shape)
        if box is None:
            continue
        r0, r1, c0, c1 = box
        z = render_depth(model, pose, K, cam_pose, box)
        on = np.isfinite(z)
        contradicted = int(np.count_nonzero(on & (depth[r0:r1, c0:c1] > z + SEEN_BEHIND_M)))
        missed = int(np.count_nonzero(visible)) - int(np.count_nonzero(visible[r0:r1, c0:c1] & on))
        fit = Fit(pose, float(r.fitness), float(r.inlier_rmse), contradicted, missed, box, z)
        if best is None or _against(fit) < _against(best):
            best = fit
    return best


def _against(fit: Fit) -> int:
    """How many pixels of the image speak against a fit."""
    return fit.contradicted_px + fit.missed_px


def complete_mask(mask: np.ndarray, label: int, depth: np.ndarray, K: np.ndarray,
                  cam_pose: np.ndarray) -> np.ndarray:
    """One instance's H x W 0/1/2 mask completed from its fitted model: visible where the
    network drew it or where the camera sees the model's surface, occluded where something lies
    in front of the model. The mask itself when no model can be fitted."""
    visible = mask == VISIBLE
    fit = fit_object(label, visible, depth, K, cam_pose)
    if fit is None:
        return mask
    r0, r1, c0, c1 = fit.box
    seen, z = depth[r0:r1, c0:c1], fit.depth
    on = np.isfinite(z)
    visible = visible.copy()
    visible[r0:r1, c0:c1] |= on & (np.abs(seen - z) <= DEPTH_TOLERANCE_M)
    out = np.zeros_like(mask)
    out[r0:r1, c0:c1][on & (seen < z - DEPTH_TOLERANCE_M)] = OCCLUDED
    out[visible] = VISIBLE
    return out


def complete_masks(masks: np.ndarray, labels, depth: np.ndarray, K: np.ndarray,
                   cam_pose: np.ndarray) -> np.ndarray:
    """`complete_mask` of each of N instances (masks N x H x W 0/1/2, labels N)."""
    return np.stack([complete_mask(m, int(lab), depth, K, cam_pose)
                     for m, lab in zip(masks, labels)]) if len(masks) else masks.copy()
