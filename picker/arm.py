"""The arm as the task loop sees it: motion's Panda in the world's client, picking at a
SuctionPoint and placing into a container named by the decision.

The loop plans with the suction point alone; what the arm touched and held comes back as instance
ids of the world, for the outcome classification only.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np
import pybullet as pb
from ruckig import RuckigError

from motion import Arm
from motion import ArmSettings, Payload, PickPlan, PlanningError, SuctionSettings
from motion.bounds import rest_to_rest_s, through_s
from picker.episode import PickResult, PushResult
from picker.push import Push
from picker.suction_point import SuctionPoint
from scenes.catalog import ObjectSpec, by_id


def reach_m(spec: ObjectSpec) -> float:
    """How far a catalog object's parts reach from its origin, its middle (m), along their
    longest sides: as far as its centre of mass can hang below the cup."""
    def reach(part) -> float:
        size = part.size if part.kind == "box" else (2 * part.size[0], part.size[1])
        return float(np.linalg.norm(part.offset)) + max(size) / 2
    return max(reach(p) for p in spec.parts)


def expected_payload(label: int, suction: SuctionPoint, floor_z: float) -> Payload:
    """What the cup will carry from this suction point: the catalog's mass of the detected
    object, its centre of mass half its seen height above the bin's floor below the cup (as for
    an object resting on the floor), and no deeper than the object reaches."""
    spec = by_id(label)
    depth = min(max(float(suction.position[2]) - floor_z, 0.0) / 2, reach_m(spec))
    return Payload(mass_kg=spec.mass_kg, com_depth_m=depth)


CLEAR_CHECK_STEPS = 6  # simulator steps (25 ms) between checks that the arm has left the view
NEAR_M = 0.01  # a corner nearer the camera's plane than this cannot be projected


def image_box(corners: np.ndarray, K: np.ndarray, cam_pose: np.ndarray):
    """The image rectangle (u0, v0, u1, v1) that 3D points (world, N×3) project into; None when
    they all lie behind the camera, "across" when some do and some do not (no rectangle bounds
    them)."""
    cam = (np.asarray(corners, float) - cam_pose[:3, 3]) @ cam_pose[:3, :3]
    ahead = cam[:, 2] > NEAR_M
    if not ahead.any():
        return None
    if not ahead.all():
        return "across"
    uv = (cam[:, :2] / cam[:, 2:3]) * np.diag(K)[:2] + K[:2, 2]
    return (*uv.min(axis=0), *uv.max(axis=0))


def box_corners(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                     for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def bin_image_box(container, K: np.ndarray, cam_pose: np.ndarray):
    """Where the container's inside, floor to rim, lies in the image."""
    lo, hi = container.inner_bounds()
    return image_box(box_corners([*lo, container.floor_z], [*hi, container.rim_z]), K, cam_pose)


def in_view(boxes, region, K: np.ndarray, cam_pose: np.ndarray) -> bool:
    """Whether any of the boxes ((lo, hi) corners, world frame) may hide part of the image
    rectangle `region` from the camera: its image overlaps the rectangle, or it lies across the
    camera's plane, where its image is unbounded."""
    for lo, hi in boxes:
        box = image_box(box_corners(lo, hi), K, cam_pose)
        if box is None:
            continue
        if box == "across" or (box[0] < region[2] and box[2] > region[0]
                               and box[1] < region[3] and box[3] > region[1]):
            return True
    return False


