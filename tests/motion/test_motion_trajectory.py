"""Trajectories: ruckig joint segments and timed Cartesian lines stay within the Panda's limits,
reach their goals, and have the durations that theory gives."""
import numpy as np
import pybullet as pb
import pytest

from motion.collision import obstacles_from_pybullet
from motion.robot import Robot
from motion.trajectory import (CartesianLimits, JointLimits, JointSegment, Line, LineSegment,
                               PlanningError, peak_sideways_acceleration, smootherstep)
from scenes.cell import Cell, CellLayout

DT = 1e-3  # s, sampling step of the checks


@pytest.fixture(scope="module")
def robot():
    return Robot()


def top_down(x, y, z):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


def finite_jerk(acc, dt):
    return np.diff(acc, axis=0) / dt


def assert_within(seg, limits, tol=1.02):
    """Sampled velocity, acceleration and (finite-difference) jerk within the limits."""
    _, q, qd, qdd = seg.sample(DT)
    assert np.all(np.abs(qd) <= limits.velocity * tol + 1e-9)
    assert np.all(np.abs(qdd) <= limits.acceleration * tol + 1e-9)
    jerk = finite_jerk(qdd, seg.duration / (len(qdd) - 1))
    assert np.all(np.abs(jerk) <= limits.jerk * tol + 1e-6)
    return q, qd, qdd


@pytest.mark.parametrize("speed", [1.0, 0.5])
def test_joint_segments_respect_the_limits_and_reach_the_goal(robot, speed):
    limits = JointLimits.of(robot, speed)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = robot.q_min + (robot.q_max - robot.q_min) * rng.random(7)
        b = robot.q_min + (robot.q_max - robot.q_min) * rng.random(7)
        seg = JointSegment.plan("move", a, b, limits, robot)
        q, qd, qdd = assert_within(seg, limits)
        assert np.allclose(q[0], a, atol=1e-9) and np.allclose(q[-1], b, atol=1e-9)
        assert np.allclose(qd[-1], 0, atol=1e-9) and np.allclose(qdd[-1], 0, atol=1e-6)
        assert np.all(q >= robot.q_min - 1e-9) and np.all(q <= robot.q_max + 1e-9)
        # no joint can be faster than its velocity limit allows
        assert seg.duration >= np.max(np.abs(b - a) / limits.velocity) - 1e-9


def test_a_joint_segments_positions_are_its_states_and_clamp_outside_it(robot):
    seg = JointSegment.plan("move", robot.home, robot.home + 0.3, JointLimits.of(robot), robot)
    ts = [-0.5, 0.0, 0.1, seg.duration / 2, seg.duration, seg.duration + 1.0]
    expected = [seg.state(t)[0] for t in ts]
    assert np.array_equal(seg.positions(ts), np.array(expected))
    assert np.array_equal(seg.positions(ts)[0], robot.home)
    assert np.allclose(seg.positions(ts)[-1], robot.home + 0.3, atol=1e-9)


def test_joint_segment_with_boundary_velocities_passes_them(robot):
    limits = JointLimits.of(robot)
    v0 = 0.3 * limits.velocity * np.array([1, -1, 1, -1, 1, -1, 1])
    seg = JointSegment.plan("pass", robot.home, robot.home + 0.4, limits, robot, v_from=v0,
                            v_to=-v0 / 2)
    assert_within(seg, limits)
    assert np.allclose(seg.state(0.0)[1], v0) and np.allclose(seg.state(seg.duration)[1], -v0 / 2)


def test_long_single_joint_move_takes_the_time_optimal_duration(robot):
    # rest to rest over a distance long enough to reach every limit: the jerk-limited optimum is
    # d/v + v/a + a/j (accelerate at full jerk to a, cruise at v, mirror it to stop)
    limits = JointLimits.of(robot)
    a = robot.home.copy()
    b = a.copy()
    b[0] += 3.0
    v, acc, j = limits.velocity[0], limits.acceleration[0], limits.jerk[0]
    seg = JointSegment.plan("yaw", a, b, limits, robot)
    assert seg.duration == pytest.approx(3.0 / v + v / acc + acc / j, rel=1e-6)


