"""The arm and its suction cup in pybullet: picks and places, seals only where a cup can, drops what
it cannot hold, lets go on release, drags along what rests on the held object, stays out of the
camera's view at home."""
import itertools
import math

import numpy as np
import pybullet as pb
import pytest

from motion.executor import Arm, ArmSettings, Payload
from motion.suction import SuctionSettings
from motion.trajectory import peak_sideways_acceleration
from scenes.camera import Camera
from scenes.cell import Cell, CellLayout

LAYOUT = CellLayout()


@pytest.fixture(scope="module")
def world():
    client = pb.connect(pb.DIRECT)
    pb.setGravity(0, 0, -9.81, physicsClientId=client)
    pb.setTimeStep(1.0 / 240.0, physicsClientId=client)
    cell = Cell.build(client, LAYOUT)
    sealable: set[int] = set()
    arm = Arm(client, LAYOUT, can_seal=lambda body: body in sealable)
    yield client, cell, arm, sealable
    pb.disconnect(client)


@pytest.fixture
def scene(world):
    """The shared world with the arm at home; bodies added by a test are removed after it."""
    client, cell, arm, sealable = world
    arm.reset()
    added: list[int] = []

    def box(half, position, mass=0.3, sealable_=True, rpy=(0.0, 0.0, 0.0), fixed=False):
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
        orn = pb.getQuaternionFromEuler(rpy)
        body = pb.createMultiBody(mass, col, basePosition=position, baseOrientation=orn,
                                  physicsClientId=client)
        pb.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=client)
        if fixed:  # dynamic, yet held in place by the world
            pb.createConstraint(body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], position,
                                childFrameOrientation=orn, physicsClientId=client)
        if sealable_:
            sealable.add(body)
        added.append(body)
        return body

    def settle(seconds=0.3):
        for _ in range(int(seconds * 240)):
            pb.stepSimulation(physicsClientId=client)

    yield client, arm, box, settle
    for i in reversed(range(pb.getNumConstraints(physicsClientId=client))):
        pb.removeConstraint(pb.getConstraintUniqueId(i, physicsClientId=client),
                            physicsClientId=client)
    for body in added:
        pb.removeBody(body, physicsClientId=client)
    sealable.clear()


def position(client, body):
    return np.asarray(pb.getBasePositionAndOrientation(body, physicsClientId=client)[0])


def top(client, body):
    return pb.getAABB(body, physicsClientId=client)[1][2]


def _execute_traced(arm, plan):
    """Runs a pick plan; (its record, the tip's position and rotation at every commanded q)."""
    arm.trace = []
    try:
        rec = arm.execute(plan)
        tips, rotations = arm.robot.fk_many(np.array(arm.trace))
    finally:
        arm.trace = None
    return rec, tips, rotations


DEST = LAYOUT.destination_bin
PLACE = (*DEST.center_xy, DEST.rim_z + 0.10)


def test_lifts_a_box_from_the_table_and_places_it_in_the_destination_bin(scene):
    client, arm, box, settle = scene
    b = box([0.05, 0.04, 0.03], [0.35, 0.30, 0.03])
    settle()
    rec = arm.pick([0.35, 0.30, top(client, b)], PLACE)
    assert rec is not None, arm.last_plan_error
    assert rec.contact and rec.contact_body == b and rec.stopped_by == "contact"
    assert rec.sealed and rec.sealed_body == b
    assert rec.held_after_lift == b and rec.lifted == (b,)
    assert rec.released == b
    assert rec.held["transfer"] == b and rec.held["release"] is None
    settle(0.5)
    p = position(client, b)
    assert DEST.contains_xy(p[:2]) and p[2] < DEST.rim_z  # inside the destination bin
    assert rec.tracking_max_mm <= 2.0
    assert 2.0 < rec.motion_time_s < 15.0
    assert pb.getNumConstraints(physicsClientId=client) == 0  # the seal is gone


