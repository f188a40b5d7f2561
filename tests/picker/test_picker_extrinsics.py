"""The camera's pose checked against the cell's fixed surfaces (`picker.extrinsics`): points on
the known planes moved by a known rigid motion are brought back by its inverse; surfaces that
leave a motion free give no correction; in the simulated cell, a calibration error of the
faults' size is undone to under a millimetre and a calibrated camera is left as it is."""
import numpy as np
import pytest

from picker.extrinsics import FixedSurfaces, correction_size


def _layout():
    from scenes.cell import CellLayout
    return CellLayout()


def _points_on(plane, n, rng):
    """n points of the plane's region, on the plane (its region's box sampled, then projected
    along the normal onto the plane, and kept where they are still in the region)."""
    p = rng.uniform(plane.lo, plane.hi, size=(4 * n, 3))
    p -= np.outer(p @ plane.normal - plane.offset, plane.normal)
    p = p[plane.near(p, 1e-9)]
    assert len(p) >= n
    return p[:n]


def _rigid(axis, deg, shift_mm):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)
    T[:3, 3] = np.asarray(shift_mm) / 1000.0
    return T


def _apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


@pytest.fixture(scope="module")
def fixed():
    return FixedSurfaces.of(_layout())


def test_a_known_rigid_error_is_undone(fixed):
    rng = np.random.default_rng(0)
    truth = np.vstack([_points_on(pl, 600, rng) for pl in fixed.planes])
    W = _rigid((1, 2, 3), 0.5, (4.0, -3.0, 2.0))  # where the wrong pose puts every point
    T = fixed.fit(_apply(W, truth))
    assert T is not None
    # T undoes W: each point comes back to where it is, to a hundredth of a millimetre
    assert np.abs(_apply(T @ W, truth) - truth).max() < 1e-5
    assert correction_size(T @ W, fixed.corners) == (0.0, 0.0)
    assert correction_size(W, fixed.corners)[0] > 5.0


def test_clutter_near_the_surfaces_is_left_out(fixed):
    """Objects lying on the floor and against a wall (points 4 to 9 mm off those planes, a
    sixth of their points) move the fit by under 0.2 mm."""
    rng = np.random.default_rng(1)
    parts = []
    for k, pl in enumerate(fixed.planes):
        p = _points_on(pl, 600, rng)
        if k in (1, 2):  # the floor, and the first wall
            p[:100] += np.outer(rng.uniform(0.004, 0.009, 100), pl.normal)
        parts.append(p)
    truth = np.vstack(parts)
    W = _rigid((0, 0, 1), 0.4, (-5.0, 2.0, 0.0))
    T = fixed.fit(_apply(W, truth))
    clean = np.vstack([p[100:] if k in (1, 2) else p for k, p in enumerate(parts)])
    assert np.abs(_apply(T @ W, clean) - clean).max() < 2e-4


def test_the_floor_and_the_table_alone_leave_the_motion_free(fixed):
    """Horizontal surfaces fix height, roll and pitch only: no correction is made."""
    rng = np.random.default_rng(2)
    flat = np.vstack([_points_on(pl, 800, rng) for pl in fixed.planes[:2]])
    assert fixed.fit(_apply(_rigid((1, 0, 0), 0.3, (3.0, 0.0, 0.0)), flat)) is None


@pytest.mark.parametrize("fault", ["extrinsics_mm=5", "extrinsics_deg=0.5",
                                   "extrinsics_mm=5,extrinsics_deg=0.5"])
def test_in_the_cell_a_calibration_error_is_undone(fault):
    from perception.depth import prepare
    from scenes.faults import Faults, FaultyView
    from scenes.world import World
    with World() as world:
        world.spawn_pile(np.random.default_rng(3), 8)
        fixed = FixedSurfaces.of(world.layout)
        true_pose = world.observe().cam_pose
        obs = FaultyView(world, Faults.parse(fault), np.random.default_rng([3, 1])).observe()
        corners = np.array([[x, y, 0.02] for x in (0.30, 0.70) for y in (-0.15, 0.15)])

        def error_mm(pose):  # where the bin's corners land through `pose`, against the truth
            cam = _apply(np.linalg.inv(true_pose), corners)
            return 1e3 * np.linalg.norm(_apply(pose, cam) - corners, axis=1).max()

        assert error_mm(obs.cam_pose) > 3.0
        corrected = fixed.corrected(prepare(obs.depth), obs.K, obs.cam_pose)
        assert error_mm(corrected) < 1.0


def test_a_calibrated_camera_is_used_as_it_is():
    from scenes.world import World
    with World() as world:
        world.spawn_pile(np.random.default_rng(4), 8)
        obs = world.observe()
        assert FixedSurfaces.of(world.layout).corrected(obs.depth, obs.K, obs.cam_pose) \
            is obs.cam_pose
