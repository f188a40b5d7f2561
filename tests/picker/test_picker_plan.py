"""picker.plan: a frame of one's own camera, read from files, planned as the task loop plans it."""
import json

import cv2
import numpy as np
import pytest

from picker import plan as P
from picker.trials import UsageError


@pytest.fixture(scope="module")
def sim_frame(tmp_path_factory):
    """The first frame of an episode of the simulated cell, as files, and the loop's first
    attempt on it (the shipped model segmenting, as on the robot)."""
    import picker.simulated as S
    from picker.trials import TrialConfig, episode_seed
    from scenes.world import World

    seen = {}
    observe = World.observe

    def first_observe(self, *a, **k):
        obs = observe(self, *a, **k)
        seen.setdefault("obs", obs)
        seen.setdefault("bin", self.layout.source_bin)
        return obs
    World.observe = first_observe
    try:
        config = TrialConfig(task="random", perception="learned", seed=4242)
        records = []
        S.run_episode(config, 0, episode_seed(4242, 0), records.append, max_attempts=1)
    finally:
        World.observe = observe
    obs, box = seen["obs"], seen["bin"]
    d = tmp_path_factory.mktemp("frame")
    cv2.imwrite(str(d / "rgb.png"), obs.rgb[..., ::-1])
    np.save(d / "depth.npy", obs.depth)
    cv2.imwrite(str(d / "depth_mm.png"), np.round(obs.depth * 1000).astype(np.uint16))
    K = obs.K
    (d / "K.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2],
                                          "cy": K[1, 2]}))
    (d / "pose.json").write_text(json.dumps({"cam_pose": obs.cam_pose.tolist()}))
    lo, hi = box.inner_bounds()
    (d / "bin.json").write_text(json.dumps({"min": [lo[0], lo[1], box.floor_z],
                                            "max": [hi[0], hi[1], box.rim_z]}))
    return d, obs, records[0]


def _args(d, depth="depth.npy", out="out", *extra):
    return ["--rgb", str(d / "rgb.png"), "--depth", str(d / depth), "--intrinsics",
            str(d / "K.json"), "--cam-pose", str(d / "pose.json"), "--bin", str(d / "bin.json"),
            "--out", str(d / out), *extra]


def test_a_frame_from_files_gets_the_loops_decision(sim_frame):
    d, obs, attempt = sim_frame
    assert P.main(_args(d)) == 0
    record = json.loads((d / "out" / "decision.json").read_text())
    chosen = record["chosen"]
    assert chosen["name"] == attempt["object"]
    assert record["decision"]["reason"] == attempt["reason"]
    assert chosen["suction"]["base"]["position"] == attempt["suction"]["position"]
    assert chosen["suction"]["cup"] == attempt["suction"]["cup"]
    # the camera frame's point is the base frame's, moved by the camera's pose
    cam = np.asarray(chosen["suction"]["camera"]["position"])
    base = obs.cam_pose[:3, :3] @ cam + obs.cam_pose[:3, 3]
    assert np.allclose(base, attempt["suction"]["position"], atol=2e-5)
    assert (d / "out" / "decision.png").read_bytes()[:4] == b"\x89PNG"
    names = [i["name"] for i in record["instances"]]
    assert attempt["object"] in names and len(names) == attempt["n_instances"]


def test_a_depth_png_in_millimetres_reads_as_the_same_frame(sim_frame):
    d, obs, _ = sim_frame
    depth, unit = P.read_depth(d / "depth_mm.png")
    assert unit == 0.001 and depth.shape == obs.depth.shape
    seen = obs.depth > 0
    assert np.abs(depth[seen] - obs.depth[seen]).max() <= 0.0005 + 1e-6
    assert P.main(_args(d, "depth_mm.png", "out_mm")) == 0
    names = {i["name"] for i in json.loads((d / "out_mm" / "decision.json").read_text())
             ["instances"]}
    assert names == {i["name"] for i in json.loads((d / "out" / "decision.json").read_text())
                     ["instances"]}