class PandaManipulator:
    """Picks with motion's executor in `world`; objects that are not suctionable in the catalog
    cannot be sealed on."""

    def __init__(self, world, settings: ArmSettings | None = None,
                 suction: SuctionSettings | None = None):
        self.world = world
        self._instance_of = {o.body_id: o.instance_id for o in world.objects}
        self._suctionable = {o.body_id: o.spec.suctionable for o in world.objects}
        self.arm = Arm(world.client, world.layout,
                            can_seal=lambda body: self._suctionable.get(body, False),
                            settings=settings, suction=suction,
                            static_ids=world.cell.static_ids, step=lambda: world.step(1))
        self.last_plan_error = ""
        self.plan_errors = 0  # times the arm's planner raised instead of answering

    def place_position(self, destination: str, z: float) -> np.ndarray:
        """Where the cup lets go: over the middle of the container's opening, where a large
        object hanging off-centre from the cup is least likely to land on a wall, at the
        transfer's height `z` (no lowering and no retreat: with full totes exchanged, objects
        dropped from there land inside as well as lowered ones do)."""
        box = next(b for b in self.world.layout.containers if b.name == destination)
        return np.array([box.center_xy[0], box.center_xy[1], z])

    def plan(self, suction, destination: str, label: int | None = None,
             pile_top_z: float | None = None) -> tuple[PickPlan, str] | None:
        """The pick at `suction` into `destination`; with the detected object's `label`, its
        transfer slowed as far as the object's mass and height would peel the cup. The object
        lies above the bin's floor and the seal holds it rigidly: it hangs at most as far below
        the cup as the suction point is above the floor, and the transfer runs as low as that
        lets it, above the rims and the pile's seen top (`pile_top_z`)."""
        floor_z = self.world.layout.source_bin.floor_z
        payload = None if label is None else expected_payload(label, suction, floor_z)
        hang = float(suction.position[2]) - floor_z
        z = self.arm.transfer_height(hang, pile_top_z)
        try:
            plan = self.arm.plan_pick(suction.position, self.place_position(destination, z),
                                      suction.approach, payload, cup=suction.cup,
                                      hang_m=hang, over_z=pile_top_z)
        except (PlanningError, RuckigError) as err:
            # The planner is meant to answer None, not raise: count it, and treat the candidate
            # as unplannable so that the loop tries the next one.
            self.plan_errors += 1
            self.last_plan_error = f"{type(err).__name__}: {str(err).strip()}"
            return None
        self.last_plan_error = self.arm.last_plan_error
        return None if plan is None else (plan, destination)

    def arm_boxes(self) -> list:
        """The axis-aligned boxes of the arm's links and of what the cup holds: where the arm's
        own model (its forward kinematics) and the catalog say they are."""
        body, client = self.arm.body.body_id, self.world.client
        boxes = [pb.getAABB(body, link, physicsClientId=client)
                 for link in range(-1, pb.getNumJoints(body, physicsClientId=client))]
        held = self.arm.gripper.grasped
        if held is not None:
            boxes.append(pb.getAABB(held, physicsClientId=client))
        return boxes

    def _watch_view(self, when_clear: Callable[[], None]):
        """A step hook that calls `when_clear` once, the first time the arm and what it holds
        have left the camera's view of the source bin after being in it; its `at` is the
        simulated time it did (None until then)."""
        camera = self.world.camera
        K, pose = camera.K, camera.pose
        region = bin_image_box(self.world.layout.source_bin, K, pose)
        state = {"seen": False, "steps": 0, "at": None}

        def hook(t: float) -> None:
            state["steps"] += 1
            if state["at"] is not None or state["steps"] % CLEAR_CHECK_STEPS:
                return
            if in_view(self.arm_boxes(), region, K, pose):
                state["seen"] = True
            elif state["seen"]:
                state["at"] = t
                when_clear()
        return hook, state

    def execute(self, planned: tuple[PickPlan, str],
                when_clear: Callable[[], None] | None = None) -> PickResult:
        """Runs the pick. `when_clear` is called once mid-motion, when the arm has left the
        camera's view of the bin (a frame taken then shows the bin as the arm left it); the
        result's `after_clear_s` is the motion time that followed."""
        if when_clear is None:
            return self._execute(planned)
        hook, state = self._watch_view(when_clear)
        self.world.step_hooks.append(hook)
        try:
            result = self._execute(planned)
        finally:
            self.world.step_hooks.remove(hook)
        if state["at"] is None:
            return result
        return replace(result, after_clear_s=round(self.world.sim_time_s - state["at"], 4))

    def _execute(self, planned: tuple[PickPlan, str]) -> PickResult:
        plan, destination = planned
        try:
            rec = self.arm.execute(plan)
        except PlanningError as err:
            # A fault of the arm's own software mid-motion: the attempt is an error, and the
            # arm is put back home, vacuum off, for the loop to go on.
            self.arm.reset()
            return PickResult(sealed=None, held_after_lift=False, motion_s=0.0,
                              detail="execution aborted", error=f"{type(err).__name__}: {err}")
        motion_s = rec.motion_time_s
        stage_s: dict[str, float] = {}
        for stage in rec.stages:
            stage_s[stage.name] = stage_s.get(stage.name, 0.0) + stage.duration_s
        waypoints = [plan.q_start, *rec.waypoints]
        if rec.released is None:
            # Nothing was carried away: the arm still hangs over the bin, in the camera's view.
            try:
                home = self.arm.go_home().duration_s
                motion_s += home
                stage_s["home"] = home
                waypoints.append(self.arm.q.copy())
            except PlanningError as err:
                # No way home from where the pick left the arm: a fault, as above; the arm is
                # put back home for the loop to go on.
                self.arm.reset()
                return PickResult(sealed=None, held_after_lift=False, motion_s=motion_s,
                                  detail="no way home", error=f"{type(err).__name__}: {err}")
        inst = self._instance_of.get
        held = rec.held_after_lift
        events = ", ".join(f"{e.kind}@{stage}" for stage, e in rec.events)
        detail = (f"contact {'yes' if rec.contact else 'no'} ({rec.stopped_by}, "
                  f"{1e3 * rec.stop_offset_m:+.0f} mm), lifted {len(rec.lifted)}; {events}")
        usual = self.arm.settings.speed * self.arm.settings.loaded_speed
        if plan.loaded_speed < usual - 1e-9:  # slowed for a heavy payload
            detail += f"; carried at {plan.loaded_speed / usual:.2f} of the usual speed"
        return PickResult(sealed=inst(rec.sealed_body) if rec.sealed_body is not None else None,
                          held_after_lift=held is not None and held == rec.sealed_body,
                          motion_s=motion_s, detail=detail, arm_struck=rec.stopped_by == "arm",
                          stage_s=stage_s, bound_s=self.bounds(waypoints))

    def bounds(self, waypoints: list[np.ndarray]) -> dict[str, float]:
        """Lower bounds on the motion through the pick's configurations at the Panda's limits
        (`motion.bounds`): through them, and stopping at each."""
        robot = self.arm.robot
        return {"through": round(through_s(waypoints, robot), 4),
                "rest_to_rest": round(rest_to_rest_s(waypoints, robot), 4)}

    def push(self, stroke: Push) -> PushResult | None:
        """Plan and run a push, then go home; None when it cannot be planned."""
        try:
            plan = self.arm.plan_push(stroke.start, stroke.end, press=stroke.press)
        except (PlanningError, RuckigError) as err:
            self.plan_errors += 1
            self.last_plan_error = f"{type(err).__name__}: {str(err).strip()}"
            return None
        if plan is None:
            self.last_plan_error = self.arm.last_plan_error
            return None
        try:
            rec = self.arm.execute_push(plan)
            motion_s = rec.motion_time_s + self.arm.go_home().duration_s
        except PlanningError as err:
            self.arm.reset()  # as after a failed pick: home, vacuum off
            return PushResult(stopped_by=f"error: {err}", pushed_m=0.0, moved=(), motion_s=0.0)
        moved = tuple(sorted(self._instance_of[b] for b in rec.moved if b in self._instance_of))
        return PushResult(stopped_by=rec.stopped_by, pushed_m=rec.pushed_m, moved=moved,
                          motion_s=motion_s)