@pytest.mark.parametrize("tilt_deg, seals", [(45.0, False), (10.0, True)])
def test_seals_only_on_surfaces_facing_the_cup(scene, tilt_deg, seals):
    client, arm, box, settle = scene
    # a dynamic box held in place, its top face tilted about x
    b = box([0.06, 0.06, 0.02], [0.5, 0.0, 0.08], rpy=(math.radians(tilt_deg), 0, 0), fixed=True)
    settle(0.1)
    rec = arm.pick([0.5, 0.0, 0.08 + 0.02 / math.cos(math.radians(tilt_deg))], PLACE)
    assert rec is not None, arm.last_plan_error
    assert rec.contact and rec.contact_body == b
    assert rec.sealed is seals


@pytest.mark.parametrize("half_xy, offset, seals", [
    ((0.006, 0.006), 0.0, False),  # a top smaller than the cup: the lip hangs in the air
    ((0.05, 0.05), 0.047, False),  # 3 mm from the edge: half the lip is over it
    ((0.05, 0.05), 0.025, True)])  # well inside
def test_the_lip_must_lie_on_the_surface_all_round(scene, half_xy, offset, seals):
    client, arm, box, settle = scene
    b = box([*half_xy, 0.015], [0.5, 0.0, 0.025], fixed=True)
    rec = arm.pick([0.5 + offset, 0.0, 0.04], PLACE)
    assert rec.contact and rec.contact_body == b
    assert rec.sealed is seals


@pytest.mark.parametrize("radius, seals", [(0.033, True), (0.012, False)])
def test_a_lying_cylinder_seals_unless_too_thin(scene, radius, seals):
    client, arm, box, settle = scene
    col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=0.15,
                                  physicsClientId=client)
    orn = pb.getQuaternionFromEuler([math.pi / 2, 0, 0])  # its axis along y
    body = pb.createMultiBody(0.2, col, basePosition=[0.5, 0.0, 0.01 + radius],
                              baseOrientation=orn, physicsClientId=client)
    pb.createConstraint(body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                        [0.5, 0.0, 0.01 + radius], childFrameOrientation=orn,
                        physicsClientId=client)
    world_sealable = arm.gripper.can_seal
    try:
        arm.gripper.can_seal = lambda b: True
        rec = arm.pick([0.5, 0.0, 0.01 + 2 * radius], PLACE)
    finally:
        arm.gripper.can_seal = world_sealable
        pb.removeBody(body, physicsClientId=client)
    assert rec.contact and rec.contact_body == body
    assert rec.sealed is seals


def test_a_body_that_cannot_be_sealed_is_touched_not_held(scene):
    client, arm, box, settle = scene
    b = box([0.05, 0.05, 0.03], [0.5, 0.05, 0.04], sealable_=False)
    settle()
    rec = arm.pick([0.5, 0.05, top(client, b)], PLACE)
    assert rec.contact and rec.contact_body == b
    assert not rec.sealed and rec.held_after_lift is None and rec.lifted == ()
    assert DEST.contains_xy(position(client, b)[:2]) is False


@pytest.mark.parametrize("mass, held", [(4.0, False), (1.0, True)])
def test_a_body_heavier_than_the_vacuum_holds_falls_when_lifted(scene, mass, held):
    client, arm, box, settle = scene
    capacity = arm.gripper.settings.max_force_n
    assert (mass * 9.81 > capacity) is not held  # the two cases lie either side of the capacity
    b = box([0.05, 0.05, 0.03], [0.5, -0.05, 0.04], mass=mass)
    settle()
    rec = arm.pick([0.5, -0.05, top(client, b)], PLACE)
    assert rec.sealed and rec.sealed_body == b
    assert (rec.held_after_lift == b) is held
    if not held:
        assert ("lift", "dropped") in [(stage, e.kind) for stage, e in rec.events]
        settle(0.5)
        assert position(client, b)[2] < 0.1  # back in the source bin
        assert rec.released is None


