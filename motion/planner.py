"""The arm's planning, apart from its execution: a pick or a push as a chain of timed segments
(IK, straight lines, ruckig trajectories, collision checks against the cell), from a given
configuration, with no simulator. `motion.executor.Arm` runs the plans in pybullet, and plans
again, from where the cup stopped, the parts that depend on it (the lift, the transfer).

    planner = Planner(robot, layout, ArmSettings())
    plan = planner.plan_pick(q_start, suction_point, place_position, approach=DOWN)
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from motion.cups import LARGE
from motion.robot import Robot
from motion.trajectory import (CartesianLimits, JointLimits, JointSegment, Line, LineSegment,
                               PlanningError, pass_speed, peak_sideways_acceleration)

if TYPE_CHECKING:
    from scenes.cell import CellLayout

DOWN = np.array([0.0, 0.0, -1.0])  # the top-down approach
# Where a lift that cannot keep the tool tilted up to the transfer height turns it down: the
# shares of the way from the pre-pick point's height up to the transfer height tried, highest
# first (the transfer height itself is the straight lift's).
TURN_HEIGHTS = (0.75, 0.5, 0.25, 0.0)


@dataclass(frozen=True)
class ArmSettings:
    speed: float = 1.0  # fraction of the Panda's joint velocity limits (acceleration: speed²...)
    free_line: CartesianLimits = CartesianLimits(0.4, 2.0, 40.0)  # lines with nothing held
    loaded_line: CartesianLimits = CartesianLimits(0.35, 2.0, 40.0)  # lines while holding
    brake_line: CartesianLimits = CartesianLimits(0.4, 10.0, 500.0)  # braking on contact
    guard_speed: float = 0.065  # m/s, the end of the descent
    guard_distance: float = 0.02  # m before the suction point where the guard speed is reached
    max_overshoot: float = 0.03  # m past the suction point where the descent ends
    min_pre_distance: float = 0.05  # m, the shortest descent line before the suction point
    rim_clearance: float = 0.04  # m, the descent line starts at least this high above the rim
    carry_clearance: float = 0.22  # m below the tip kept above every rim during the transfer
    # m kept between a carried object's lowest point and what it passes over, for a pick told
    # how far its object hangs below the cup (the transfer then runs lower)
    carry_margin: float = 0.03
    loaded_speed: float = 0.7  # the transfer's joint limits, relative to `speed`: a held object
    # feels the tool's accelerations
    # A held body hanging below the cup turns the tool's sideways acceleration a into a moment
    # m·a·h about the grasp (h: how far its centre of mass hangs below). A pick told its payload
    # is slowed until that moment stays within this share of the cup's peel moment, the rest
    # being left for the weight of a grasp off the centre of mass.
    inertial_moment_share: float = 0.5
    min_loaded_speed: float = 0.25  # the slowest a payload makes the transfer, relative to `speed`
    # m/s², a bound of the tool's sideways acceleration in a transfer at the Panda's full limits
    # (above the peaks of transfers from across the bin, docs/motion.md); it scales with the
    # square of the speed. A payload it could not peel is not checked.
    full_speed_sideways_bound: float = 25.0
    seal_time: float = 0.10  # s of dwell after contact
    release_time: float = 0.25  # s of dwell after the vacuum is off
    collision_check_dt: float = 0.02  # s between collision checks along joint segments
    lift_threshold: float = 0.02  # m a body must rise during the lift to count as lifted
    # The sideways stroke of a push: brisk, so that a squat object tips over rather than slides
    # (a soap bar stood on edge slid along the bin's floor at 0.1 m/s, and tipped at 0.3)
    push_line: CartesianLimits = CartesianLimits(0.3, 2.0, 40.0)
    push_clearance: float = 0.05  # m above the rim (or the stroke, when higher) where a push's
    # descent starts
    move_threshold: float = 0.01  # m a body's base must move during a push to count as moved


@dataclass(frozen=True)
class Payload:
    """What the cup is expected to carry, for the transfer's accelerations."""

    mass_kg: float
    com_depth_m: float  # how far below the cup's face its centre of mass hangs


