"""The arm in the cell: plans a pick as a chain of segments and runs it in the simulator.

A pick, for a suction point p, an approach axis a (the direction the cup moves into the surface)
and a place position:

    approach   joint segment from the current configuration to above the pick (transfer height)
    descend    straight down to the pre-pick point p − d·a above the source bin's rim, then along
               a towards p: fast, slowing to the guard speed `guard_distance` before p, and at the
               guard speed up to `max_overshoot` past p; the vacuum is on; stops on the cup's first
               contact (pybullet contact points), or at the end of its travel
    seal       holds still for `seal_time` while the vacuum builds
    lift       back along the descent line (top-down), or straight up from where the cup stopped
               (tilted), to the transfer height; near the far wall, where the arm cannot hold a
               tilted tool that high, straight up as high as it can, then a joint segment
               turning the tool down, straight above
    transfer   joint segment to above the place position (with everything else run while
               holding, slowed for a heavy payload the plan was told of: `Payload`)
    lower      straight down to the place position
    release    vacuum off, holds still for `release_time`
    retreat    straight back up to the transfer height

A push (for an object the cup cannot seal on, to tip it over onto a face it can):

    approach   joint segment to above the stroke's start
    descend    straight down to the start, vacuum off; stops at anything touched (no stroke then)
    push       straight and horizontal to the stroke's end at the push speed; stops when a part
               of the arm other than the cup strikes something
    settle     holds still while what was pushed comes to rest
    retreat    straight back up

Joint segments are ruckig trajectories; straight lines are Cartesian paths timed by ruckig
(`motion.trajectory`). Each simulation step sends the trajectory's joint positions to pybullet's
position motors, whose effort is limited to the Panda's joint torques. The suction cup is
simulated by `SuctionGripper`. Everything downstream of the plan (contact, seal, what is lifted,
what falls) comes from pybullet.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import pybullet as pb

from motion.collision import obstacles_from_pybullet
from motion.robot import Robot, RobotBody
from motion.suction import LARGE, SuctionEvent, SuctionGripper, SuctionSettings
from motion.trajectory import (CartesianLimits, HoldSegment, JointLimits, JointSegment, Line,
                               LineSegment, PlanningError, Segment, pass_speed,
                               peak_sideways_acceleration)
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
class StageRecord:
    """One stage of an executed motion."""

    name: str
    duration_s: float  # simulated time
    held: int | None  # body sealed to the cup at the end of the stage
    tracking_max_mm: float  # largest distance of the tip from the planned tip
    events: list[SuctionEvent] = field(default_factory=list)
    q_end: np.ndarray | None = None  # the planned configuration where the stage ended


@dataclass
class PickRecord:
    """What happened when a pick plan was executed (from the simulator)."""

    stages: list[StageRecord]
    contact: bool  # the cup touched something during the descent
    contact_body: int | None  # what the cup touched first
    stopped_by: str  # "contact" (of the cup), "arm" (another part of the arm struck something
    # before the cup touched anything), or "travel" (the descent ran its full length)
    struck_body: int | None  # what the arm struck, when stopped_by is "arm"
    stop_offset_m: float  # where the cup stopped along the approach axis, from the suction point
    # (negative: before it, the surface was higher than expected)
    sealed: bool  # a seal formed on some body
    sealed_body: int | None
    held_after_lift: int | None
    lifted: tuple[int, ...]  # bodies that rose with the tool during the lift (held one included)
    released: int | None  # the body let go at the place position (None: nothing held there)
    motion_time_s: float
    tracking_max_mm: float

    @property
    def held(self) -> dict[str, int | None]:
        """Stage name → body held at its end."""
        return {s.name: s.held for s in self.stages}

    @property
    def waypoints(self) -> list[np.ndarray]:
        """The configurations the motion passed, in order: where each stage ended."""
        return [s.q_end for s in self.stages if s.q_end is not None]

    @property
    def events(self) -> list[tuple[str, SuctionEvent]]:
        return [(s.name, e) for s in self.stages for e in s.events]


@dataclass
class MotionRecord:
    duration_s: float
    tracking_max_mm: float
    held: int | None


@dataclass
class PushRecord:
    """What happened when a push plan was executed (from the simulator)."""

    stages: list[StageRecord]
    stopped_by: str  # "travel" (the stroke ran its length), "descent" (something was in the way
    # of the way down: no push was made), or "arm" (a part other than the cup struck something
    # during the stroke)
    pushed_m: float  # length of the stroke run
    moved: tuple[int, ...]  # bodies whose base moved by more than `move_threshold`
    motion_time_s: float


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


class Arm:
    """The Panda with its suction cup in a pybullet client of the cell.

    `can_seal(body_id)` says whether the cup can seal on a body (porous or mesh objects cannot);
    all bodies can when None. `static_ids` are the bodies the arm must not hit (the table and the
    containers); None takes every static body present in the client (build the cell first).
    `step` advances the simulation by one time step (default: pybullet's stepSimulation); pass the
    world's own stepper to keep its clock.
    """

    def __init__(self, client: int, layout: CellLayout | None = None,
                 can_seal: Callable[[int], bool] | None = None,
                 settings: ArmSettings | None = None,
                 suction: SuctionSettings | None = None,
                 static_ids: list[int] | None = None,
                 step: Callable[[], None] | None = None):
        self.client = client
        # one simulation step; the world's own stepper keeps its clock right
        self._step = step or (lambda: pb.stepSimulation(physicsClientId=client))
        self.layout = layout or CellLayout()
        self.settings = settings or ArmSettings()
        if static_ids is None:
            static_ids = _static_bodies(client)
            if not static_ids:
                raise ValueError("the client has no static bodies: build the cell first, or pass "
                                 "static_ids=[] to plan without obstacles")
        self.static_ids = list(static_ids)
        self.robot = Robot(self.layout.arm_base_pose, obstacles_from_pybullet(client, static_ids))
        self.body: RobotBody = self.robot.load_into(client)
        self.dt = float(pb.getPhysicsEngineParameters(physicsClientId=client)["fixedTimeStep"])
        self.gripper = SuctionGripper(client, self.body, can_seal, suction, self.dt)
        self.limits = JointLimits.of(self.robot, self.settings.speed)
        self.last_plan_error = ""
        self.trace: list[np.ndarray] | None = None  # a list: every commanded q is appended
        self._offset = self.dt  # time into the next segment of its first sample
        self._hold(self.robot.home)

    # State -------------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        states = pb.getJointStates(self.body.body_id, self.body.joint_indices,
                                   physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def tip_position(self) -> np.ndarray:
        return np.asarray(pb.getLinkState(self.body.body_id, self.body.tip_link,
                                          computeForwardKinematics=True,
                                          physicsClientId=self.client)[4])

    def reset(self, q=None) -> None:
        """Teleport the arm to q (home when None) at rest, vacuum off (between episodes)."""
        self.gripper.release()
        q = self.robot.home if q is None else np.asarray(q, dtype=float)
        for j, qj in zip(self.body.joint_indices, q):
            pb.resetJointState(self.body.body_id, j, float(qj), 0.0, physicsClientId=self.client)
        self._offset = self.dt
        self._hold(q)

    # Planning ----------------------------------------------------------------------------------
    def plan_pick(self, suction_point, place_position, approach=DOWN,
                  payload: Payload | None = None, cup: str = LARGE,
                  hang_m: float | None = None, over_z: float | None = None
                  ) -> PickPlan | None:
        """Plan a pick from the arm's present configuration; None when some part of it is
        unreachable or would hit the cell (the reason is in `last_plan_error`). With a
        `payload`, the transfer is slowed as far as its accelerations would peel the `cup`'s
        lip (`ArmSettings.inertial_moment_share`). Told how far the held object can reach below
        the cup (`hang_m`), the transfer runs only as high as `transfer_height` says, keeping
        that much plus `carry_margin` over the rims and `over_z` (what stands higher, if
        anything) all along its way; where it cannot, at the full carry clearance."""
        zone = self.gripper.settings.zone(cup)  # ValueError for an unknown cup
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
                plan = self._plan_pick_at(p, place, a, payload, zone.max_moment_nm, z, floor)
                break
            except PlanningError as err:
                self.last_plan_error = str(err)
        else:
            return None
        plan = replace(plan, cup=cup)
        plan.planning_time_s = time.perf_counter() - start
        self.last_plan_error = ""
        return plan

    def _plan_pick_at(self, p: np.ndarray, place: np.ndarray, a: np.ndarray,
                      payload: Payload | None, peel: float | None, z_transfer: float,
                      carry_floor_z: float | None) -> PickPlan:
        """The pick with its transfer at `z_transfer`, never dipping below `carry_floor_z`."""
        way = self._pick_way(p, place, a, z_transfer)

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

    def _pick_way(self, p: np.ndarray, place: np.ndarray, a: np.ndarray,
                  z_transfer: float) -> _PickWay:
        """The untimed part of a pick: its IK and its straight lines."""
        s, robot = self.settings, self.robot
        q_start = self.q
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
        s, robot = self.settings, self.robot
        loaded_limits = JointLimits.of(robot, loaded_speed)
        free = s.free_line.scaled(s.speed)
        loaded = s.loaded_line.scaled(s.speed)
        p, a, place, q_start, d_pre = way.p, way.a, way.place, way.q_start, way.d_pre
        descent, guard_s, entry_line = way.descent, way.guard_s, way.entry_line
        q_above, q_place_above, lower_line = way.q_above, way.q_place_above, way.lower_line
        first = entry_line or descent  # the line the approach runs into, and the lift leaves by
        s_above = first.length if entry_line is not None else 0.0
        heading = 1.0 if entry_line is not None else -1.0  # ṡ's sign when leaving upwards
        run_in = guard_s if entry_line is None else first.length
        entry_speed = pass_speed(first.s_limits(self.limits, free), run_in)
        run_out = max(guard_s - s.guard_distance, 0.0) if entry_line is None else first.length
        exit_speed = pass_speed(first.s_limits(loaded_limits, loaded), run_out)
        lower_speed = 0.0
        if lower_line is not None:
            lower_speed = pass_speed(lower_line.s_limits(loaded_limits, loaded),
                                     lower_line.length)
        to_above, _, stopped = self._joint_segment(
            "approach", (q_start, 0.0), (first, s_above, -heading * entry_speed), self.limits)
        entry_speed = 0.0 if stopped else entry_speed
        transfer = None
        if not way.turn:
            transfer, stopped_out, stopped_in = self._joint_segment(
                "transfer", (first, s_above, heading * exit_speed), (lower_line, 0.0, lower_speed)
                if lower_line is not None else (q_place_above, 0.0), loaded_limits,
                carry_floor_z)
            exit_speed = 0.0 if stopped_out else exit_speed
            lower_speed = 0.0 if stopped_in else lower_speed
        # the transfer for a lift too short to reach exit_speed: from rest
        lower_speed_after_rest = 0.0
        if lower_line is not None:
            lower_speed_after_rest = pass_speed(lower_line.s_limits(loaded_limits, loaded),
                                                lower_line.length)
            end = (lower_line, 0.0, lower_speed_after_rest)
        else:
            end = (q_place_above, 0.0)
        from_rest, _, rest_in = self._joint_segment("transfer", (q_above, 0.0), end,
                                                    loaded_limits, carry_floor_z)
        if rest_in:
            lower_speed_after_rest = 0.0
        turn_up = None
        if way.turn:  # the lift turns the tool down in joint space; the transfer starts at rest
            turn_up, _, _ = self._joint_segment("lift", (descent.q(0.0), 0.0), (q_above, 0.0),
                                                loaded_limits)
            transfer, exit_speed, lower_speed = from_rest, 0.0, lower_speed_after_rest
        # every timed part that does not depend on where the cup touches
        entry = None
        v_in = entry_speed
        if entry_line is not None:
            entry = LineSegment.plan("descend", entry_line, entry_line.length, 0.0,
                                     entry_line.s_limits(self.limits, free), v_from=-entry_speed)
            v_in = 0.0
        fast = descent.s_limits(self.limits, free)
        guard = min(s.guard_speed, fast[0])
        timed = []
        if guard_s > 1e-4:
            timed.append(LineSegment.plan("descend", descent, 0.0, guard_s, fast, v_from=v_in,
                                          v_to=guard))
        timed.append(LineSegment.plan("descend", descent, guard_s, descent.length,
                                      (guard, fast[1], fast[2]), v_from=guard if timed else v_in))
        lower = lower_from_rest = retreat = None
        if lower_line is not None:
            lim = lower_line.s_limits(loaded_limits, loaded)
            lower = LineSegment.plan("lower", lower_line, 0.0, lower_line.length, lim,
                                     v_from=lower_speed)
            lower_from_rest = LineSegment.plan("lower", lower_line, 0.0, lower_line.length, lim,
                                               v_from=lower_speed_after_rest)
            retreat = LineSegment.plan("retreat", lower_line, lower_line.length, 0.0,
                                       lower_line.s_limits(self.limits, free))
        return PickPlan(p, a, place, q_start, to_above, entry_line, descent, d_pre, guard_s,
                        entry_speed, exit_speed, transfer, lower_line, lower_speed, entry, timed,
                        lower, from_rest, lower_from_rest, retreat, turn_up, 0.0,
                        loaded_limits, loaded_speed, transfer_z=way.transfer_z,
                        carry_floor_z=carry_floor_z)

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

    def _vertical_lift(self, plan: PickPlan, q_stop: np.ndarray):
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
            transfer, stopped, lower = self._transfer_from(plan, (up, up.length, v_exit))
        except PlanningError:
            return None, None, None
        return [(up, 0.0, up.length, 0.0 if stopped else v_exit)], transfer, lower

    def _transfer_from(self, plan: PickPlan, start: tuple):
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

    def _turning_lift(self, plan: PickPlan, q_stop: np.ndarray):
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
                transfer, _, lower = self._transfer_from(plan, (q_above, 0.0))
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
            low = min(float(self.robot.fk(q)[2, 3]) for q in qs)
            if low < tip_above:
                raise PlanningError(f"{seg.name}: the tip would dip to {low:.3f} m, below "
                                    f"{tip_above:.3f} m")

    def plan_push(self, start, end, press: bool = False) -> PushPlan | None:
        """Plan a push from the arm's present configuration: the cup, pointing down, goes down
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
            q_above = robot.ik(_pose(np.array([p0[0], p0[1], z_above]), DOWN), self.q,
                               free_yaw=True)
            if q_above is None:
                raise PlanningError(f"push: above the start {np.round(p0, 3)} is unreachable")
            down_line = Line(robot, q_above, p0)
            stroke_line = Line(robot, down_line.q(down_line.length), p1)
            to_above, _, _ = self._joint_segment("approach", (self.q, 0.0), (q_above, 0.0),
                                                 self.limits)
            down = LineSegment.plan("descend", down_line, 0.0, down_line.length,
                                    down_line.s_limits(self.limits, free))
            stroke = LineSegment.plan("push", stroke_line, 0.0, stroke_line.length,
                                      stroke_line.s_limits(self.limits, stroke_limits))
        except PlanningError as err:
            self.last_plan_error = str(err)
            return None
        self.last_plan_error = ""
        return PushPlan(p0, p1, self.q, to_above, down_line, stroke_line, down, stroke,
                        time.perf_counter() - t0, press)

    def execute_push(self, plan: PushPlan) -> PushRecord:
        """Run a push plan (it must start where the arm is), ending straight above where the
        stroke stopped. The descent stops at anything it touches, and then no stroke is made; the
        stroke stops when a part of the arm other than the cup strikes something. A drag's
        descent stops only where a push's stroke would."""
        if np.abs(self.q - plan.q_start).max() > 1e-3:
            raise ValueError("the plan starts elsewhere than the arm is: plan again from here")
        s = self.settings
        self.gripper.release()
        before = self._body_positions()
        stages = [self._run_stage(plan.to_above)]
        stopped_by, pushed = "travel", 0.0
        for seg, line, cup_stops in ((plan.down, plan.down_line, not plan.press),
                                     (plan.stroke, plan.stroke_line, False)):
            stage, hit = self._run(seg, stop_on_contact=True, cup_stops=cup_stops)
            if hit is not None:
                s_c, v_c, a_c = seg.s_state(hit[0])
                brake = LineSegment.stop(seg.name, line, s_c, v_c, a_c,
                                         line.s_limits(self.limits, s.brake_line))
                _merge(stage, self._run_stage(brake))
                stopped_by = "descent" if cup_stops else "arm"
            stages.append(stage)
            if hit is not None:
                if seg is plan.stroke:
                    pushed = float(np.linalg.norm(self.robot.fk(self.q_planned)[:3, 3]
                                                  - plan.start))
                break
            pushed = plan.stroke_line.length if seg is plan.stroke else 0.0
        stages.append(self._run_stage(HoldSegment("settle", self.q_planned, s.release_time)))
        # straight up to where the descent began
        p = self.robot.fk(self.q_planned)[:3, 3]
        z_up = plan.down_line.p0[2]
        if z_up - p[2] > 1e-3:
            up_line = Line(self.robot, self.q_planned, np.array([p[0], p[1], z_up]))
            stages.append(self._run_stage(LineSegment.plan(
                "retreat", up_line, 0.0, up_line.length,
                up_line.s_limits(self.limits, s.free_line.scaled(s.speed)))))
        after = self._body_positions()
        moved = tuple(b for b, pos in after.items()
                      if b in before and np.linalg.norm(pos - before[b]) > s.move_threshold)
        return PushRecord(stages=stages, stopped_by=stopped_by, pushed_m=pushed, moved=moved,
                          motion_time_s=float(sum(st.duration_s for st in stages)))

    def plan_to(self, q_goal, name: str = "move") -> JointSegment | None:
        """A checked joint segment from the present configuration to q_goal, or None."""
        try:
            seg = JointSegment.plan(name, self.q, np.asarray(q_goal, dtype=float), self.limits,
                                    self.robot)
            self._check_segment(seg)
        except PlanningError as err:
            self.last_plan_error = str(err)
            return None
        return seg

    # Execution ---------------------------------------------------------------------------------
    def go_home(self) -> MotionRecord:
        """Move to the home (observation) configuration, out of the camera's view of the bin.
        Where the way there would hit the cell from low over a container (after a pick carried
        low that placed nothing), the tool first rises straight up to the full transfer
        height."""
        seg = self.plan_to(self.robot.home, "home")
        total = StageRecord("home", 0.0, None, 0.0)
        if seg is None:
            tip = self.robot.fk(self.q)[:3, 3]
            top = self.transfer_height()
            if tip[2] < top - 1e-3:
                free = self.settings.free_line.scaled(self.settings.speed)
                up = Line(self.robot, self.q, np.array([tip[0], tip[1], top]))
                rise = LineSegment.plan("home", up, 0.0, up.length,
                                        up.s_limits(self.limits, free))
                _merge(total, self._run(rise)[0])
                seg = self.plan_to(self.robot.home, "home")
        if seg is None:
            raise PlanningError(f"no way home: {self.last_plan_error}")
        _merge(total, self._run(seg)[0])
        return MotionRecord(total.duration_s, total.tracking_max_mm, total.held)

    def pick(self, suction_point, place_position, approach=DOWN,
             payload: Payload | None = None) -> PickRecord | None:
        """plan_pick then execute; None when the pick cannot be planned."""
        plan = self.plan_pick(suction_point, place_position, approach, payload)
        return None if plan is None else self.execute(plan)

    def execute(self, plan: PickPlan) -> PickRecord:
        """Run a pick plan in the simulator (it must start where the arm is)."""
        if np.abs(self.q - plan.q_start).max() > 1e-3:
            raise ValueError("the plan starts elsewhere than the arm is: plan again from here")
        s = self.settings
        loaded = s.loaded_line.scaled(s.speed)
        stages: list[StageRecord] = [self._run_stage(plan.to_above_pick)]
        line = plan.descent_line
        if plan.entry is not None:  # tilted approach: down to the pre-pick point first
            stages.append(self._run_stage(plan.entry))
        # the descent: vacuum on, fast then at the guard speed, stopping on contact
        self.gripper.activate(plan.cup)
        segs = plan.descent
        contact_body, struck_body, s_stop, stopped_by = None, None, line.length, "travel"
        descend = StageRecord("descend", 0.0, None, 0.0)
        for seg in segs:
            part, hit = self._run(seg, stop_on_contact=True)
            _merge(descend, part)
            if hit is not None:
                t_hit, body, by_cup = hit
                if by_cup:
                    contact_body = body
                else:
                    struck_body = body
                s_c, v_c, a_c = seg.s_state(t_hit)
                brake = LineSegment.stop("descend", line, s_c, v_c, a_c,
                                         line.s_limits(self.limits, s.brake_line))
                _merge(descend, self._run_stage(brake))
                s_stop = min(brake.s_state(brake.duration)[0], line.length)
                stopped_by = "contact" if by_cup else "arm"
                break
        descend.held = self.gripper.grasped
        stages.append(descend)
        stages.append(self._run_stage(HoldSegment("seal", line.q(s_stop), s.seal_time)))
        sealed_body = next((e.body for st in stages for e in st.events if e.kind == "sealed"),
                           None)
        if contact_body is None:  # after the arm's stop, the cup may have touched while braking
            touching = self.gripper.contacts()
            contact_body = sealed_body if sealed_body is not None else (
                touching[0][0] if touching else None)
        # lift: back along the descent line (top-down) or straight up (tilted; near the far wall,
        # turning the tool down on the way), running on into the transfer
        heights = self._body_heights()
        lift = StageRecord("lift", 0.0, None, 0.0)
        transfer, lower, turn_up = plan.transfer, plan.lower, None
        if plan.entry_line is None and plan.turn_up is None:
            lift_segs = [(line, s_stop, 0.0, -plan.exit_speed)]
        else:
            # a tilted approach still lifts straight up: pulled along the approach axis, an
            # object is dragged sideways through its neighbours or into a wall
            lift_segs, transfer, lower = self._vertical_lift(plan, line.q(s_stop))
            if lift_segs is None and plan.turn_up is not None:
                lift_segs, turn_up, transfer, lower = self._turning_lift(plan, line.q(s_stop))
            if lift_segs is None:  # no straight way up: back along the approach, then up
                transfer, lower = plan.transfer, plan.lower
                lift_segs = [(line, s_stop, 0.0, 0.0)]
                if plan.entry_line is not None:
                    lift_segs.append((plan.entry_line, 0.0, plan.entry_line.length,
                                      plan.exit_speed))
                else:
                    turn_up = plan.turn_up
        for seg_line, s_from, s_to, v_to in lift_segs:
            if abs(s_to - s_from) < 1e-6:
                continue
            lim = seg_line.s_limits(plan.loaded_limits, loaded)
            try:
                seg = LineSegment.plan("lift", seg_line, s_from, s_to, lim, v_to=v_to)
            except PlanningError:
                # too short a lift to reach the transfer's speed (the cup touched early): stop,
                # and start the transfer from rest
                seg = LineSegment.plan("lift", seg_line, s_from, s_to, lim)
                transfer, lower = plan.transfer_from_rest, plan.lower_from_rest
            _merge(lift, self._run_stage(seg))
        if turn_up is not None:
            _merge(lift, self._run_stage(turn_up))
        lift.held = self.gripper.grasped
        stages.append(lift)
        after = self._body_heights()
        lifted = tuple(b for b, z in after.items() if z - heights.get(b, z) > s.lift_threshold)
        held_after_lift = self.gripper.grasped
        released = None
        if held_after_lift is not None:
            stages.append(self._run_stage(transfer))
            if self.gripper.grasped is not None and lower is not None:
                stages.append(self._run_stage(lower))
            released = self.gripper.grasped
            event = self.gripper.release()
            stage = self._run_stage(HoldSegment("release", self.q_planned, s.release_time))
            if event is not None:
                stage.events.insert(0, event)
            stages.append(stage)
            if plan.retreat is not None and self._at_line_end(plan.lower_line):
                stages.append(self._run_stage(plan.retreat))
        self.gripper.release()
        moving = [st.tracking_max_mm for st in stages]
        return PickRecord(
            stages=stages, contact=contact_body is not None, contact_body=contact_body,
            stopped_by=stopped_by, struck_body=struck_body,
            stop_offset_m=float(s_stop - plan.contact_s),
            sealed=sealed_body is not None, sealed_body=sealed_body,
            held_after_lift=held_after_lift, lifted=lifted, released=released,
            motion_time_s=float(sum(st.duration_s for st in stages)),
            tracking_max_mm=float(max(moving)))

    # Stepping ----------------------------------------------------------------------------------
    def _at_line_end(self, line: Line) -> bool:
        return bool(np.abs(self.q_planned - line.q(line.length)).max() < 1e-3)

    def _hold(self, q: np.ndarray) -> None:
        self.q_planned = np.asarray(q, dtype=float).copy()
        self._command(self.q_planned)

    def _command(self, q: np.ndarray) -> None:
        # pybullet's motor sets the next step's joint velocity to kp·(q_target − q)/dt
        # + kd·(v_target − v) + v: with kp = kd = 1 and v_target = 0 each joint reaches its
        # sampled position in one step, unless its torque limit holds it back.
        pb.setJointMotorControlArray(
            self.body.body_id, self.body.joint_indices, pb.POSITION_CONTROL,
            targetPositions=q.tolist(), targetVelocities=[0.0] * len(q),
            positionGains=[1.0] * len(q), velocityGains=[1.0] * len(q),
            forces=self.robot.effort_max.tolist(), physicsClientId=self.client)

    def _run_stage(self, seg: Segment) -> StageRecord:
        return self._run(seg)[0]

    def _run(self, seg: Segment, stop_on_contact: bool = False, cup_stops: bool = True
             ) -> tuple[StageRecord, tuple[float, int, bool] | None]:
        """Step the simulator along a segment: (its record, None). With stop_on_contact it stops
        at the cup's first contact (unless not `cup_stops`: a push) or when another part of the
        arm strikes something, and returns (record, (time in the segment, body touched, by the
        cup)).

        Samples lie on the simulator's clock: a segment that ends between two steps hands the
        remainder to the next one, so that segments joined at speed run on without a stutter."""
        record = StageRecord(seg.name, 0.0, None, 0.0)
        hit = None
        t = self._offset
        while t <= seg.duration + 1e-9:
            q = seg.state(t)[0]
            self._hold(q)
            self._step()
            if self.trace is not None:
                self.trace.append(q)
            record.duration_s += self.dt
            event = self.gripper.step()
            if event is not None:
                record.events.append(event)
            planned = self.robot.fk(q)[:3, 3]
            err = float(np.linalg.norm(self.tip_position() - planned)) * 1e3
            record.tracking_max_mm = max(record.tracking_max_mm, err)
            if stop_on_contact:
                # the cup's contact ends the guarded descent; so does any other part of the arm
                # striking something (a collision reflex, as the real arm's)
                touching = self.gripper.contacts() if cup_stops else None
                if touching:
                    hit = (t, touching[0][0], True)
                    break
                struck = self._arm_contact()
                if struck is not None:
                    hit = (t, struck, False)
                    break
            t += self.dt
        # the next segment starts where this one ends (or, after a stop, at the stop's state)
        self._offset = self.dt if hit is not None else t - seg.duration
        record.held = self.gripper.grasped
        record.q_end = self.q_planned.copy()
        return record, hit

    def _arm_contact(self) -> int | None:
        """A body touched by the arm other than by its cup (or its base, on the table)."""
        for c in pb.getContactPoints(bodyA=self.body.body_id, physicsClientId=self.client):
            if (c[3] not in (-1, self.body.cup_link) and c[2] != self.body.body_id
                    and c[8] <= self.gripper.settings.touch_distance_m):
                return c[2]
        return None

    def _body_heights(self) -> dict[int, float]:
        """Base heights of the dynamic bodies of the client (not the arm)."""
        return {b: float(p[2]) for b, p in self._body_positions().items()}

    def _body_positions(self) -> dict[int, np.ndarray]:
        """Base positions of the dynamic bodies of the client (not the arm)."""
        out = {}
        for i in range(pb.getNumBodies(physicsClientId=self.client)):
            b = pb.getBodyUniqueId(i, physicsClientId=self.client)
            if b == self.body.body_id or pb.getDynamicsInfo(b, -1,
                                                            physicsClientId=self.client)[0] <= 0:
                continue
            out[b] = np.array(pb.getBasePositionAndOrientation(b, physicsClientId=self.client)[0])
        return out


def place_above(container, height: float = 0.10) -> np.ndarray:
    """A place position over the middle of a container (scenes.cell.Container), `height` (m)
    above its rim. A held object hangs below the cup by up to its own size: pass more for a big
    one."""
    return np.array([container.center_xy[0], container.center_xy[1], container.rim_z + height])


def _merge(total: StageRecord, part: StageRecord) -> None:
    total.duration_s += part.duration_s
    total.tracking_max_mm = max(total.tracking_max_mm, part.tracking_max_mm)
    total.events.extend(part.events)
    total.held = part.held
    total.q_end = part.q_end


def _static_bodies(client: int) -> list[int]:
    ids = []
    for i in range(pb.getNumBodies(physicsClientId=client)):
        b = pb.getBodyUniqueId(i, physicsClientId=client)
        if (pb.getNumJoints(b, physicsClientId=client) == 0
                and pb.getDynamicsInfo(b, -1, physicsClientId=client)[0] <= 0.0):
            ids.append(b)
    return ids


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