def test_a_bin_given_by_its_rims_corners_in_the_image_is_the_cells_bin(sim_frame):
    """The source bin's inner rim corners, projected into the frame, give back its opening at
    the rim (its walls lean outward from the floor by their draft), its rim and its floor within
    a few millimetres (a pixel is about 1 mm there), and the same decision."""
    from picker.suction_point import project_point
    from scenes.cell import CellLayout
    d, obs, attempt = sim_frame
    box = CellLayout().source_bin
    lean = (box.rim_z - box.floor_z) * np.tan(np.radians(box.draft_deg))
    (x0, y0), (x1, y1) = box.inner_bounds(margin=-lean)
    corners = [project_point(np.array([x, y, box.rim_z]), obs.K, obs.cam_pose)[0]
               for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    polygon = [[c, r] for r, c in corners]  # (row, col) pixels as [u, v]
    (d / "polygon.json").write_text(json.dumps({"polygon": polygon}))
    geo = P.read_bin(d / "polygon.json", obs.depth, obs.K, obs.cam_pose)
    assert np.allclose(geo.lo_xy, (x0, y0), atol=0.004)
    assert np.allclose(geo.hi_xy, (x1, y1), atol=0.004)
    assert abs(geo.rim_z - box.rim_z) < 0.004 and abs(geo.floor_z - box.floor_z) < 0.004
    args = _args(d, "depth.npy", "out_polygon")
    args[args.index("--bin") + 1] = str(d / "polygon.json")
    assert P.main(args) == 0
    record = json.loads((d / "out_polygon" / "decision.json").read_text())
    assert record["chosen"]["name"] == attempt["object"]


def test_depth_units_are_read_and_checked(tmp_path):
    mm = np.full((4, 5), 700, np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    assert P.read_depth(tmp_path / "d.png")[0] == pytest.approx(np.full((4, 5), 0.7))
    np.save(tmp_path / "m.npy", np.full((4, 5), 0.7, np.float32))
    assert P.read_depth(tmp_path / "m.npy")[0] == pytest.approx(np.full((4, 5), 0.7))
    np.save(tmp_path / "mm.npy", mm.astype(np.float32))  # millimetres in a metre file
    with pytest.raises(UsageError, match="median depth 700 m.*--depth-scale"):
        P.read_depth(tmp_path / "mm.npy")
    assert P.read_depth(tmp_path / "mm.npy", 0.001)[0] == pytest.approx(np.full((4, 5), 0.7))


def test_without_a_pose_the_camera_looks_straight_down_onto_its_median_depth():
    depth = np.full((6, 8), 0.8, np.float32)
    T = P.looking_down(depth)
    K = np.array([[100.0, 0, 4], [0, 100.0, 3], [0, 0, 1]])
    geo = P.whole_view(depth, K, T)
    assert geo.floor_z == pytest.approx(0.0)  # the plane seen at 0.8 m is the floor
    up = T[:3, :3] @ np.array([0, 0, -1.0])  # the camera's backward axis is the base's up
    assert np.allclose(up, [0, 0, 1])


@pytest.mark.parametrize("change, expected", [
    ({"--rgb": "none.png"}, "none.png: no such colour image file"),
    ({"--rgb": "K.json"}, "K.json: not an image"),
    ({"--depth": "none.npy"}, "none.npy: no such depth file"),
    ({"--depth": "rgb8.png"}, "rgb8.png: a depth PNG is one 16-bit channel"),
    ({"--depth": "d.txt"}, "d.txt: depth must be a 16-bit .png (mm) or a .npy/.npz (m)"),
    ({"--depth": "two.npz"}, "two.npz: an .npz of several arrays needs one named 'depth'"),
    ({"--depth": "small.npy"}, "small.npy: depth is 3×3, the colour image 4×5"),
    ({"--depth": "mm.npy"}, "--depth-scale"),
    ({"--depth-scale": "0"}, "--depth-scale must be positive, got 0.0"),
    ({"--intrinsics": "nofx.json"}, "nofx.json: intrinsics need fx, fy, cx and cy"),
    ({"--intrinsics": "bad.json"}, "bad.json: not JSON"),
    ({"--cam-pose": "skew.json"}, "skew.json: the camera's pose is"),
    ({"--bin": "flat.json"}, "flat.json: the bin is"),
    ({"--bin": "line.json"}, "line.json: the bin's polygon is 3 or more [u, v] pixels of the 5×4"),
    ({"--bin": "off.json"}, "off.json: the bin's polygon is 3 or more"),
    ({"--strategy": "greedy"}, "unknown strategy 'greedy'; valid: support, occlusion, naive"),
    ({"--target": "blue_thing"}, "unknown object 'blue_thing'"),
    ({"--out": "K.json"}, "--out"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, change, expected):
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 5, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "rgb8.png"), np.zeros((4, 5), np.uint8))
    np.save(tmp_path / "depth.npy", np.full((4, 5), 0.7, np.float32))
    np.save(tmp_path / "small.npy", np.full((3, 3), 0.7, np.float32))
    np.save(tmp_path / "mm.npy", np.full((4, 5), 700.0, np.float32))
    np.savez(tmp_path / "two.npz", a=np.ones((4, 5)), b=np.ones((4, 5)))
    (tmp_path / "d.txt").write_text("0.7\n")
    (tmp_path / "K.json").write_text(json.dumps({"fx": 100, "fy": 100, "cx": 2, "cy": 2}))
    (tmp_path / "nofx.json").write_text(json.dumps({"fy": 100, "cx": 2, "cy": 2}))
    (tmp_path / "bad.json").write_text("{fx: 1")
    (tmp_path / "skew.json").write_text(json.dumps({"cam_pose": (2 * np.eye(4)).tolist()}))
    (tmp_path / "flat.json").write_text(json.dumps({"min": [0, 0, 0], "max": [1, 1, 0]}))
    (tmp_path / "line.json").write_text(json.dumps({"polygon": [[0, 0], [4, 3]]}))
    (tmp_path / "off.json").write_text(json.dumps({"polygon": [[0, 0], [4, 0], [9, 3]]}))
    (tmp_path / "pose.json").write_text(json.dumps({"cam_pose": np.eye(4).tolist()}))
    (tmp_path / "bin.json").write_text(json.dumps({"min": [-1, -1, 0], "max": [1, 1, 0.2]}))
    args = {"--rgb": "rgb.png", "--depth": "depth.npy", "--intrinsics": "K.json",
            "--cam-pose": "pose.json", "--bin": "bin.json", "--out": "out"}
    args.update(change)
    argv = [x for k, v in args.items()
            for x in (k, v if k in ("--depth-scale", "--strategy", "--target") else
                      str(tmp_path / v))]
    assert P.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("python -m picker.plan: error: ")
    assert expected in err
    assert not (tmp_path / "out").exists()