@pytest.mark.parametrize("mass", [0.12, 0.7])
def test_a_body_hanging_from_the_cup_loads_the_seal_with_its_weight(scene, mass):
    # Whatever the arm does, the seal carries what hangs from it: its weight, give or take the
    # transfer's accelerations; not a fight between the constraint and the cup's collision.
    client, arm, box, settle = scene
    b = box([0.05, 0.04, 0.03], [0.5, 0.0, 0.04], mass=mass)
    settle()
    gripper, loads = arm.gripper, []
    step = gripper.step

    def logged_step():
        if gripper.grasped is not None and gripper._hangs_free():
            force = pb.getConstraintState(gripper._constraint, physicsClientId=client)[:3]
            loads.append(float(np.linalg.norm(force)))
        return step()

    gripper.step = logged_step
    try:
        rec = arm.pick([0.5, 0.0, top(client, b)], PLACE)
    finally:
        del gripper.step
    assert rec.released == b and len(loads) > 100
    assert np.median(loads) == pytest.approx(mass * 9.81, rel=0.1)


def test_release_lets_go(scene):
    client, arm, box, settle = scene
    b = box([0.04, 0.04, 0.03], [0.5, 0.0, 0.04])
    settle()
    plan = arm.plan_pick([0.5, 0.0, top(client, b)], PLACE)
    rec = arm.execute(plan)
    assert rec.released == b
    assert arm.gripper.grasped is None and not arm.gripper.active
    z_release = PLACE[2]
    settle(0.5)
    assert position(client, b)[2] < z_release - 0.1  # it fell away from the cup
    assert ("release", "released") in [(stage, e.kind) for stage, e in rec.events]


def test_what_rests_on_the_held_body_comes_along(scene):
    client, arm, box, settle = scene
    board = box([0.12, 0.05, 0.005], [0.5, 0.0, 0.015], mass=0.15)
    rider = box([0.02, 0.02, 0.02], [0.57, 0.0, 0.041], mass=0.05, sealable_=False)
    settle()
    rec = arm.pick([0.44, 0.0, top(client, board)], PLACE)
    assert rec.sealed_body == board
    assert set(rec.lifted) == {board, rider}  # a double pick, from friction alone


def test_a_trapped_body_pulls_loose(scene):
    client, arm, box, settle = scene
    board = box([0.12, 0.05, 0.005], [0.5, 0.0, 0.015], mass=0.15)
    # a fixed bar across the board's far end, just clear of it: the board cannot come up
    bar = box([0.01, 0.12, 0.01], [0.58, 0.0, 0.031], mass=0.0, sealable_=False)
    settle()
    rec = arm.pick([0.44, 0.0, top(client, board)], PLACE)
    assert rec.sealed_body == board
    assert rec.held_after_lift is None  # the vacuum could not tear it out from under the bar
    assert ("lift", "dropped") in [(stage, e.kind) for stage, e in rec.events]
    assert position(client, board)[2] < 0.05 and bar not in rec.lifted


def test_the_guarded_descent_ends_after_its_travel_when_nothing_is_there(scene):
    client, arm, box, settle = scene
    plan = arm.plan_pick([0.5, 0.0, 0.09], PLACE)  # 8 cm above the empty bin's floor
    rec = arm.execute(plan)
    assert not rec.contact and rec.stopped_by == "travel" and not rec.sealed
    assert rec.stop_offset_m == pytest.approx(arm.settings.max_overshoot, abs=1e-4)
    assert [st.name for st in rec.stages] == ["approach", "descend", "seal", "lift"]


def test_home_keeps_the_arm_out_of_the_camera_view_of_the_bin(world):
    client, cell, arm, _ = world
    arm.reset()
    camera = Camera()
    seg = camera.render(client)[2]
    # the bin's opening at rim height, projected: everything seen inside the bin is within it
    lo, hi = LAYOUT.source_bin.inner_bounds()
    corners = np.array([[x, y, LAYOUT.source_bin.rim_z, 1.0] for x in (lo[0], hi[0])
                        for y in (lo[1], hi[1])])
    cam = (np.linalg.inv(camera.pose) @ corners.T)[:3]
    uv = (camera.K @ cam)[:2] / cam[2]
    u0, v0 = np.floor(uv.min(axis=1)).astype(int)
    u1, v1 = np.ceil(uv.max(axis=1)).astype(int)
    assert 0 <= u0 and u1 < camera.width and 0 <= v0 and v1 < camera.height
    assert not np.any(seg[v0:v1 + 1, u0:u1 + 1] == arm.body.body_id)
    # and it keeps a margin: the closest arm pixel is at least 10 px from the opening
    rows, cols = np.nonzero(seg == arm.body.body_id)
    if rows.size:
        gap = np.maximum(np.maximum(u0 - cols, cols - u1), np.maximum(v0 - rows, rows - v1))
        assert gap.min() >= 10