def test_speed_factor_scales_time_exactly(robot):
    # limits (s·v, s²·a, s³·j) give the same path 1/s times slower
    a, b = robot.home, robot.home + np.array([0.8, -0.3, 0.5, 0.6, -0.9, 0.4, 1.2])
    full = JointSegment.plan("full", a, b, JointLimits.of(robot, 1.0), robot)
    half = JointSegment.plan("half", a, b, JointLimits.of(robot, 0.5), robot)
    assert half.duration == pytest.approx(2 * full.duration, rel=1e-6)
    for t in np.linspace(0, full.duration, 7):
        assert np.allclose(half.state(2 * t)[0], full.state(t)[0], atol=1e-6)
    with pytest.raises(ValueError, match="speed"):
        JointLimits.of(robot, 1.5)


def test_cartesian_line_is_straight_and_within_joint_limits(robot):
    q0 = robot.ik(top_down(0.5, 0.05, 0.40))
    line = Line(robot, q0, np.array([0.5, 0.05, 0.05]))
    limits = JointLimits.of(robot)
    cart = CartesianLimits()
    seg = LineSegment.plan("down", line, 0.0, line.length, line.s_limits(limits, cart))
    q, qd, qdd = assert_within(seg, limits)
    R0 = robot.fk(q0)[:3, :3]
    for qi in q[::20]:
        T = robot.fk(qi)
        # on the line x = 0.5, y = 0.05 within 0.1 mm, orientation kept
        assert np.hypot(T[0, 3] - 0.5, T[1, 3] - 0.05) < 1e-4
        assert np.abs(T[:3, :3] - R0).max() < 1e-4
    assert np.linalg.norm(robot.fk(q[-1])[:3, 3] - [0.5, 0.05, 0.05]) < 1e-4
    # the tip's speed along the line never exceeds the Cartesian limit
    tips = np.array([robot.fk(qi)[:3, 3] for qi in q])
    speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / DT
    assert speed.max() <= cart.velocity * 1.01


def test_line_segment_passes_a_waypoint_at_speed(robot):
    q0 = robot.ik(top_down(0.45, -0.05, 0.30))
    line = Line(robot, q0, np.array([0.45, -0.05, 0.05]))
    lim = line.s_limits(JointLimits.of(robot), CartesianLimits())
    first = LineSegment.plan("fast", line, 0.0, 0.15, lim, v_to=0.05)
    second = LineSegment.plan("slow", line, 0.15, line.length, (0.05, lim[1], lim[2]),
                              v_from=0.05)
    assert first.s_state(first.duration)[1] == pytest.approx(0.05)
    assert second.s_state(0.0)[1] == pytest.approx(0.05)
    assert np.allclose(first.end, second.state(0.0)[0], atol=1e-9)
    assert max(second.s_state(t)[1] for t in np.linspace(0, second.duration, 50)) <= 0.05 + 1e-9


def test_braking_comes_to_rest(robot):
    q0 = robot.ik(top_down(0.5, 0.0, 0.30))
    line = Line(robot, q0, np.array([0.5, 0.0, 0.10]))
    lim = line.s_limits(JointLimits.of(robot), CartesianLimits(0.4, 10.0, 500.0))
    stop = LineSegment.stop("brake", line, 0.1, 0.05, 0.0, lim)
    s_end, v_end, a_end = stop.s_state(stop.duration)
    assert v_end == pytest.approx(0.0, abs=1e-9) and a_end == pytest.approx(0.0, abs=1e-9)
    # from 5 cm/s at 10 m/s² and 500 m/s³ the stop takes well under a millimetre
    assert 0.1 < s_end < 0.1 + 1e-3


def test_unreachable_line_is_a_planning_error(robot):
    q0 = robot.ik(top_down(0.6, 0.0, 0.30))
    with pytest.raises(PlanningError):
        Line(robot, q0, np.array([1.6, 0.0, 0.30]))


