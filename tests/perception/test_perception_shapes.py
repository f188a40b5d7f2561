"""The catalog's solids in closed form, against brute-force references: open3d's closest points
and ray casts on the same parts' triangle meshes (scenes.assets), and hand-computed cases."""
import numpy as np
import open3d as o3d
import pytest

from perception import shapes
from perception.completion import _rodrigues, _solve_spd, icp, object_model, render_depth
from scenes.assets import CYLINDER_SEGMENTS, part_mesh
from scenes.catalog import Part, by_id

# the mesh's cylinder is the 24-gon inscribed in the true one: it lies within this of it
POLYGON_GAP = 1 - np.cos(np.pi / CYLINDER_SEGMENTS)


def _mesh_scene(label: int) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for part in by_id(label).parts:
        v, _, t = part_mesh(part)
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                            o3d.core.Tensor(t.astype(np.uint32)))
    return scene


def _largest_radius(label: int) -> float:
    return max([p.size[0] for p in by_id(label).parts if p.kind == "cylinder"], default=0.0)


# one box; two boxes; a cylinder; three cylinders; twelve boxes turned; boxes and cylinders
LABELS = (1, 5, 3, 16, 19, 23)


@pytest.mark.parametrize("label", LABELS)
def test_closest_points_are_the_meshs(label):
    parts = shapes.encode(by_id(label).parts)
    corners = shapes.corners(parts)
    rng = np.random.default_rng(label)
    p = rng.uniform(corners.min(0) - 0.03, corners.max(0) + 0.03, (3000, 3))
    q, n, d = shapes.closest_points(parts, p)
    ref = _mesh_scene(label).compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
    d_ref = np.linalg.norm(p - ref["points"].numpy(), axis=1)
    tol = 1e-5 + POLYGON_GAP * _largest_radius(label)
    np.testing.assert_allclose(d, d_ref, atol=tol)
    np.testing.assert_allclose(np.linalg.norm(p - q, axis=1), d, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    # off the surface, the normal lines up with the way to the point (either side)
    off = d > 1e-4
    along = np.abs(np.einsum("ij,ij->i", n[off], p[off] - q[off]))
    np.testing.assert_allclose(along, d[off], rtol=1e-6)


def test_a_box_by_hand():
    parts = shapes.encode((Part("box", (0.2, 0.1, 0.04)),))
    q, n, d = shapes.closest_points(parts, np.array([[0.0, 0.0, 0.05],  # above the top face
                                                     [0.0, 0.0, 0.01],  # inside, nearer the top
                                                     [0.2, 0.1, 0.0]]))  # off an edge
    np.testing.assert_allclose(q, [[0, 0, 0.02], [0, 0, 0.02], [0.1, 0.05, 0.0]])
    np.testing.assert_allclose(n, [[0, 0, 1], [0, 0, 1], [np.sqrt(0.8), np.sqrt(0.2), 0]])
    np.testing.assert_allclose(d, [0.03, 0.01, np.hypot(0.1, 0.05)])


def test_a_cylinder_by_hand():
    parts = shapes.encode((Part("cylinder", (0.05, 0.2)),))  # radius 5 cm, 20 cm long
    q, n, d = shapes.closest_points(parts, np.array([[0.1, 0.0, 0.0],  # beside the side
                                                     [0.0, 0.01, 0.09],  # inside, by a cap
                                                     [0.0, 0.0, 0.0]]))  # on the axis
    np.testing.assert_allclose(q[:2], [[0.05, 0, 0], [0, 0.01, 0.1]], atol=1e-12)
    np.testing.assert_allclose(n[:2], [[1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(d, [0.05, 0.01, 0.05])
    # the ray down the axis from 1 m above meets the top cap at 0.9 m; one beside it misses
    t = shapes.ray_hits(parts, np.array([0.0, 0.0, 1.0]), np.array([[0.0, 0, -1], [0.06, 0, -1]]))
    assert t[0] == pytest.approx(0.9) and np.isinf(t[1])


@pytest.mark.parametrize("label", LABELS)
def test_ray_hits_are_the_meshs(label):
    parts = shapes.encode(by_id(label).parts)
    rng = np.random.default_rng(label)
    origin = np.array([0.1, -0.2, 0.7])
    # rays at points in and around the object's extent, some hitting it and some not
    corners = shapes.corners(parts)
    aims = rng.uniform(corners.min(0) - 0.02, corners.max(0) + 0.02, (4000, 3))
    directions = aims - origin
    t = shapes.ray_hits(parts, origin, directions)
    rays = np.concatenate([np.broadcast_to(origin, directions.shape), directions], 1)
    ref = _mesh_scene(label).cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    both = np.isfinite(t) & np.isfinite(ref)
    # where one of the two misses the other, the ray grazes the 24-gon's gap to the cylinder
    assert np.mean(np.isfinite(t) != np.isfinite(ref)) < (0.01 if _largest_radius(label) else 1e-3)
    assert both.sum() > 1000
    apart = np.abs(t[both] - ref[both]) * np.linalg.norm(directions[both], axis=1)
    if _largest_radius(label) == 0:  # boxes only: the same solids
        assert np.all(apart < 1e-5)
    else:  # the side's hits differ by the 24-gon's gap, more for a slanted ray, and a ray
        # grazing the sliver between the two meets them far apart
        gap = POLYGON_GAP * _largest_radius(label)
        assert np.mean(apart < 1e-5 + 4 * gap) > 0.95 and np.all(apart < 0.01)


def test_the_small_linear_algebra():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 6))
    a, b = m @ m.T + 0.1 * np.eye(6), rng.normal(size=6)
    np.testing.assert_allclose(_solve_spd(a, b), np.linalg.solve(a, b), rtol=1e-9)
    # a quarter turn about z takes x to y; a tiny rotation vector is nearly the identity
    np.testing.assert_allclose(_rodrigues(0.0, 0.0, np.pi / 2) @ [1, 0, 0], [0, 1, 0],
                               atol=1e-12)
    w = np.array([0.3, -0.5, 0.8])
    r = _rodrigues(*w)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(r @ w, w, atol=1e-12)  # the axis stays put
    assert np.arccos((np.trace(r) - 1) / 2) == pytest.approx(np.linalg.norm(w))


def test_icp_finds_a_box_from_a_nearby_start():
    # points on the top and two sides of the 28 x 26 x 4.5 cm binder (three faces: no direction
    # left free), placed in the world by a known pose; ICP from 8 degrees and 1.5 cm off must
    # bring the model back onto them
    label = 1
    model = object_model(label)
    half = np.asarray(by_id(label).parts[0].size) / 2
    rng = np.random.default_rng(1)
    top = np.column_stack([rng.uniform(-half[0], half[0], 300), rng.uniform(-half[1], half[1], 300),
                           np.full(300, half[2])])
    side = np.column_stack([np.full(100, half[0]), rng.uniform(-half[1], half[1], 100),
                            rng.uniform(-half[2], half[2], 100)])
    end = np.column_stack([rng.uniform(-half[0], half[0], 100), np.full(100, -half[1]),
                           rng.uniform(-half[2], half[2], 100)])
    local = np.concatenate([top, side, end])
    truth = _rodrigues(0.1, -0.2, 0.7)  # world from object
    origin = np.array([0.5, 0.1, 0.3])
    world = local @ truth.T + origin
    # ICP's transforms are object from world
    want_r, want_t = truth.T, -truth.T @ origin
    start_r = _rodrigues(0.08, -0.05, 0.1) @ want_r
    start_t = want_t + np.array([0.01, -0.01, 0.005])
    r, t, fitness, rmse = icp(model.parts, world, start_r[None], start_t[None], 0.05, 30)
    np.testing.assert_allclose(r[0], want_r, atol=1e-6)
    np.testing.assert_allclose(t[0], want_t, atol=1e-6)
    assert fitness[0] == 1.0 and rmse[0] < 1e-6


def test_a_box_rendered_straight_down_is_its_top_face():
    # the camera 1 m above the binder's centre, looking down: its top face is 1 m - 2.25 cm away
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cam_pose = np.eye(4)
    cam_pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera z down the world's -z
    cam_pose[:3, 3] = (0, 0, 1.0)
    z = render_depth(object_model(1), np.eye(4), K, cam_pose, (0, 480, 0, 640))
    on = np.isfinite(z)
    np.testing.assert_allclose(z[on], 1.0 - 0.0225)
    # 28 x 26 cm at 0.9775 m and 500 px per unit: about 143 x 133 px
    rows, cols = np.nonzero(on)
    assert np.ptp(cols) + 1 == pytest.approx(0.28 * 500 / 0.9775, abs=1.5)
    assert np.ptp(rows) + 1 == pytest.approx(0.26 * 500 / 0.9775, abs=1.5)