def test_go_home_returns_to_home(scene):
    client, arm, box, settle = scene
    b = box([0.04, 0.04, 0.03], [0.55, 0.1, 0.04])
    settle()
    arm.pick([0.55, 0.1, top(client, b)], PLACE)
    rec = arm.go_home()
    assert np.abs(arm.q - arm.robot.home).max() < 1e-3
    assert rec.tracking_max_mm <= 2.0 and rec.duration_s > 0


def test_unreachable_picks_are_none_not_errors(scene):
    client, arm, box, settle = scene
    assert arm.plan_pick([1.6, 0.0, 0.05], PLACE) is None
    assert "unreachable" in arm.last_plan_error
    assert arm.plan_pick([0.5, 0.0, 0.05], [2.0, 0.0, 0.3]) is None
    # straight into the bin's floor: the descent's collision check refuses it
    assert arm.plan_pick([0.5, 0.0, -0.02], PLACE) is None


@pytest.mark.parametrize("point, approach, message", [
    ([np.nan, 0, 0.05], (0, 0, -1), "NaN"), ([0.5, 0.0], (0, 0, -1), "3 numbers"),
    ([0.5, 0, 0.05], (0, 0, 0), "non-zero")])
def test_malformed_requests_raise(scene, point, approach, message):
    client, arm, box, settle = scene
    with pytest.raises(ValueError, match=message):
        arm.plan_pick(point, PLACE, approach)


def test_the_suction_settings_are_realistic():
    s = SuctionSettings()
    # the holding force is what the pressure difference exerts on the cup's area
    pressure_kpa = s.max_force_n / (math.pi * s.cup_radius_m ** 2) / 1e3
    assert 15 < pressure_kpa < 80  # between a blower's vacuum and an ejector's
    assert s.max_tilt_deg == 20.0 and s.drop_drift_m == 0.01


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_the_commanded_motion_of_a_pick_stays_within_the_joint_limits(scene, tilt_deg):
    # segments meet at speed where the path runs straight on: the joined trajectory, as sent to
    # the motors every step, must still respect the Panda's velocity, acceleration and jerk
    client, arm, box, settle = scene
    tilt = math.radians(tilt_deg)
    b = box([0.06, 0.06, 0.02], [0.5, 0.0, 0.08], rpy=(tilt, 0, 0), fixed=True)
    normal = np.array([0.0, -math.sin(tilt), math.cos(tilt)])
    arm.trace = []
    try:
        rec = arm.pick(np.array([0.5, 0.0, 0.08]) + 0.02 * normal, PLACE, approach=-normal)
        commands = np.array(arm.trace)
    finally:
        arm.trace = None
    assert rec is not None and rec.sealed_body == b
    dt = arm.dt
    robot = arm.robot
    v = np.abs(np.diff(commands, axis=0)).max(axis=0) / dt
    a = np.abs(np.diff(commands, 2, axis=0)).max(axis=0) / dt ** 2
    j = np.abs(np.diff(commands, 3, axis=0)).max(axis=0) / dt ** 3
    assert np.all(v <= robot.v_max * 1.01)
    assert np.all(a <= robot.a_max * 1.02)
    assert np.all(j <= robot.j_max * 1.05)


