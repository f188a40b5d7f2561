"""motion: the Franka Panda with a suction tool, its kinematics, its trajectories, and the simulated
suction cup.

The arm for the picker
----------------------
    from motion import Arm, DOWN, Payload, place_above

    arm = Arm(client, layout, can_seal=lambda body_id: catalog_says_suctionable(body_id),
              step=world.step)           # loads the arm into the scene's pybullet client, at home
    plan = arm.plan_pick(suction_point,   # (3,) world m, on the surface to pick
                         place_above(layout.destination_bin, 0.10),  # (3,) where the cup lets go
                         approach=DOWN,   # (3,) unit: the direction the cup moves into the surface
                         payload=Payload(0.9, 0.09))  # optional: what it carries (kg, m)
    if plan is None:                      # unreachable, or the arm would hit the cell
        print(arm.last_plan_error)
    else:
        record = arm.execute(plan)        # PickRecord, from the simulator
    arm.go_home()                         # MotionRecord; at home the camera sees the whole bin

`Arm(client, layout=None, can_seal=None, settings=ArmSettings(), suction=SuctionSettings(),
static_ids=None, step=None)`: `can_seal(body_id) -> bool` tells whether the cup can seal on a
body (default: every body); `static_ids` are what the arm must not hit (default: every static body
in the client, so build the cell first); `step()` advances the simulation one time step (default
pybullet's stepSimulation; pass the world's stepper to keep its clock).

`Arm.plan_pick(...) -> PickPlan | None` is pure planning (IK, collision checks, trajectories; no
simulation step). `Arm.pick(...)` is plan then execute (None if no plan). Told the `payload` (its
mass, and how far its centre of mass hangs below the cup), the plan slows everything run while
holding (`PickPlan.loaded_speed`) until the transfer's sideways acceleration a gives it a moment
m·a·h of at most `ArmSettings.inertial_moment_share` (half) of the cup's peel moment: a tall,
heavy box would otherwise swing off the cup at the start of the transfer.
`Arm.execute(plan) -> PickRecord` runs the stages approach, descend (guarded: stops on the cup's
first contact, when another part of the arm strikes something, or `max_overshoot` past the
point), seal (dwell), lift (straight up), transfer, lower, release, retreat. The transfer and what
follows run only while something is held. The record says:
  motion_time_s, stages (name, duration_s, held, tracking_max_mm, suction events),
  contact / contact_body / stopped_by ("contact", "arm" or "travel") / struck_body /
  stop_offset_m,
  sealed / sealed_body, held_after_lift, lifted (bodies that rose with the tool: the held one and
  any dragged along), released (what was let go at the place), tracking_max_mm, and
  `record.held` (stage name -> body held at its end).
`Arm.plan_push(start, end) -> PushPlan | None` plans a push: the cup, pointing down and with the
vacuum off, goes down from above `start` to it (stopping, with no stroke made, at anything it
touches on the way), strokes horizontally to `end` at `ArmSettings.push_line` (0.3 m/s: brisk
enough that a squat object tips over rather than slides), and goes back up.
`Arm.execute_push(plan) -> PushRecord` runs it: stages, stopped_by ("travel", "descent" or "arm":
another part of the arm struck something during the stroke), pushed_m, moved (bodies whose base
moved more than 1 cm), motion_time_s.
`Arm.go_home() -> MotionRecord(duration_s, tracking_max_mm, held)`; `Arm.reset(q=None)`
teleports the arm home between episodes; `Arm.q`, `Arm.tip_position()`.

Nothing is scripted: a seal needs the cup's face on a dynamic body with the surface normal within
20° of the cup's axis and the lip on the surface all round (within 5 mm: not over an edge, not on
a body smaller than the cup, not on a cylinder of radius under about 3.2 cm); the vacuum's holding
force is a force limit on the grasp constraint, so
heavy or trapped objects slide off; a grasp point that drifts 1 cm breaks the seal; a freely
hanging object whose moment about the cup exceeds the rim's capacity peels off; what rests on the
held object comes along by friction.

The pieces
----------
    description  the one URDF (Panda of example-robot-data + assets/suction_tool.urdf)
    robot        Robot: fk(q) -> 4×4 tip pose, ik(target, q_init=None, free_yaw=False) -> q or
                 None (within 1 mm and 1°, inside the limits, clear of the cell), load_into(client)
    ik           damped-least-squares Newton steps on Pinocchio's kinematics
    closed_form  the Panda's closed-form IK for a given q7 (restart seeds of the IK)
    collision    the arm against the cell's static bodies (Pinocchio + coal)
    trajectory   ruckig joint segments, Cartesian lines timed by ruckig
    cups         LARGE, SMALL (the cup's two lips) and SuctionSettings, with no simulator
    suction      SuctionGripper: activate(), release(), grasped, step()
    planner      Planner: plan_pick(q_start, ...), plan_push(q_start, ...), plan_to(q_from,
                 q_goal); ArmSettings, Payload, PickPlan, PushPlan: planning with no simulator
    bounds       lower bounds on a motion's time through given configurations
    executor     Arm (the planner's plans run in pybullet), PickRecord, PushRecord
    benchmark    python -m motion.benchmark [--json]
"""
import importlib

# Each public name and its module. They load on first use (PEP 562), so that the kinematics and
# the planning (`motion.robot`, `motion.ik`, `motion.trajectory`, `motion.planner`) import
# without the simulator; the arm in the world (`Arm`, `SuctionGripper`) brings pybullet with it.
_HOME = {"DOWN": "planner", "Arm": "executor", "ArmSettings": "planner",
         "MotionRecord": "executor", "Payload": "planner", "PickPlan": "planner",
         "Planner": "planner", "PickRecord": "executor", "PushPlan": "planner",
         "PushRecord": "executor",
         "StageRecord": "executor", "place_above": "executor", "Robot": "robot",
         "SuctionEvent": "suction", "SuctionGripper": "suction", "SuctionSettings": "cups",
         "CartesianLimits": "trajectory", "JointLimits": "trajectory",
         "PlanningError": "trajectory"}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    if name in _HOME:
        return getattr(importlib.import_module(f"motion.{_HOME[name]}"), name)
    raise AttributeError(f"module 'motion' has no attribute {name!r}")