@dataclass
class PushPlan:
    """A planned push: from above `start`, straight down to it with the vacuum off, then
    sideways to `end` (the stroke, at the push speed), then straight up. Every segment is
    checked against the cell; what the cup meets inside the bin is the point of the push."""

    start: np.ndarray  # tip position where the stroke begins
    end: np.ndarray
    q_start: np.ndarray
    to_above: JointSegment
    down_line: Line
    stroke_line: Line
    down: LineSegment
    stroke: LineSegment
    planning_time_s: float
    press: bool = False  # a drag: the cup goes down onto the object and strokes pressing on it


@dataclass(frozen=True)
class _PickWay:
    """What a pick's timing is laid along: its IK solutions and its straight lines."""

    p: np.ndarray  # the suction point
    a: np.ndarray  # the approach axis
    place: np.ndarray
    q_start: np.ndarray
    d_pre: float  # from the pre-pick point to the suction point
    descent: Line
    guard_s: float
    entry_line: Line | None
    q_above: np.ndarray  # above the pick at the transfer height (the pre-pick, when vertical)
    turn: bool  # tilted, without an entry line: q_above points the tool down, not tilted
    q_place_above: np.ndarray
    lower_line: Line | None
    transfer_z: float  # the tip's height during the transfer


@dataclass
class PickPlan:
    """A planned pick: every segment of known geometry, ready to run from `q_start`.

    The descent line runs from above the pick (top-down approach) or from the pre-pick point
    (tilted approach, reached by the vertical `entry_line`) to `max_overshoot` past the suction
    point. Segments meet at rest, or at speed where the path runs straight on: the approach flows
    into the first line at `entry_speed`, the lift into the transfer at `exit_speed`, the transfer
    into the lower line at `lower_speed` (ṡ, m/s). Where the arm cannot hold the tilt up to the
    transfer height (near the far wall), there is no entry line: the approach runs in joint space
    to the pre-pick point, and the transfer starts from rest where `turn_up` ends, the tool
    pointing down straight above that point. `turn_up` runs from the pre-pick point, for a lift
    back down the descent line; the lift planned where the cup stops turns higher up."""

    suction_point: np.ndarray
    approach: np.ndarray
    place_position: np.ndarray
    q_start: np.ndarray
    to_above_pick: JointSegment
    entry_line: Line | None  # above the pick → pre-pick, for a tilted approach
    descent_line: Line
    contact_s: float  # arc length of the suction point on descent_line
    guard_s: float  # where the guard speed is reached
    entry_speed: float
    exit_speed: float
    transfer: JointSegment
    lower_line: Line | None  # above the place → place position
    lower_speed: float
    entry: LineSegment | None  # timed: down the entry line
    descent: list[LineSegment]  # timed: fast, then at the guard speed (both stop on contact)
    lower: LineSegment | None  # timed, entered at lower_speed
    transfer_from_rest: JointSegment  # for a lift too short to reach exit_speed
    lower_from_rest: LineSegment | None  # the lower line after transfer_from_rest
    retreat: LineSegment | None
    turn_up: JointSegment | None  # holding: pre-pick → above it, tool turned down (no entry line)
    planning_time_s: float  # wall-clock
    loaded_limits: JointLimits  # the joint limits of everything run while holding
    loaded_speed: float  # those limits relative to the Panda's (ArmSettings.speed included)
    cup: str = LARGE  # the lip whose valve opens (motion.suction.CUPS)
    transfer_z: float = 0.0  # the tip's height during the transfer (m)
    # lowest the tip may dip along the transfer (the carried object clear of the rims); None:
    # not checked, the transfer at the full carry clearance
    carry_floor_z: float | None = None