def test_near_the_far_wall_a_tilted_pick_turns_the_tool_in_joint_space(scene):
    # 20° off vertical, leaning away from the far wall (x 0.71): the arm can hold that tilt at
    # the pre-pick point above the rim, but not up to the transfer height; 10° it can. The plan
    # turns the tool above the pre-pick point; the lift, planned where the cup stops, turns it
    # as high as it can hold the tilt.
    client, arm, box, settle = scene
    src = LAYOUT.source_bin
    b = box([0.04, 0.04, 0.03], [0.64, 0.0, src.floor_z + 0.03])
    settle()
    p = np.array([0.64, 0.0, top(client, b)])

    def approach(deg):
        return np.array([-math.sin(math.radians(deg)), 0.0, -math.cos(math.radians(deg))])

    mild = arm.plan_pick(p, PLACE, approach=approach(10.0))
    assert mild is not None and mild.entry_line is not None and mild.turn_up is None
    plan = arm.plan_pick(p, PLACE, approach=approach(20.0))
    assert plan is not None, arm.last_plan_error
    assert plan.entry_line is None and plan.entry is None and plan.turn_up is not None
    z_transfer = max(c.rim_z for c in LAYOUT.containers) + ArmSettings().carry_clearance
    up = arm.robot.fk(plan.turn_up.end)
    assert np.allclose(up[:3, 2], [0.0, 0.0, -1.0], atol=1e-4)  # the tool points down there
    assert abs(up[2, 3] - z_transfer) < 1e-4
    assert np.allclose(up[:2, 3], plan.descent_line.p0[:2], atol=1e-4)  # above the pre-pick
    assert np.allclose(plan.transfer.state(0.0)[0], plan.turn_up.end)  # starts where it ends
    assert np.abs(plan.transfer.state(0.0)[1]).max() == 0.0  # from rest
    rec, tips, rotations = _execute_traced(arm, plan)
    assert rec.sealed_body == b and rec.held_after_lift == b and rec.released == b
    settle(0.5)
    assert DEST.contains_xy(position(client, b)[:2])
    assert rec.tracking_max_mm <= 2.0
    # The lift: straight up from where the cup stopped, still tilted, to well above the pre-pick
    # point's height; then the turn, ending straight above that place with the tool down.
    down = rotations[:, :, 2] @ np.array([0.0, 0.0, -1.0])
    stop = int(np.argmin(tips[:, 2]))
    straight = np.flatnonzero((np.abs(down - down[stop]) < 1e-4)
                              & (np.abs(tips[:, :2] - tips[stop, :2]).max(axis=1) < 1e-3))
    straight = straight[straight >= stop]
    assert np.array_equal(straight, np.arange(stop, straight[-1] + 1))  # one stretch
    assert tips[straight[-1], 2] > plan.descent_line.p0[2] + 0.05
    above = np.flatnonzero((down > math.cos(math.radians(0.5)))
                           & (np.abs(tips[:, 2] - z_transfer) < 1e-3))
    above = above[above > straight[-1]][0]
    assert np.abs(tips[above, :2] - tips[stop, :2]).max() < 2e-3


def test_the_descent_stops_when_the_arm_strikes_something(scene):
    client, arm, box, settle = scene
    target = box([0.04, 0.04, 0.01], [0.5, 0.0, 0.02], mass=0.1)
    # a tall block beside the target: the cup passes it, the wrist above the cup does not
    post = box([0.03, 0.05, 0.12], [0.5 + 0.065, 0.0, 0.13], mass=1.0, sealable_=False,
               fixed=True)
    rec = arm.pick([0.5, 0.0, top(client, target)], PLACE)
    assert rec is not None, arm.last_plan_error
    assert rec.stopped_by == "arm" and rec.struck_body == post
    assert not rec.sealed and rec.stop_offset_m < -0.02  # stopped well before the target


