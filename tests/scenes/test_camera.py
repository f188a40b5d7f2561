"""The camera model against pybullet's own rendering: projection, depth and back-projection."""
import numpy as np
import pybullet as pb
import pytest

from scenes.camera import Camera, depth_from_zbuffer, intrinsics
from scenes.observation import backproject, backproject_pixels, rotation_about
from scenes.cell import Cell


@pytest.fixture()
def client():
    c = pb.connect(pb.DIRECT)
    yield c
    pb.disconnect(c)


def test_intrinsics_by_hand():
    K = intrinsics(640, 480, 90.0)  # f = 240 / tan(45°) = 240
    np.testing.assert_allclose(K, [[240, 0, 319.5], [0, 240, 239.5], [0, 0, 1]], atol=1e-9)


def test_depth_from_zbuffer_endpoints():
    d = depth_from_zbuffer(np.array([0.0, 1.0]), near=0.1, far=2.0)
    np.testing.assert_allclose(d, [0.1, 2.0], rtol=1e-6)


def test_pose_is_a_rotation_with_image_axes_as_described():
    pose = Camera().pose
    R = pose[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # looks down
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)  # image x along world x


def test_sphere_projects_where_rendered_and_backprojects_onto_itself(client):
    Cell.build(client)
    centre = np.array([0.6, 0.05, 0.2])
    radius = 0.005
    vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=radius, physicsClientId=client)
    body = pb.createMultiBody(0, -1, vis, basePosition=centre.tolist(), physicsClientId=client)
    cam = Camera()
    _, depth, seg = cam.render(client)
    mask = seg == body
    assert mask.sum() > 20
    p_cam = np.linalg.inv(cam.pose) @ np.append(centre, 1.0)
    uv = (cam.K @ p_cam[:3])[:2] / p_cam[2]
    v, u = np.nonzero(mask)
    assert abs(u.mean() - uv[0]) < 1.0 and abs(v.mean() - uv[1]) < 1.0
    top_depth = cam.eye[2] - (centre[2] + radius)
    assert depth[mask].min() == pytest.approx(top_depth, abs=1e-3)
    pts = backproject(depth, cam.K, cam.pose, mask)
    dist = np.linalg.norm(pts - centre, axis=1)
    assert np.all(np.abs(dist - radius) < 1.5e-3)  # on the sphere, up to its tessellation


def test_backprojecting_pixels_by_index_gives_the_masks_points():
    rng = np.random.default_rng(0)
    cam = Camera()
    depth = rng.uniform(0.5, 1.5, size=(48, 64)).astype(np.float32)
    mask = rng.random((48, 64)) < 0.2
    v, u = np.nonzero(mask)
    assert np.array_equal(backproject_pixels(depth, cam.K, cam.pose, v, u),
                          backproject(depth, cam.K, cam.pose, mask))
    # by hand: the principal point's pixel lies on the optical axis, at its depth
    r, c = int(round(cam.K[1, 2])), int(round(cam.K[0, 2]))
    p = backproject_pixels(np.full((480, 640), 1.0, np.float32), cam.K, cam.pose,
                           np.array([r]), np.array([c]))[0]
    off = np.array([(c - cam.K[0, 2]) / cam.K[0, 0], (r - cam.K[1, 2]) / cam.K[1, 1], 1.0])
    assert np.allclose(p, cam.pose[:3, :3] @ off + cam.pose[:3, 3])


def test_rotation_about_an_axis_by_hand_and_by_its_series():
    # a quarter turn about z takes x to y and y to -x
    R = rotation_about(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(R @ [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], atol=1e-12)
    # any axis and angle: the exponential of the skew matrix, summed as a series
    rng = np.random.default_rng(3)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(-np.pi, np.pi)
        k = angle * np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]],
                              [-axis[1], axis[0], 0]])
        series, term = np.eye(3), np.eye(3)
        for n in range(1, 40):
            term = term @ k / n
            series = series + term
        R = rotation_about(axis, angle)
        np.testing.assert_allclose(R, series, atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R @ axis, axis, atol=1e-12)  # the axis stays put
