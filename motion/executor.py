"""The arm in the cell: runs the planner's picks and pushes (`motion.planner`) in the simulator,
planning again from where the cup stopped what depends on it (the lift, the transfer).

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

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from motion.collision import obstacles_from_pybullet
from motion.planner import DOWN, ArmSettings, Payload, PickPlan, Planner, PushPlan
from motion.robot import Robot, RobotBody
from motion.suction import LARGE, SuctionEvent, SuctionGripper, SuctionSettings
from motion.trajectory import (HoldSegment, JointSegment, Line, LineSegment, PlanningError,
                               Segment)
from scenes.cell import CellLayout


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
class _Descent:
    """How a guarded descent ended: where along the descent line, and on what."""

    stage: StageRecord
    s_stop: float  # along the descent line, m
    stopped_by: str = "travel"  # "travel" (its whole length), "contact" (the cup's) or "arm"
    contact_body: int | None = None  # what the cup touched
    struck_body: int | None = None  # what another part of the arm struck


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
        self.planner = Planner(self.robot, self.layout, self.settings)
        self.limits = self.planner.limits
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

    # Planning, from where the arm is (`motion.planner.Planner`) --------------------------------
    @property
    def last_plan_error(self) -> str:
        """Why the last plan that failed did."""
        return self.planner.last_plan_error

    def plan_pick(self, suction_point, place_position, approach=DOWN,
                  payload: Payload | None = None, cup: str = LARGE,
                  hang_m: float | None = None, over_z: float | None = None
                  ) -> PickPlan | None:
        """`Planner.plan_pick` from the arm's present configuration, for the `cup`'s lip."""
        zone = self.gripper.settings.zone(cup)  # ValueError for an unknown cup
        return self.planner.plan_pick(self.q, suction_point, place_position, approach, payload,
                                      cup, hang_m, over_z, peel_nm=zone.max_moment_nm)

    def plan_push(self, start, end, press: bool = False) -> PushPlan | None:
        """`Planner.plan_push` from the arm's present configuration."""
        return self.planner.plan_push(self.q, start, end, press)

    def plan_to(self, q_goal, name: str = "move") -> JointSegment | None:
        """A checked joint segment from the present configuration to q_goal, or None."""
        return self.planner.plan_to(self.q, q_goal, name)

    def transfer_height(self, hang_m: float | None = None, over_z: float | None = None
                        ) -> float:
        return self.planner.transfer_height(hang_m, over_z)

    # Execution ---------------------------------------------------------------------------------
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
        """Run a pick plan in the simulator (it must start where the arm is): to above the
        pick, the guarded descent and the seal, the lift, and with the object held, the
        transfer, the lowering and the release."""
        if np.abs(self.q - plan.q_start).max() > 1e-3:
            raise ValueError("the plan starts elsewhere than the arm is: plan again from here")
        stages: list[StageRecord] = [self._run_stage(plan.to_above_pick)]
        if plan.entry is not None:  # tilted approach: down to the pre-pick point first
            stages.append(self._run_stage(plan.entry))
        descent = self._descend(plan)
        stages.append(descent.stage)
        stages.append(self._run_stage(HoldSegment("seal", plan.descent_line.q(descent.s_stop),
                                                  self.settings.seal_time)))
        sealed_body = next((e.body for st in stages for e in st.events if e.kind == "sealed"),
                           None)
        contact_body = descent.contact_body
        if contact_body is None:  # after the arm's stop, the cup may have touched while braking
            touching = self.gripper.contacts()
            contact_body = sealed_body if sealed_body is not None else (
                touching[0][0] if touching else None)
        heights = self._body_heights()
        lift, transfer, lower = self._lift(plan, descent.s_stop)
        stages.append(lift)
        after = self._body_heights()
        lifted = tuple(b for b, z in after.items()
                       if z - heights.get(b, z) > self.settings.lift_threshold)
        held_after_lift = self.gripper.grasped
        released = None
        if held_after_lift is not None:
            released = self._place(plan, transfer, lower, stages)
        self.gripper.release()
        return PickRecord(
            stages=stages, contact=contact_body is not None, contact_body=contact_body,
            stopped_by=descent.stopped_by, struck_body=descent.struck_body,
            stop_offset_m=float(descent.s_stop - plan.contact_s),
            sealed=sealed_body is not None, sealed_body=sealed_body,
            held_after_lift=held_after_lift, lifted=lifted, released=released,
            motion_time_s=float(sum(st.duration_s for st in stages)),
            tracking_max_mm=float(max(st.tracking_max_mm for st in stages)))

    def _descend(self, plan: PickPlan) -> "_Descent":
        """The guarded descent: vacuum on, fast then at the guard speed, braking on the first
        contact (the cup's, or another part of the arm's)."""
        line = plan.descent_line
        self.gripper.activate(plan.cup)
        out = _Descent(StageRecord("descend", 0.0, None, 0.0), line.length)
        for seg in plan.descent:
            part, hit = self._run(seg, stop_on_contact=True)
            _merge(out.stage, part)
            if hit is None:
                continue
            t_hit, body, by_cup = hit
            if by_cup:
                out.contact_body = body
            else:
                out.struck_body = body
            s_c, v_c, a_c = seg.s_state(t_hit)
            brake = LineSegment.stop("descend", line, s_c, v_c, a_c,
                                     line.s_limits(self.limits, self.settings.brake_line))
            _merge(out.stage, self._run_stage(brake))
            out.s_stop = min(brake.s_state(brake.duration)[0], line.length)
            out.stopped_by = "contact" if by_cup else "arm"
            break
        out.stage.held = self.gripper.grasped
        return out

    def _lift(self, plan: PickPlan, s_stop: float
              ) -> tuple[StageRecord, Segment, Segment | None]:
        """The lift from where the descent stopped: back along the descent line (top-down) or
        straight up (tilted; near the far wall, turning the tool down on the way), running on
        into the transfer; with the transfer and the lowering that follow it."""
        line = plan.descent_line
        lift = StageRecord("lift", 0.0, None, 0.0)
        transfer, lower, turn_up = plan.transfer, plan.lower, None
        if plan.entry_line is None and plan.turn_up is None:
            lift_segs = [(line, s_stop, 0.0, -plan.exit_speed)]
        else:
            # a tilted approach still lifts straight up: pulled along the approach axis, an
            # object is dragged sideways through its neighbours or into a wall
            lift_segs, transfer, lower = self.planner.vertical_lift(plan, line.q(s_stop))
            if lift_segs is None and plan.turn_up is not None:
                lift_segs, turn_up, transfer, lower = self.planner.turning_lift(plan, line.q(s_stop))
            if lift_segs is None:  # no straight way up: back along the approach, then up
                transfer, lower = plan.transfer, plan.lower
                lift_segs = [(line, s_stop, 0.0, 0.0)]
                if plan.entry_line is not None:
                    lift_segs.append((plan.entry_line, 0.0, plan.entry_line.length,
                                      plan.exit_speed))
                else:
                    turn_up = plan.turn_up
        loaded = self.settings.loaded_line.scaled(self.settings.speed)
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
        return lift, transfer, lower

    def _place(self, plan: PickPlan, transfer: Segment, lower: Segment | None,
               stages: list[StageRecord]) -> int | None:
        """The transfer, the lowering (while the object is still held), the release and the
        retreat, appended to `stages`; the body held when the vacuum went off."""
        stages.append(self._run_stage(transfer))
        if self.gripper.grasped is not None and lower is not None:
            stages.append(self._run_stage(lower))
        released = self.gripper.grasped
        event = self.gripper.release()
        stage = self._run_stage(HoldSegment("release", self.q_planned, self.settings.release_time))
        if event is not None:
            stage.events.insert(0, event)
        stages.append(stage)
        if plan.retreat is not None and self._at_line_end(plan.lower_line):
            stages.append(self._run_stage(plan.retreat))
        return released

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