@pytest.mark.parametrize("told", [False, True])
def test_a_heavy_box_standing_on_end_is_carried_gently_enough_not_to_peel(scene, told):
    # 18 x 12 x 6 cm and 0.9 kg standing on end, like the epsom salts box: its centre of mass
    # hangs 9 cm below the cup, so the transfer's sideways acceleration a makes a moment
    # m·a·h about the grasp. Told its payload, the arm slows the transfer until that moment is
    # within its share of the cup's peel moment; not told, the box peels off on the way.
    client, arm, box, settle = scene
    mass, half = 0.9, [0.06, 0.03, 0.09]
    xy = (0.55, -0.05)
    b = box(half, [*xy, LAYOUT.source_bin.floor_z + half[2] + 0.002], mass=mass)
    settle()
    point = [*xy, top(client, b)]
    share = arm.settings.inertial_moment_share * arm.gripper.settings.max_moment_nm
    brisk = arm.plan_pick(point, PLACE)
    gentle = arm.plan_pick(point, PLACE, payload=Payload(mass_kg=mass, com_depth_m=half[2]))
    assert brisk is not None and gentle is not None
    assert brisk.loaded_speed == pytest.approx(arm.settings.loaded_speed)
    assert mass * peak_sideways_acceleration(arm.robot, brisk.transfer) * half[2] > 1.3 * share
    assert mass * peak_sideways_acceleration(arm.robot, gentle.transfer) * half[2] <= 1.02 * share
    assert gentle.loaded_speed < brisk.loaded_speed
    assert gentle.transfer.duration > brisk.transfer.duration
    # the way to the box is that of the plan without the payload
    assert gentle.to_above_pick.duration == pytest.approx(brisk.to_above_pick.duration)
    rec = arm.execute(gentle if told else brisk)
    assert rec.sealed_body == b and rec.held_after_lift == b
    peeled = ("transfer", "peeled") in [(stage, e.kind) for stage, e in rec.events]
    assert peeled is not told
    if told:
        assert rec.released == b
        settle(0.5)
        assert DEST.contains_xy(position(client, b)[:2])


def test_a_light_payload_leaves_the_transfer_as_it_is(scene):
    client, arm, box, settle = scene
    b = box([0.05, 0.04, 0.03], [0.5, 0.0, LAYOUT.source_bin.floor_z + 0.032], mass=0.2)
    settle()
    point = [0.5, 0.0, top(client, b)]
    plain = arm.plan_pick(point, PLACE)
    told = arm.plan_pick(point, PLACE, payload=Payload(mass_kg=0.2, com_depth_m=0.03))
    assert told.loaded_speed == plain.loaded_speed
    assert told.transfer.duration == pytest.approx(plain.transfer.duration)


def test_no_transfer_at_full_speed_swings_the_cup_harder_than_the_assumed_bound():
    # the bound lets light payloads skip the check: it must hold for transfers from anywhere in
    # the source bin, top-down or tilted, at the Panda's full limits
    from scenes.world import World
    settings = ArmSettings(loaded_speed=1.0)
    with World() as w:
        arm = Arm(w.client, w.layout, settings=settings, static_ids=w.cell.static_ids)
        place = (*w.layout.destination_bin.center_xy, w.layout.destination_bin.rim_z + 0.22)
        peaks = []
        for x, y, z in itertools.product([0.4, 0.5, 0.6], [-0.1, 0.1], [0.05, 0.15]):
            for approach in ([0.0, 0.0, -1.0], [0.3, 0.0, -0.95], [-0.3, -0.3, -0.9]):
                plan = arm.plan_pick([x, y, z], place, approach)
                if plan is not None:
                    peaks += [peak_sideways_acceleration(arm.robot, seg)
                              for seg in (plan.transfer, plan.transfer_from_rest)]
    assert len(peaks) >= 20
    assert max(peaks) <= settings.full_speed_sideways_bound
    assert max(peaks) > 0.5 * settings.full_speed_sideways_bound  # not a loose bound


def test_the_inner_lip_holds_less_by_the_area_it_seals():
    s = SuctionSettings()
    inner = s.zone("small")
    assert inner.max_force_n == pytest.approx(s.max_force_n * (0.011 / 0.019) ** 2)  # 10 N
    assert inner.max_moment_nm == pytest.approx(inner.max_force_n * 0.011)
    assert inner.lip_circle_m == pytest.approx(0.9 * 0.011)
    assert s.zone("large") is s
    with pytest.raises(ValueError, match="unknown cup 'medium'; valid: large, small"):
        s.zone("medium")


@pytest.mark.parametrize("cup, mass, seals, held", [
    ("large", 0.1, False, False),  # the outer lip leaks over the edges of a 1.5 cm face
    ("small", 0.1, True, True),  # the inner lip lies on it, and holds 100 g
    ("small", 1.5, True, False)])  # but not 1.5 kg: it seals, and the box slides off