def test_line_duration_is_time_optimal_in_s(robot):
    q0 = robot.ik(top_down(0.4, 0.2, 0.35))
    line = Line(robot, q0, np.array([0.4, 0.2, 0.15]))
    assert line.length == pytest.approx(0.20, abs=1e-6)
    v, a, j = line.s_limits(JointLimits.of(robot), CartesianLimits(0.2, 2.0, 40.0))
    assert v <= 0.2 and a <= 2.0 and j <= 40.0
    seg = LineSegment.plan("down", line, 0.0, line.length, (v, a, j))
    # long enough to reach every limit of s: the optimum is L/v + v/a + a/j
    assert line.length > v * v / a + v * a / j
    assert seg.duration == pytest.approx(line.length / v + v / a + a / j, rel=1e-6)


def test_line_into_the_bin_floor_collides_unless_only_its_start_must_be_clear():
    client = pb.connect(pb.DIRECT)
    try:
        cell = Cell.build(client, CellLayout())
        cell_robot = Robot(CellLayout().arm_base_pose, obstacles_from_pybullet(client,
                                                                               cell.static_ids))
    finally:
        pb.disconnect(client)
    # the source bin's floor is 1 cm thick: the cup face 1 cm into it at the end of the line
    q0 = cell_robot.ik(top_down(0.5, 0.0, 0.30), free_yaw=True)
    with pytest.raises(PlanningError, match="hit the cell"):
        Line(cell_robot, q0, np.array([0.5, 0.0, 0.0]))
    line = Line(cell_robot, q0, np.array([0.5, 0.0, 0.0]), collision_free_length=0.27)
    assert line.length == pytest.approx(0.30, abs=1e-6)
    # every 5 mm of the fitted path up to there is clear, the end is not
    for s in np.arange(0.0, 0.27, 0.005):
        assert not cell_robot.in_collision(line.q(s))
    assert cell_robot.in_collision(line.q(line.length))


# A tilted descent whose joint path passes near a singularity (q4 near its limit, the wrist near
# q6 = pi; q1 and q3 counter-rotate): no single polynomial of degree <= 15 follows it.
NEAR_SINGULAR_Q = [0.0059, -0.4017, 0.0224, -2.8858, 0.0005, 2.82, 0.7854]
NEAR_SINGULAR_END = [0.4752, 0.0099, 0.0307]


def test_smootherstep_runs_from_0_to_1_with_three_derivatives_zero_at_both_ends():
    w = smootherstep(np.array([0.0, 1.0]))
    assert np.allclose(w[0], [0.0, 1.0]) and np.allclose(np.array(w[1:]), 0.0)
    t = np.linspace(0.05, 0.95, 19)
    h = 1e-5
    for k in range(3):  # each derivative against a central difference of the one before
        numeric = (smootherstep(t + h)[k] - smootherstep(t - h)[k]) / (2 * h)
        assert np.allclose(smootherstep(t)[k + 1], numeric, atol=1e-5)
    assert smootherstep(np.array([0.5]))[0][0] == pytest.approx(0.5)


def test_a_line_near_a_singularity_is_fitted_in_blended_pieces_with_smooth_derivatives(robot):
    q0, end = np.array(NEAR_SINGULAR_Q), np.array(NEAR_SINGULAR_END)
    with pytest.raises(PlanningError, match="no polynomial"):
        Line(robot, q0, end, max_pieces=1)  # one polynomial only, as before
    line = Line(robot, q0, end)
    assert len(line.pieces) > 1
    assert np.allclose(line.q(0.0), q0, atol=1e-4)
    R0 = robot.fk(q0)[:3, :3]
    s = np.linspace(0.0, line.length, 997)  # off the grids the fit was checked on
    for si in s:
        T = robot.fk(line.q(si))
        assert np.linalg.norm(T[:3, 3] - line.point(si)) < 5e-5
        assert np.abs(T[:3, :3] - R0).max() < 5e-5
    # The first three derivatives against central differences of the one before, across the
    # blends at the knots as well, where a mismatch of two pieces would show as a step.
    h = 1e-6
    inner = s[2:-2]
    for k in range(3):
        ahead = np.array([line.derivatives(si + h)[k] for si in inner])
        behind = np.array([line.derivatives(si - h)[k] for si in inner])
        exact = np.array([line.derivatives(si)[k + 1] for si in inner])
        assert np.abs((ahead - behind) / (2 * h) - exact).max() < 1e-4 * np.abs(exact).max(), k
    # the bounds cover the path's derivatives, so a timed line keeps the joint limits
    d1 = np.array([line.derivatives(si)[1] for si in s])
    assert np.all(np.abs(d1) <= line.bound1 * 1.001 + 1e-9)
    limits = JointLimits.of(robot)
    seg = LineSegment.plan("down", line, 0.0, line.length,
                           line.s_limits(limits, CartesianLimits()))
    assert_within(seg, limits)


