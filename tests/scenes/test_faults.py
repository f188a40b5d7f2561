"""Faults of the cell: their spelling, and that each changes what it should, by hand."""
import numpy as np
import pytest

from perception.depth import fill_holes
from scenes.faults import Faults, FaultyView, calibration_error, depth_edges, faulty_depth
from scenes.observation import Observation, backproject_pixels


def test_faults_are_spelt_one_way_and_bad_ones_are_refused_in_one_line():
    f = Faults.parse(" extrinsics_mm=5, depth_noise=0.002")
    assert (f.extrinsics_mm, f.depth_noise, f.mass_scale) == (5.0, 0.002, 1.0)
    assert f.text() == "depth_noise=0.002,extrinsics_mm=5" and f.camera
    assert Faults.parse("none") == Faults.parse("") == Faults() and Faults().text() == "none"
    assert not Faults.parse("mass_scale=1.3").camera
    for text, words in [("depth_nois=1", "unknown fault 'depth_nois'; valid: depth_noise"),
                        ("mass_scale", "needs a value"), ("mass_scale=heavy", "takes a number"),
                        ("vacuum_scale=0", "must lie in 0.1..10"),
                        ("mass_scale=2,mass_scale=3", "given twice")]:
        with pytest.raises(ValueError, match=words):
            Faults.parse(text)


def test_a_trial_records_its_faults_and_refuses_bad_ones():
    from picker.trials import TrialConfig, UsageError, config_of
    cfg = TrialConfig(perception="oracle", faults="vacuum_scale=0.70")
    assert cfg.faults == "vacuum_scale=0.7"
    assert config_of({"task": "random", "perception": "oracle"}).faults == "none"  # older runs
    with pytest.raises(UsageError, match="--faults: unknown fault"):
        TrialConfig(perception="oracle", faults="gravity=2")


def _step_image():
    """A 40 x 60 depth image, 1 m away with a 5 cm box nearer on its right half; dark on top."""
    depth = np.full((40, 60), 1.0, np.float32)
    depth[:, 30:] = 0.95
    rgb = np.full((40, 60, 3), 200, np.uint8)
    rgb[:10] = 20
    return depth, rgb


def test_depth_holes_are_as_many_as_asked_and_mostly_at_edges_and_on_dark_surfaces():
    depth, rgb = _step_image()
    out = faulty_depth(depth, rgb, Faults(depth_holes=0.05), np.random.default_rng(0))
    holes = out == 0
    assert holes.sum() == round(0.05 * depth.size)
    edge, dark = depth_edges(depth), rgb.mean(axis=2) < 60
    assert edge.sum() == 2 * 40  # the two columns either side of the step
    # weights 1, +10 at an edge, +5 on dark: the share of holes there far above their area's
    assert holes[edge].mean() > 5 * holes[~edge & ~dark].mean()
    assert holes[dark & ~edge].mean() > 3 * holes[~edge & ~dark].mean()
    assert np.array_equal(out[~holes], depth[~holes])  # no noise asked: the rest untouched


def test_depth_noise_has_the_asked_spread_and_no_bias():
    depth, rgb = _step_image()
    out = faulty_depth(depth, rgb, Faults(depth_noise=0.002), np.random.default_rng(1))
    err = (out - depth).ravel()
    assert abs(err.mean()) < 2e-4 and err.std() == pytest.approx(0.002, rel=0.1)


def test_holes_are_filled_from_their_neighbours_and_a_clean_image_is_left_as_it_is():
    depth, _ = _step_image()
    assert fill_holes(depth) is depth
    holed = depth.copy()
    holed[5, 5] = 0.0  # inside the far plane: its neighbours' mean
    holed[20, 29:31] = np.nan  # across the step: each side's neighbours
    holed[:, 45:59] = 0.0  # 14 px wide: more than 3 passes reach from either side
    filled = fill_holes(holed)
    assert filled[5, 5] == pytest.approx(1.0)
    assert 0.95 <= filled[20, 29] <= 1.0 and 0.95 <= filled[20, 30] <= 1.0
    assert (filled[:, 45:48] == pytest.approx(0.95)) and (filled[:, 56:59] == pytest.approx(0.95))
    assert (filled[:, 49:55] == 0).all()  # the middle of the wide hole stays a hole


def test_a_calibration_error_moves_the_back_projected_points_by_the_offset():
    f = Faults(extrinsics_mm=5.0, extrinsics_deg=0.5)
    T = calibration_error(f, np.random.default_rng(2))
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(0.005)
    angle = np.degrees(np.arccos((np.trace(T[:3, :3]) - 1) / 2))
    assert angle == pytest.approx(0.5)
    depth, rgb = _step_image()
    K = np.array([[50.0, 0, 30], [0, 50.0, 20], [0, 0, 1]])
    true_pose = np.eye(4)
    true_pose[:3, 3] = [0.5, 0.0, 1.0]

    class World:
        def observe(self):
            return Observation(rgb, depth.copy(), K, true_pose.copy(), [])

    view = FaultyView(World(), Faults(extrinsics_mm=5.0), np.random.default_rng(2))
    obs = view.observe()
    v, u = np.array([3, 20, 35]), np.array([4, 30, 50])
    believed = backproject_pixels(obs.depth, K, obs.cam_pose, v, u)
    true = backproject_pixels(depth, K, true_pose, v, u)
    offset = -np.linalg.inv(view.believed_from_true)[:3, 3]  # a pure shift: the same for all
    np.testing.assert_allclose(believed - true, np.tile(true_pose[:3, :3] @ offset, (3, 1)),
                               atol=1e-9)
    assert np.linalg.norm(believed - true, axis=1) == pytest.approx(0.005)
    assert np.array_equal(obs.depth, depth)  # no camera noise asked


def test_masses_and_friction_are_scaled_in_the_world():
    import pybullet as pb
    from scenes.catalog import resolve
    from scenes.world import World
    with World() as w:
        w.add_object(resolve("expo_eraser"), (0.5, 0.0, 0.05))
        body = w.objects[0].body_id
        mass, friction = pb.getDynamicsInfo(body, -1, physicsClientId=w.client)[:2]
        w.scale_dynamics(mass_scale=1.3, friction_scale=0.7)
        after = pb.getDynamicsInfo(body, -1, physicsClientId=w.client)[:2]
    assert after[0] == pytest.approx(1.3 * mass) and after[1] == pytest.approx(0.7 * friction)