class Planner:
    """Plans the arm's picks and pushes in the cell `layout` with `settings`; `robot` carries
    the cell's obstacles for its collision checks. `last_plan_error` says why the last plan
    that failed did."""

    def __init__(self, robot: Robot, layout: "CellLayout", settings: ArmSettings | None = None):
        self.robot, self.layout = robot, layout
        self.settings = settings or ArmSettings()
        self.limits = JointLimits.of(robot, self.settings.speed)
        self.last_plan_error = ""

    def plan_pick(self, q_start: np.ndarray, suction_point, place_position, approach=DOWN,
                  payload: Payload | None = None, cup: str = LARGE,
                  hang_m: float | None = None, over_z: float | None = None,
                  peel_nm: float | None = None) -> PickPlan | None:
        """Plan a pick from `q_start`; None when some part of it is
        unreachable or would hit the cell (the reason is in `last_plan_error`). With a
        `payload`, the transfer is slowed as far as its accelerations would peel the lip
        (`peel_nm`, the `cup`'s: `ArmSettings.inertial_moment_share`). Told how far the held object can reach below
        the cup (`hang_m`), the transfer runs only as high as `transfer_height` says, keeping
        that much plus `carry_margin` over the rims and `over_z` (what stands higher, if
        anything) all along its way; where it cannot, at the full carry clearance."""
        p = _vector(suction_point, "suction_point")
        place = _vector(place_position, "place_position")
        a = _vector(approach, "approach")
        norm = float(np.linalg.norm(a))
        if norm < 1e-9:
            raise ValueError("approach must be a non-zero direction")
        a = a / norm
        start = time.perf_counter()
        heights = [self.transfer_height()]
        if hang_m is not None:
            low = self.transfer_height(hang_m, over_z)
            if low < heights[0] - 1e-6:
                heights.insert(0, low)
        for z in heights:
            floor = None if z == heights[-1] else z - self.settings.carry_margin / 2
            try:
                plan = self._plan_pick_at(q_start, p, place, a, payload, peel_nm, z, floor)
                break
            except PlanningError as err:
                self.last_plan_error = str(err)
        else:
            return None
        plan = replace(plan, cup=cup)
        plan.planning_time_s = time.perf_counter() - start
        self.last_plan_error = ""
        return plan

    def _plan_pick_at(self, q_start: np.ndarray, p: np.ndarray, place: np.ndarray, a: np.ndarray,
                      payload: Payload | None, peel: float | None, z_transfer: float,
                      carry_floor_z: float | None) -> PickPlan:
        """The pick with its transfer at `z_transfer`, never dipping below `carry_floor_z`."""
        way = self._pick_way(q_start, p, place, a, z_transfer)

        def timed(speed: float) -> PickPlan:
            return self._timed_pick(way, speed, carry_floor_z)

        plan = timed(self.settings.speed * self.settings.loaded_speed)
        if payload is not None:
            plan = self._slowed_for(payload, plan, timed, peel)
        return plan

    def _slowed_for(self, payload: Payload, plan: PickPlan, at: Callable[[float], PickPlan],
                    peel: float | None) -> PickPlan:
        """The plan again, `at` a lower loaded speed, while the transfer's peak sideways
        acceleration would give the payload more than its share of the cup's peel moment.
        Accelerations scale with the square of a uniform slow-down, so each step slows by the
        square root of the excess; ruckig's profile changes a little with its limits, hence the
        check again."""
        s = self.settings
        lever = payload.mass_kg * payload.com_depth_m  # kg·m
        if peel is None or lever <= 0.0:
            return plan
        allowed = s.inertial_moment_share * peel / lever  # m/s²
        if s.full_speed_sideways_bound * plan.loaded_speed ** 2 <= allowed:
            return plan
        slowest = s.speed * s.min_loaded_speed
        for _ in range(3):
            peak = peak_sideways_acceleration(self.robot, plan.transfer)
            if peak <= allowed * 1.02 or plan.loaded_speed <= slowest + 1e-9:
                break
            speed = max(slowest, plan.loaded_speed * math.sqrt(allowed / peak))
            plan = at(speed)
        return plan

    def _pick_way(self, q_start: np.ndarray, p: np.ndarray, place: np.ndarray, a: np.ndarray,
                  z_transfer: float) -> _PickWay:
        """The untimed part of a pick: its IK and its straight lines."""
        s, robot = self.settings, self.robot
        # pre-pick: back along the approach axis until above the rim (at least min_pre_distance)
        d_pre = s.min_pre_distance
        if a[2] < -1e-6:
            d_pre = max(d_pre, (self._rim_below(p) + s.rim_clearance - p[2]) / -a[2])
        vertical = float(a @ DOWN) > math.cos(math.radians(1.0))
        if vertical:  # one straight line from the transfer height down
            d_pre = max(d_pre, z_transfer - p[2])
        p_pre = p - d_pre * a
        q_pre = robot.ik(_pose(p_pre, a), q_start, free_yaw=True)
        if q_pre is None:
            raise PlanningError(f"pre-pick {np.round(p_pre, 3)} is unreachable")
        descent = Line(robot, q_pre, p + s.max_overshoot * a,
                       collision_free_length=max(d_pre - 0.005, 0.0))
        guard_s = max(d_pre - s.guard_distance, 0.0)
        entry_line, q_above, turn = None, q_pre, False
        if not vertical and z_transfer > p_pre[2] + 1e-3:
            p_above = np.array([p_pre[0], p_pre[1], z_transfer])
            try:
                entry_line = Line(robot, q_pre, p_above)
                q_above = entry_line.q(entry_line.length)
            except PlanningError as err:
                # Near the far wall the arm can tilt the tool at the pre-pick point but not keep
                # it tilted all the way up: it turns the tool in joint space instead.
                q_above = robot.ik(_pose(p_above, DOWN), q_pre, free_yaw=True)
                if q_above is None:
                    raise PlanningError(f"{err}; straight above the pre-pick point, "
                                        f"{np.round(p_above, 3)} is unreachable") from None
                turn = True
        # above the place, top-down, and the lower line
        p_place_above = np.array([place[0], place[1], max(z_transfer, place[2])])
        q_place_above = robot.ik(_pose(p_place_above, DOWN), q_above, free_yaw=True)
        if q_place_above is None:
            raise PlanningError(f"above the place position {np.round(p_place_above, 3)} is "
                                "unreachable")
        lower_line = None
        if p_place_above[2] - place[2] > 1e-3:
            lower_line = Line(robot, q_place_above, place)
        return _PickWay(p, a, place, q_start, d_pre, descent, guard_s, entry_line, q_above,
                        turn, q_place_above, lower_line, z_transfer)

    def _timed_pick(self, way: _PickWay, loaded_speed: float,
                    carry_floor_z: float | None = None) -> PickPlan:
        """The pick along `way`, with the joint limits of everything run while holding at
        `loaded_speed` of the Panda's, its transfer kept above `carry_floor_z`."""
        s = self.settings
        loaded_limits = JointLimits.of(self.robot, loaded_speed)
        free = s.free_line.scaled(s.speed)
        loaded = s.loaded_line.scaled(s.speed)
        entry_line, lower_line = way.entry_line, way.lower_line
        first = entry_line or way.descent  # the line the approach runs into, and the lift leaves by
        s_above = first.length if entry_line is not None else 0.0
        heading = 1.0 if entry_line is not None else -1.0  # ṡ's sign when leaving upwards
        run_in = way.guard_s if entry_line is None else first.length
        entry_speed = pass_speed(first.s_limits(self.limits, free), run_in)
        run_out = max(way.guard_s - s.guard_distance, 0.0) if entry_line is None else first.length
        exit_speed = pass_speed(first.s_limits(loaded_limits, loaded), run_out)
        lower_speed = self._lower_pass_speed(lower_line, loaded_limits)
        to_above, _, stopped = self._joint_segment(
            "approach", (way.q_start, 0.0), (first, s_above, -heading * entry_speed), self.limits)
        entry_speed = 0.0 if stopped else entry_speed
        transfer = None
        if not way.turn:
            transfer, stopped_out, stopped_in = self._joint_segment(
                "transfer", (first, s_above, heading * exit_speed), (lower_line, 0.0, lower_speed)
                if lower_line is not None else (way.q_place_above, 0.0), loaded_limits,
                carry_floor_z)
            exit_speed = 0.0 if stopped_out else exit_speed
            lower_speed = 0.0 if stopped_in else lower_speed
        from_rest, lower_speed_after_rest = self._transfer_from_rest(way, loaded_limits,
                                                                     carry_floor_z)
        turn_up = None
        if way.turn:  # the lift turns the tool down in joint space; the transfer starts at rest
            turn_up, _, _ = self._joint_segment("lift", (way.descent.q(0.0), 0.0),
                                                (way.q_above, 0.0), loaded_limits)
            transfer, exit_speed, lower_speed = from_rest, 0.0, lower_speed_after_rest
        entry, timed = self._descent_segments(way, entry_speed)
        lower, lower_from_rest, retreat = self._lowering(lower_line, loaded_limits, lower_speed,
                                                         lower_speed_after_rest)
        return PickPlan(way.p, way.a, way.place, way.q_start, to_above, entry_line, way.descent,
                        way.d_pre, way.guard_s, entry_speed, exit_speed, transfer, lower_line,
                        lower_speed, entry, timed, lower, from_rest, lower_from_rest, retreat,
                        turn_up, 0.0, loaded_limits, loaded_speed, transfer_z=way.transfer_z,
                        carry_floor_z=carry_floor_z)

    def _lower_pass_speed(self, lower_line: Line | None, loaded_limits: JointLimits) -> float:
        """The speed the transfer may hand over to the lowering line at (0 without one)."""
        if lower_line is None:
            return 0.0
        loaded = self.settings.loaded_line.scaled(self.settings.speed)
        return pass_speed(lower_line.s_limits(loaded_limits, loaded), lower_line.length)

    def _transfer_from_rest(self, way: _PickWay, loaded_limits: JointLimits,
                            carry_floor_z: float | None) -> tuple[JointSegment, float]:
        """The transfer for a lift too short to reach its exit speed, from rest above the
        pick; and the speed it hands over to the lowering at."""
        lower_speed = self._lower_pass_speed(way.lower_line, loaded_limits)
        end = ((way.lower_line, 0.0, lower_speed) if way.lower_line is not None
               else (way.q_place_above, 0.0))
        from_rest, _, rest_in = self._joint_segment("transfer", (way.q_above, 0.0), end,
                                                    loaded_limits, carry_floor_z)
        return from_rest, 0.0 if rest_in else lower_speed

    def _descent_segments(self, way: _PickWay, entry_speed: float
                          ) -> tuple[LineSegment | None, list[LineSegment]]:
        """The timed descent, which does not depend on where the cup touches: the tilted
        approach's run down to the pre-pick point (None top-down), then the fast part and the
        part at the guard speed."""
        s = self.settings
        free = s.free_line.scaled(s.speed)
        entry, v_in = None, entry_speed
        if way.entry_line is not None:
            entry = LineSegment.plan("descend", way.entry_line, way.entry_line.length, 0.0,
                                     way.entry_line.s_limits(self.limits, free),
                                     v_from=-entry_speed)
            v_in = 0.0
        descent, guard_s = way.descent, way.guard_s
        fast = descent.s_limits(self.limits, free)
        guard = min(s.guard_speed, fast[0])
        timed = []
        if guard_s > 1e-4:
            timed.append(LineSegment.plan("descend", descent, 0.0, guard_s, fast, v_from=v_in,
                                          v_to=guard))
        timed.append(LineSegment.plan("descend", descent, guard_s, descent.length,
                                      (guard, fast[1], fast[2]), v_from=guard if timed else v_in))
        return entry, timed

    def _lowering(self, lower_line: Line | None, loaded_limits: JointLimits, lower_speed: float,
                  lower_speed_after_rest: float) -> tuple:
        """The lowering into the destination (after a transfer at speed, and after one from
        rest) and the retreat back up its line; all None without a lowering line."""
        if lower_line is None:
            return None, None, None
        s = self.settings
        lim = lower_line.s_limits(loaded_limits, s.loaded_line.scaled(s.speed))
        lower = LineSegment.plan("lower", lower_line, 0.0, lower_line.length, lim,
                                 v_from=lower_speed)
        lower_from_rest = LineSegment.plan("lower", lower_line, 0.0, lower_line.length, lim,
                                           v_from=lower_speed_after_rest)
        retreat = LineSegment.plan("retreat", lower_line, lower_line.length, 0.0,
                                   lower_line.s_limits(self.limits, s.free_line.scaled(s.speed)))
        return lower, lower_from_rest, retreat

    def _joint_segment(self, name: str, start: tuple, end: tuple, limits: JointLimits,
                       tip_above: float | None = None) -> tuple[JointSegment, bool, bool]:
        """A checked joint segment between two boundaries, each (q, 0.0) at rest or (line, s, ṡ):
        the point s of a line, left or entered at speed ṡ; the tip kept above `tip_above`, if
        given. When a moving boundary makes ruckig fail or the arm collide, it is brought to
        rest: returns (segment, start brought to rest, end brought to rest)."""
        def state(b, rest):
            if len(b) == 2:
                return np.asarray(b[0], dtype=float), None, None
            q, qd, qdd = b[0].joint_state(b[1], b[2])
            return (q, None, None) if rest or b[2] == 0.0 else (q, qd, qdd)

        moving = (len(start) == 3 and start[2] != 0.0, len(end) == 3 and end[2] != 0.0)
        error = PlanningError(f"{name}: no segment")
        for rest0, rest1 in ((False, False), (True, False), (False, True), (True, True)):
            if (rest0 and not moving[0]) or (rest1 and not moving[1]):
                continue
            q0, v0, a0 = state(start, rest0)
            q1, v1, a1 = state(end, rest1)
            try:
                seg = JointSegment.plan(name, q0, q1, limits, self.robot, v_from=v0, a_from=a0,
                                        v_to=v1, a_to=a1)
                self._check_segment(seg, tip_above)
            except PlanningError as err:
                error = err
                continue
            return seg, rest0 and moving[0], rest1 and moving[1]
        raise error

    def vertical_lift(self, plan: PickPlan, q_stop: np.ndarray):
        """([(line, s_from, s_to, ṡ at the end)], transfer, lower segment): straight up from
        q_stop to the transfer height, running on into a transfer; Nones if there is none."""
        s = self.settings
        loaded = s.loaded_line.scaled(s.speed)
        z_transfer = plan.transfer_z
        p = self.robot.fk(q_stop)[:3, 3]
        if z_transfer - p[2] < 1e-3:
            return None, None, None
        try:
            up = Line(self.robot, q_stop, np.array([p[0], p[1], z_transfer]))
            v_exit = pass_speed(up.s_limits(plan.loaded_limits, loaded), up.length)
            transfer, stopped, lower = self.transfer_from(plan, (up, up.length, v_exit))
        except PlanningError:
            return None, None, None
        return [(up, 0.0, up.length, 0.0 if stopped else v_exit)], transfer, lower

    def transfer_from(self, plan: PickPlan, start: tuple):
        """(transfer, start brought to rest, lower segment): the plan's transfer and lower line
        again, from another boundary `start` ((q, 0.0) at rest or (line, s, ṡ))."""
        s = self.settings
        low = plan.lower_line
        end = (low, 0.0, plan.lower_speed) if low is not None else (plan.transfer.end, 0.0)
        transfer, stopped, stopped_in = self._joint_segment("transfer", start, end,
                                                            plan.loaded_limits,
                                                            plan.carry_floor_z)
        lower = None
        if low is not None:
            lower = LineSegment.plan("lower", low, 0.0, low.length,
                                     low.s_limits(plan.loaded_limits,
                                                  s.loaded_line.scaled(s.speed)),
                                     v_from=0.0 if stopped_in else plan.lower_speed)
        return transfer, stopped, lower

    def turning_lift(self, plan: PickPlan, q_stop: np.ndarray):
        """([(line, s_from, s_to, 0.0)], turn, transfer, lower segment) for a plan that turns
        the tool (no entry line): straight up from q_stop, still tilted, as high as the arm can
        hold the tilt (tried at TURN_HEIGHTS of the way from the pre-pick point's height to the
        transfer height), then a joint segment turning the tool down straight above, at the
        transfer height, where the transfer starts from rest; Nones if there is none. Turning
        high keeps the held object clear of the rim and its neighbours as it swings; retracing
        the tilted descent instead drags it sideways, towards the wall the tilt leans away
        from."""
        robot = self.robot
        z_transfer = plan.transfer_z
        p = robot.fk(q_stop)[:3, 3]
        z_pre = plan.descent_line.p0[2]
        for share in TURN_HEIGHTS:
            z = z_pre + share * (z_transfer - z_pre)
            try:
                segs, q_top = [], q_stop
                if z - p[2] > 1e-3:
                    up = Line(robot, q_stop, np.array([p[0], p[1], z]))
                    segs, q_top = [(up, 0.0, up.length, 0.0)], up.q(up.length)
                q_above = robot.ik(_pose(np.array([p[0], p[1], z_transfer]), DOWN), q_top,
                                   free_yaw=True)
                if q_above is None:
                    continue
                turn, _, _ = self._joint_segment("lift", (q_top, 0.0), (q_above, 0.0),
                                                 plan.loaded_limits)
                transfer, _, lower = self.transfer_from(plan, (q_above, 0.0))
            except PlanningError:
                continue
            return segs, turn, transfer, lower
        return None, None, None, None

    def transfer_height(self, hang_m: float | None = None, over_z: float | None = None
                        ) -> float:
        """The tip's height during a transfer: `carry_clearance` above the highest rim; for an
        object reaching `hang_m` below the cup, that much plus `carry_margin` above the highest
        rim or `over_z`, whichever is higher, when that is lower."""
        rim = max(box.rim_z for box in self.layout.containers)
        full = rim + self.settings.carry_clearance
        if hang_m is None:
            return full
        return min(full, max(rim, over_z or rim) + max(hang_m, 0.0) + self.settings.carry_margin)

    def _rim_below(self, p: np.ndarray) -> float:
        """Rim height of the container whose opening holds p's (x, y); the table's top if none."""
        rims = [box.rim_z for box in self.layout.containers if box.contains_xy(p[:2])]
        return max(rims) if rims else 0.0

    def _check_segment(self, seg: JointSegment, tip_above: float | None = None) -> None:
        ts = [*np.arange(0.0, seg.duration, self.settings.collision_check_dt), seg.duration]
        qs = seg.positions(ts)
        hit = self.robot.first_collision(qs)
        if hit is not None:
            raise PlanningError(f"{seg.name}: the arm would hit the cell at t = {ts[hit]:.2f} s")
        if tip_above is not None:
            low = float(self.robot.fk_many(np.asarray(qs))[0][:, 2].min())
            if low < tip_above:
                raise PlanningError(f"{seg.name}: the tip would dip to {low:.3f} m, below "
                                    f"{tip_above:.3f} m")

    def plan_push(self, q_start: np.ndarray, start, end, press: bool = False
                  ) -> PushPlan | None:
        """Plan a push from `q_start`: the cup, pointing down, goes down
        to `start` and moves horizontally to `end` (both tip positions, m, at one height); None
        when some part is unreachable or would hit the cell (the reason in `last_plan_error`).
        `press`: a drag, whose start lies just under an object's top; the descent goes on
        through the cup's contact with it, so that the stroke pulls the top along by friction."""
        p0, p1 = _vector(start, "start"), _vector(end, "end")
        if abs(p1[2] - p0[2]) > 1e-6:
            raise ValueError("a push's stroke is horizontal: start and end need the same height")
        if float(np.linalg.norm(p1 - p0)) < 1e-3:
            raise ValueError("a push's stroke must be at least 1 mm long")
        t0 = time.perf_counter()
        s, robot = self.settings, self.robot
        free, stroke_limits = s.free_line.scaled(s.speed), s.push_line.scaled(s.speed)
        try:
            z_above = max(self._rim_below(p0), p0[2]) + s.push_clearance
            q_above = robot.ik(_pose(np.array([p0[0], p0[1], z_above]), DOWN), q_start,
                               free_yaw=True)
            if q_above is None:
                raise PlanningError(f"push: above the start {np.round(p0, 3)} is unreachable")
            down_line = Line(robot, q_above, p0)
            stroke_line = Line(robot, down_line.q(down_line.length), p1)
            to_above, _, _ = self._joint_segment("approach", (q_start, 0.0), (q_above, 0.0),
                                                 self.limits)
            down = LineSegment.plan("descend", down_line, 0.0, down_line.length,
                                    down_line.s_limits(self.limits, free))
            stroke = LineSegment.plan("push", stroke_line, 0.0, stroke_line.length,
                                      stroke_line.s_limits(self.limits, stroke_limits))
        except PlanningError as err:
            self.last_plan_error = str(err)
            return None
        self.last_plan_error = ""
        return PushPlan(p0, p1, q_start, to_above, down_line, stroke_line, down, stroke,
                        time.perf_counter() - t0, press)

    def plan_to(self, q_from: np.ndarray, q_goal, name: str = "move") -> JointSegment | None:
        """A checked joint segment from q_from to q_goal, or None."""
        try:
            seg = JointSegment.plan(name, np.asarray(q_from, dtype=float), np.asarray(q_goal, dtype=float), self.limits,
                                    self.robot)
            self._check_segment(seg)
        except PlanningError as err:
            self.last_plan_error = str(err)
            return None
        return seg


def _vector(v, name: str) -> np.ndarray:
    try:
        v = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers (x, y, z in m)") from None
    if v.shape != (3,):
        raise ValueError(f"{name} must be 3 numbers (x, y, z in m), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} has NaN or infinite entries: {v.tolist()}")
    return v


def _pose(position: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """A pose at `position` whose z axis is `axis` (the yaw about it arbitrary)."""
    z = axis / np.linalg.norm(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, position
    return T
