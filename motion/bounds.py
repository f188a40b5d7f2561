"""How far a motion is from what the arm could physically do: lower bounds on the time of any
motion through the same configurations under the same joint limits (the Panda's published ones,
by default), to set beside the executed time.

- `rest_to_rest_s`: the time-optimal profiles (ruckig) between consecutive configurations, at
  rest at each: what the same waypoints cost when the arm stops at every one.
- `through_s`: a bound on any motion from rest at the first configuration through the others,
  in order, to rest at the last: no joint outruns its velocity limit between two of them, and
  no motion from the first to the last beats the time-optimal profile between those two.
"""
from __future__ import annotations

import numpy as np

from motion.robot import Robot
from motion.trajectory import JointLimits, JointSegment

MOVE_EPS_RAD = 1e-6  # a leg shorter than this in every joint is no move


def _legs(qs) -> list[tuple[np.ndarray, np.ndarray]]:
    qs = [np.asarray(q, dtype=float) for q in qs]
    return [(a, b) for a, b in zip(qs, qs[1:]) if np.abs(b - a).max() > MOVE_EPS_RAD]


def rest_to_rest_s(qs, robot: Robot, limits: JointLimits | None = None) -> float:
    """Seconds of the time-optimal rest-to-rest profiles between consecutive configurations."""
    limits = limits or JointLimits.of(robot)
    return float(sum(JointSegment.plan("bound", a, b, limits, robot).duration
                     for a, b in _legs(qs)))


def through_s(qs, robot: Robot, limits: JointLimits | None = None) -> float:
    """A lower bound (s) on any motion from rest at qs[0] through qs[1:-1] to rest at qs[-1]."""
    limits = limits or JointLimits.of(robot)
    legs = _legs(qs)
    if not legs:
        return 0.0
    by_velocity = sum(float(np.max(np.abs(b - a) / limits.velocity)) for a, b in legs)
    first, last = np.asarray(qs[0], dtype=float), np.asarray(qs[-1], dtype=float)
    direct = (JointSegment.plan("bound", first, last, limits, robot).duration
              if np.abs(last - first).max() > MOVE_EPS_RAD else 0.0)
    return float(max(by_velocity, direct))
