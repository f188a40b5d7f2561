"""Kinematics of the Panda with the suction tool: FK against pybullet and by hand, IK correctness,
limits, collision rejection, bad input."""
import math

import numpy as np
import pybullet as pb
import pytest

from motion.closed_form import PandaClosedForm, PandaGeometry
from motion.collision import obstacles_from_pybullet
from motion.description import compose_urdf, example_robot_data_share
from motion.robot import Robot
from scenes.cell import Cell, CellLayout

TOOL_LENGTH = 0.17  # m, flange to cup face (assets/suction_tool.urdf: tube 0.15 + cup 0.02)


@pytest.fixture(scope="module")
def robot():
    return Robot()


@pytest.fixture(scope="module")
def cell_robot():
    """A robot whose IK knows the cell's table and containers."""
    client = pb.connect(pb.DIRECT)
    cell = Cell.build(client, CellLayout())
    obstacles = obstacles_from_pybullet(client, cell.static_ids)
    pb.disconnect(client)
    return Robot(CellLayout().arm_base_pose, obstacles)


def random_configs(robot, n, seed):
    rng = np.random.default_rng(seed)
    return robot.q_min + (robot.q_max - robot.q_min) * rng.random((n, robot.nq))


def top_down(x, y, z, yaw=0.0):
    """Tool pointing straight down (z axis = −world z), rotated by yaw about it."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


def pose_error(T, target):
    """(position error m, rotation angle between the two poses in degrees)."""
    dp = np.linalg.norm(T[:3, 3] - target[:3, 3])
    R = T[:3, :3].T @ target[:3, :3]
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return dp, math.degrees(math.atan2(sin, (np.trace(R) - 1) / 2))


def test_description_is_resolved_from_the_installed_package():
    share = example_robot_data_share()
    text = compose_urdf()
    assert str(share) in text  # mesh paths made absolute, into the installed package
    assert "package://" not in text
    assert "panda_hand" not in text and "panda_finger" not in text
    assert 'name="suction_tip"' in text


def test_fk_at_zero_matches_the_hand_computed_pose(robot):
    # q = 0: the arm stands straight up; x offsets +0.0825 (joint 4), −0.0825 (joint 5),
    # +0.088 (joint 7); heights 0.333 + 0.316 + 0.384; the flange and tool point down from there.
    T = robot.fk(np.zeros(7))
    assert np.allclose(T[:3, 3], [0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107 - TOOL_LENGTH],
                       atol=1e-9)
    assert np.allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)


def test_fk_agrees_with_pybullet(robot):
    client = pb.connect(pb.DIRECT)
    try:
        body = robot.load_into(client)
        worst_mm, worst_deg = 0.0, 0.0
        for q in random_configs(robot, 200, seed=1):
            for j, qj in zip(body.joint_indices, q):
                pb.resetJointState(body.body_id, j, qj, physicsClientId=client)
            state = pb.getLinkState(body.body_id, body.tip_link, computeForwardKinematics=True,
                                    physicsClientId=client)
            T_pb = np.eye(4)
            T_pb[:3, :3] = np.reshape(pb.getMatrixFromQuaternion(state[5]), (3, 3))
            T_pb[:3, 3] = state[4]
            dp, da = pose_error(robot.fk(q), T_pb)
            worst_mm, worst_deg = max(worst_mm, dp * 1e3), max(worst_deg, da)
        assert worst_mm < 0.1
        assert worst_deg < 0.01
    finally:
        pb.disconnect(client)


def test_fk_many_agrees_with_fk_one_by_one():
    # a tilted, shifted base as well: the batch composes the same transforms as Pinocchio
    base = np.eye(4)
    base[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    base[:3, 3] = (-0.3, 0.1, 0.02)
    for r in (Robot(), Robot(base)):
        qs = random_configs(r, 50, seed=11)
        positions, rotations = r.fk_many(qs)
        for q, p, R in zip(qs, positions, rotations):
            T = r.fk(q)
            assert np.abs(p - T[:3, 3]).max() < 1e-12 and np.abs(R - T[:3, :3]).max() < 1e-12
        assert r.fk_many(qs[:0])[0].shape == (0, 3)
    with pytest.raises(ValueError, match="N×7"):
        Robot().fk_many(np.zeros(7))


def test_track_follows_a_path_as_ik_does_point_by_point(cell_robot):
    # 5 mm steps down into the source bin: each solution is ik's from the one before
    q = cell_robot.ik(top_down(0.5, 0.0, 0.20), free_yaw=True)
    T = cell_robot.fk(q)
    targets = []
    for z in np.arange(0.195, 0.0, -0.005):
        T_next = T.copy()
        T_next[2, 3] = z
        targets.append(T_next)
    run = cell_robot.track(targets, q)
    assert len(run) == len(targets)
    previous = q
    for T_next, q_next in zip(targets, run):
        assert np.array_equal(q_next, cell_robot.ik(T_next, previous, check_collision=False))
        dp, da = pose_error(cell_robot.fk(q_next), T_next)
        assert dp < 1e-5 and da < 1e-3
        previous = q_next
    # the last ones put the cup into the bin's floor: found, and in collision
    hit = cell_robot.first_collision(np.array(run))
    assert hit is not None and cell_robot.in_collision(run[hit])
    assert not any(cell_robot.in_collision(qi) for qi in run[:hit])
    # a target out of reach ends the run
    far = T.copy()
    far[:3, 3] = (1.5, 0.0, 0.2)
    assert len(cell_robot.track([targets[0], far, targets[1]], q)) == 1


def test_first_collision_agrees_with_coal_one_by_one(cell_robot):
    # configurations all over and near the cell's boxes: the broad phase never hides a
    # collision, and the first index is the first colliding row
    rng = np.random.default_rng(12)
    qs = [cell_robot.ik(top_down(*rng.uniform([0.0, -0.7, -0.02], [0.8, 0.7, 0.3])),
                        check_collision=False) for _ in range(150)]
    qs = np.array([q for q in qs if q is not None] + list(random_configs(cell_robot, 150, 13)))
    colliding = np.array([cell_robot.in_collision(q) for q in qs])
    assert 10 < colliding.sum() < len(qs) - 10
    assert [cell_robot.first_collision(q[None]) == 0 for q in qs] == colliding.tolist()
    assert cell_robot.first_collision(qs) == int(np.argmax(colliding))
    assert cell_robot.first_collision(qs[~colliding]) is None
    with pytest.raises(ValueError, match="N×7"):
        cell_robot.first_collision(np.zeros(7))


def test_closed_form_recovers_the_sampled_configuration(robot):
    cf = PandaClosedForm(PandaGeometry.from_model(robot.model, robot.tip_frame),
                         robot.q_min, robot.q_max)
    for q in random_configs(robot, 200, seed=2):
        sols = cf.solve(cf.frame7(robot.fk(q)), q[6])
        assert any(np.abs(np.asarray(s) - q).max() < 1e-7 for s in sols)
        for s in sols:  # every solution reaches the pose
            dp, da = pose_error(robot.fk(np.asarray(s)), robot.fk(q))
            assert dp < 1e-9 and da < 1e-6


@pytest.mark.parametrize("x, y, z, yaw", [
    (0.5, 0.0, 0.10, 0.0), (0.6, 0.15, 0.05, 1.0), (0.35, -0.3, 0.30, -2.0),
    (0.05, 0.5, 0.25, 0.5), (0.05, -0.5, 0.30, 3.0), (0.7, -0.1, 0.02, 0.3)])
def test_ik_reaches_hand_made_poses(robot, x, y, z, yaw):
    target = top_down(x, y, z, yaw)
    q = robot.ik(target)
    assert q is not None
    dp, da = pose_error(robot.fk(q), target)
    assert dp <= 1e-3 and da <= 1.0
    assert robot.within_limits(q)


def test_ik_free_yaw_keeps_position_and_axis_only(robot):
    target = top_down(0.55, 0.1, 0.08, yaw=2.5)
    q = robot.ik(target, free_yaw=True)
    assert q is not None
    T = robot.fk(q)
    assert np.linalg.norm(T[:3, 3] - target[:3, 3]) <= 1e-3
    assert math.degrees(math.acos(np.clip(T[:3, 2] @ target[:3, 2], -1, 1))) <= 1.0


def test_ik_free_yaw_does_not_turn_the_wrist_for_the_yaw(robot):
    q0 = robot.ik(top_down(0.5, 0.0, 0.1, yaw=0.0))
    fixed = robot.ik(top_down(0.5, 0.0, 0.1, yaw=2.5), q_init=q0)
    free = robot.ik(top_down(0.5, 0.0, 0.1, yaw=2.5), q_init=q0, free_yaw=True)
    assert abs(fixed[6] - q0[6]) > 1.0  # a fixed yaw 2.5 rad away turns joint 7 (or others)
    assert np.abs(free - q0).max() < 1e-3  # a free yaw: q0 already is a solution


@pytest.mark.parametrize("position", [(1.5, 0.0, 0.3), (0.0, 0.0, 1.4), (-1.0, 1.0, 0.0)])
def test_ik_returns_none_out_of_reach(robot, position):
    assert robot.ik(top_down(*position)) is None
    assert robot.ik(top_down(*position), free_yaw=True) is None


def test_ik_never_returns_a_wrong_answer(robot):
    # targets all over (many unreachable); every answer must meet the contract
    rng = np.random.default_rng(3)
    answered = 0
    for _ in range(150):
        T = top_down(*rng.uniform([-0.9, -0.9, -0.2], [0.9, 0.9, 1.2]), yaw=rng.uniform(-3, 3))
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, math.pi)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        T[:3, :3] = (np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K) @ T[:3, :3]
        q = robot.ik(T)
        if q is None:
            continue
        answered += 1
        dp, da = pose_error(robot.fk(q), T)
        assert dp <= 1e-3 and da <= 1.0
        assert robot.within_limits(q)
    assert answered > 20


def test_ik_solutions_stay_inside_the_joint_limits(robot):
    # poses from configurations at the limits' edges (within 0.05 rad of a bound)
    rng = np.random.default_rng(4)
    for q in random_configs(robot, 60, seed=5):
        j = rng.integers(7)
        q[j] = robot.q_max[j] - 0.05 * rng.random() if rng.random() < 0.5 else \
            robot.q_min[j] + 0.05 * rng.random()
        sol = robot.ik(robot.fk(q))
        assert sol is not None
        assert robot.within_limits(sol)


def test_ik_from_nearby_start_gives_nearby_solution(robot):
    q0 = robot.ik(top_down(0.5, 0.0, 0.1))
    q1 = robot.ik(top_down(0.5, 0.0, 0.095), q_init=q0)  # 5 mm lower
    assert np.abs(q1 - q0).max() < 0.05


def test_ik_rejects_solutions_inside_the_table(cell_robot, robot):
    below_table = top_down(0.45, 0.35, -0.03)  # 3 cm under the table top, in reach
    assert robot.ik(below_table) is not None  # kinematically reachable
    assert cell_robot.ik(below_table) is None
    assert cell_robot.ik(below_table, free_yaw=True) is None
    inside_wall = top_down(0.5 + 0.21 + 0.005, 0.0, 0.10)  # in the source bin's +x wall
    assert cell_robot.ik(inside_wall, free_yaw=True) is None
    ok = cell_robot.ik(top_down(0.5, 0.0, 0.05), free_yaw=True)  # above the bin floor
    assert ok is not None and not cell_robot.in_collision(ok)


def test_collision_checker_sees_the_cell(cell_robot):
    assert not cell_robot.in_collision(cell_robot.home)
    assert cell_robot.clearance(cell_robot.home) > 0.05
    q = cell_robot.ik(top_down(0.5, 0.0, 0.03), check_collision=False)
    assert not cell_robot.in_collision(q)  # 2 cm above the bin floor
    q_low = cell_robot.ik(top_down(0.5, 0.0, 0.0), check_collision=False)
    assert cell_robot.in_collision(q_low)  # the cup 1 cm into the bin floor
    assert cell_robot.clearance(q_low) < 0


@pytest.mark.parametrize("bad, message", [
    (np.full((4, 4), np.nan), "NaN"),
    (np.eye(3), "4×4"),
    ("pose", "4×4"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "rotation"),
    (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "last row")])
def test_ik_rejects_malformed_targets(robot, bad, message):
    with pytest.raises(ValueError, match=message):
        robot.ik(bad)


def test_ik_rejects_malformed_start(robot):
    with pytest.raises(ValueError, match="joint vector"):
        robot.ik(top_down(0.5, 0, 0.1), q_init=np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        robot.ik(top_down(0.5, 0, 0.1), q_init=np.full(7, np.nan))


def test_collision_model_agrees_with_pybullet_distances(robot):
    # a cylinder and a tilted box, copied from pybullet: the arm's clearance by coal must match
    # pybullet's closest points (both collide the same convex hulls)
    client = pb.connect(pb.DIRECT)
    try:
        col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=0.05, height=0.3,
                                      physicsClientId=client)
        cyl = pb.createMultiBody(0, col, basePosition=[0.45, 0.1, 0.15], physicsClientId=client)
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.1, 0.05, 0.02],
                                      physicsClientId=client)
        box = pb.createMultiBody(0, col, basePosition=[0.4, -0.2, 0.3],
                                 baseOrientation=pb.getQuaternionFromEuler([0.3, 0.5, 0.7]),
                                 physicsClientId=client)
        checked = Robot(obstacles=obstacles_from_pybullet(client, [cyl, box]))
        body = checked.load_into(client)
        worst, compared = 0.0, 0
        for q in random_configs(robot, 150, seed=6):
            for j, qj in zip(body.joint_indices, q):
                pb.resetJointState(body.body_id, j, qj, physicsClientId=client)
            points = [p for ob in (cyl, box) for p in pb.getClosestPoints(
                body.body_id, ob, 0.5, physicsClientId=client) if p[3] >= 0]  # not the base
            if not points:
                continue
            compared += 1
            worst = max(worst, abs(min(p[8] for p in points) - checked.clearance(q)))
        assert compared > 100
        assert worst < 2e-3
    finally:
        pb.disconnect(client)


def test_an_obstacle_pose_from_a_quaternion_by_hand():
    """pybullet's (x, y, z, w) order: a quarter turn about z takes x to y."""
    from motion.collision import _pose
    h = math.sqrt(0.5)
    T = _pose([1.0, 2.0, 3.0], (0.0, 0.0, h, h))
    np.testing.assert_allclose(T[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 3.0])
