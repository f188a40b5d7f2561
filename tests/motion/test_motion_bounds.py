"""Lower bounds on a motion's time at the Panda's limits, against closed forms."""
import numpy as np
import pytest

from motion.bounds import rest_to_rest_s, through_s
from motion.robot import Robot

ROBOT = Robot()


def _one_joint_rest_to_rest(d: float, v: float, a: float, j: float) -> float:
    """A jerk-limited rest-to-rest move of d that reaches both its velocity and acceleration
    limits: accelerate (a/j of jerk, v/a - a/j at a, a/j of jerk), cruise, mirror."""
    assert d >= v * v / a + v * a / j and v >= a * a / j  # both limits reached
    return d / v + v / a + a / j


def test_one_joint_moving_alone_takes_the_closed_form_time():
    q0 = ROBOT.home.copy()
    q1 = q0.copy()
    q1[0] += 1.0  # joint 1 alone, 1 rad
    v, a, j = ROBOT.v_max[0], ROBOT.a_max[0], ROBOT.j_max[0]
    expected = _one_joint_rest_to_rest(1.0, v, a, j)
    assert rest_to_rest_s([q0, q1], ROBOT) == pytest.approx(expected, rel=1e-6)
    assert through_s([q0, q1], ROBOT) == pytest.approx(expected, rel=1e-6)


def test_through_a_waypoint_the_bound_is_below_stopping_there():
    q0 = ROBOT.home.copy()
    mid, q1 = q0.copy(), q0.copy()
    mid[0] += 0.5
    q1[0] += 1.0
    v, a, j = ROBOT.v_max[0], ROBOT.a_max[0], ROBOT.j_max[0]
    stop = 2 * _one_joint_rest_to_rest(0.5, v, a, j)
    assert rest_to_rest_s([q0, mid, q1], ROBOT) == pytest.approx(stop, rel=1e-6)
    # passing the middle at speed, the whole move is still no faster than the direct one
    assert through_s([q0, mid, q1], ROBOT) == pytest.approx(
        _one_joint_rest_to_rest(1.0, v, a, j), rel=1e-6)
    # there and back: the direct profile is no move, the legs' velocity bound remains
    assert through_s([q0, q1, q0], ROBOT) == pytest.approx(2.0 / v, rel=1e-9)
    assert through_s([q0, q0], ROBOT) == 0.0 and rest_to_rest_s([q0], ROBOT) == 0.0


def test_the_slowest_joint_sets_the_bound():
    q0 = ROBOT.home.copy()
    q1 = q0 + np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0])  # joint 7 moves 2 rad
    v, a, j = ROBOT.v_max[6], ROBOT.a_max[6], ROBOT.j_max[6]
    assert through_s([q0, q1], ROBOT) == pytest.approx(
        _one_joint_rest_to_rest(2.0, v, a, j), rel=1e-6)