def test_on_a_narrow_face_the_inner_lip_seals_and_holds_what_its_force_allows(
        scene, cup, mass, seals, held):
    client, arm, box, settle = scene
    b = box([0.06, 0.0075, 0.01], [0.5, 0.0, 0.011], mass=mass)
    settle()
    plan = arm.plan_pick([0.5, 0.0, 0.021], PLACE, cup=cup)
    assert plan is not None and plan.cup == cup
    rec = arm.execute(plan)
    assert rec.contact and rec.contact_body == b
    assert rec.sealed is seals
    assert (rec.held_after_lift == b) is held


def test_the_transfer_height_keeps_a_hanging_object_clear_of_rims_and_pile(world):
    _, _, arm, _ = world
    rim = max(c.rim_z for c in LAYOUT.containers)  # the cardboard box's, 0.16 m
    margin, full = arm.settings.carry_margin, rim + arm.settings.carry_clearance
    assert arm.transfer_height() == pytest.approx(full)
    assert arm.transfer_height(0.05) == pytest.approx(rim + 0.05 + margin)
    assert arm.transfer_height(0.05, over_z=0.25) == pytest.approx(0.25 + 0.05 + margin)
    assert arm.transfer_height(0.05, over_z=0.10) == pytest.approx(rim + 0.05 + margin)
    assert arm.transfer_height(0.40) == pytest.approx(full)  # never above the full clearance


def test_a_pick_told_how_far_its_object_hangs_carries_it_lower_and_sooner(scene):
    client, arm, box, settle = scene
    src = LAYOUT.source_bin
    b = box([0.04, 0.03, 0.02], [0.5, 0.0, src.floor_z + 0.02])
    settle()
    p = [0.5, 0.0, top(client, b)]
    hang = p[2] - src.floor_z  # 4 cm: the box lies on the floor
    high = arm.plan_pick(p, PLACE)
    assert high.transfer_z == pytest.approx(arm.transfer_height())
    low_z = arm.transfer_height(hang)
    low = arm.plan_pick(p, (*DEST.center_xy, low_z), hang_m=hang)
    assert low.transfer_z == pytest.approx(low_z) and high.transfer_z > low_z + 0.1
    assert low.descent_line.p0[2] == pytest.approx(low_z)  # the descent starts there too
    rec, tips, _ = _execute_traced(arm, low)
    assert rec.held_after_lift == b and rec.released == b
    settle(0.5)
    assert DEST.contains_xy(position(client, b)[:2])
    # from the moment the tip rose above the rims to the release, the box's bottom, `hang`
    # below the tip, cleared every rim by at least half the margin
    rim = max(c.rim_z for c in LAYOUT.containers)
    stop = int(np.argmin(tips[:, 2]))
    carried = tips[stop:, 2]
    above = carried[int(np.argmax(carried >= low_z - 1e-3)):]
    assert above.min() - hang >= rim + arm.settings.carry_margin / 2 - 1e-3
    arm.reset()
    again = box([0.04, 0.03, 0.02], [0.5, 0.0, src.floor_z + 0.02])  # the same pick, carried high
    settle()
    high_rec = arm.execute(arm.plan_pick(p, PLACE))
    assert high_rec.released == again
    assert rec.motion_time_s < high_rec.motion_time_s - 0.4


def test_home_from_low_over_the_bin_rises_first_where_the_way_there_would_hit_the_cell(world):
    client, cell, arm, _ = world
    # the tool pointing down 31 cm over the source bin, on an IK branch (elbow low) whose
    # joint-space way home strikes the cell
    q = np.array([-1.5547, 1.3072, 2.1666, -2.3322, -0.9576, 1.3567, 1.1466])
    arm.reset(q)
    tip = arm.robot.fk(q)[:3, 3]
    assert np.allclose(tip, [0.399, 0.03, 0.311], atol=2e-3)
    assert arm.plan_to(arm.robot.home, "home") is None
    assert "hit the cell" in arm.last_plan_error
    rec = arm.go_home()
    assert np.abs(arm.q - arm.robot.home).max() < 1e-2
    assert rec.duration_s > 0.3
    arm.reset()