def test_the_fits_coarse_check_only_rejects_what_the_full_check_rejects(robot, monkeypatch):
    # the coarse check is a subset of the full one: the same pieces of the same degrees, with
    # it and without it, on a line of one piece and on one near a singularity
    import motion.trajectory as trajectory
    lines = [(robot.home, np.array([0.5, 0.05, 0.05])),
             (np.array(NEAR_SINGULAR_Q), np.array(NEAR_SINGULAR_END))]
    for q0, end in lines:
        checked = Line(robot, q0, end)
        monkeypatch.setattr(trajectory, "PRECHECK_STRIDE", 1)  # every check point at once
        full = Line(robot, q0, end)
        monkeypatch.undo()
        assert len(checked.pieces) == len(full.pieces)
        for a, b in zip(checked.pieces, full.pieces):
            assert np.array_equal(a.coef, b.coef)


def test_the_sideways_acceleration_of_a_horizontal_line_is_its_acceleration_along_it(robot):
    # the cup points down and the tip runs along a straight horizontal line, so all of the tip's
    # acceleration lies across the tool's axis: its largest value is the profile's largest s̈
    q0 = robot.ik(top_down(0.40, -0.15, 0.35))
    line = Line(robot, q0, np.array([0.60, 0.15, 0.35]))
    seg = LineSegment.plan("across", line, 0.0, line.length,
                           line.s_limits(JointLimits.of(robot), CartesianLimits(0.4, 3.0, 40.0)))
    s_ddot = max(abs(seg.s_state(t)[2]) for t in np.linspace(0.0, seg.duration, 2001))
    assert s_ddot > 1.0  # a brisk profile (its limit here comes from the joints' limits)
    assert peak_sideways_acceleration(robot, seg) == pytest.approx(s_ddot, rel=0.03)
    assert peak_sideways_acceleration(robot, seg, dt=0.002) == pytest.approx(s_ddot, rel=0.01)


def test_a_vertical_line_has_no_sideways_acceleration(robot):
    # along the cup's own axis: however hard it accelerates, nothing swings
    q0 = robot.ik(top_down(0.5, 0.0, 0.40))
    line = Line(robot, q0, np.array([0.5, 0.0, 0.10]))
    seg = LineSegment.plan("down", line, 0.0, line.length,
                           line.s_limits(JointLimits.of(robot), CartesianLimits(0.4, 3.0, 40.0)))
    assert peak_sideways_acceleration(robot, seg) < 0.03


def test_the_sideways_acceleration_counts_a_start_at_speed(robot):
    # a segment entered at speed and brought to rest: its first step is already braking, and the
    # one step before it continues the entry velocity, not rest
    q0 = robot.ik(top_down(0.40, -0.15, 0.35))
    line = Line(robot, q0, np.array([0.60, 0.15, 0.35]))
    lim = line.s_limits(JointLimits.of(robot), CartesianLimits(0.4, 3.0, 40.0))
    seg = LineSegment.plan("brake", line, 0.0, line.length, lim, v_from=0.3)
    s_ddot = max(abs(seg.s_state(t)[2]) for t in np.linspace(0.0, seg.duration, 2001))
    # started from rest instead, the first difference alone would read 0.3 m/s / 10 ms = 30 m/s²
    assert peak_sideways_acceleration(robot, seg) == pytest.approx(s_ddot, rel=0.03)
