"""Pushing over an object the cup cannot seal on: the stroke's geometry from the depth image,
the arm's push in the simulator, and the task loop's use of it."""
from dataclasses import replace

import numpy as np
import pybullet as pb
import pytest

from perception.oracle import OracleSegmenter
from picker.arm import PandaManipulator
from picker.cup import push_params, suction_params
from picker.episode import PickResult, PushResult, TaskSpec, run_task
from picker.push import PushParams, plan_drag, plan_topple
from picker.suction_point import BinGeometry, find_suction_point
from scenes.catalog import resolve
from scenes.world import World

# The soap bar (9.5 × 6 × 3.5 cm) stood on its long edge: 6 cm tall, a top 3.5 cm wide that the
# cup's 3.8 cm lip cannot seal on, and vertical sides.
ON_EDGE = tuple(pb.getQuaternionFromEuler((np.pi / 2, 0.0, 0.0)))
SOAP_XY = (0.50, 0.0)


@pytest.fixture()
def soap_on_edge():
    w = World()
    w.add_object(resolve("irish_spring_soap"), (*SOAP_XY, w.layout.source_bin.floor_z + 0.031),
                 ON_EDGE)
    w.settle()
    yield w
    w.close()


def _soap_point(world):
    obs = world.observe()
    geo = BinGeometry.from_container(world.layout.source_bin)
    vis = obs.truth[0].visible
    return obs, geo, find_suction_point(obs.depth, obs.K, obs.cam_pose, vis, geo, suction_params())


def test_the_soap_on_edge_offers_no_seal_and_strokes_across_its_thin_side(soap_on_edge):
    w = soap_on_edge
    assert w.top_z(0) == pytest.approx(w.layout.source_bin.floor_z + 0.06, abs=0.004)
    obs, geo, sp = _soap_point(w)
    assert sp is not None and sp.quality == 0.0  # the premise: nothing to seal on
    strokes = plan_topple(obs.truth[0].visible, obs.depth, obs.K, obs.cam_pose, geo, push_params())
    assert strokes
    best = strokes[0]
    # Across the thin side (the bar's 3.5 cm lies along the world's y axis once stood on edge).
    assert abs(best.direction[1]) > 0.9 and best.direction[2] == 0.0
    top_z = w.layout.source_bin.floor_z + 0.06
    assert best.top[2] == pytest.approx(top_z, abs=0.004)
    assert best.start[2] == pytest.approx(best.top[2] - PushParams().below_top_m)
    assert best.end[2] == best.start[2]
    # It starts behind the bar with the cup clear of it (half the bar, the cup's radius and a
    # margin from the bar's middle) and ends past the middle.
    along = (best.start[:2] - np.asarray(SOAP_XY)) @ best.direction[:2]
    assert along < -(0.0175 + 0.019)
    assert (best.end[:2] - np.asarray(SOAP_XY)) @ best.direction[:2] > 0.02


@pytest.mark.parametrize("plan", [plan_topple, plan_drag])
def test_a_flat_object_is_neither_pushed_nor_dragged(plan):
    w = World()
    try:
        w.add_object(resolve("irish_spring_soap"), (*SOAP_XY, w.layout.source_bin.floor_z + 0.02))
        w.settle()
        obs = w.observe()
        geo = BinGeometry.from_container(w.layout.source_bin)
        assert plan(obs.truth[0].visible, obs.depth, obs.K, obs.cam_pose, geo) == []
    finally:
        w.close()


def test_the_arm_pushes_the_soap_over_onto_a_face_it_can_seal_on(soap_on_edge):
    w = soap_on_edge
    obs, geo, _ = _soap_point(w)
    stroke = plan_topple(obs.truth[0].visible, obs.depth, obs.K, obs.cam_pose, geo,
                         push_params())[0]
    arm = PandaManipulator(w)
    result = arm.push(stroke)
    w.settle()
    assert result is not None and result.stopped_by == "travel"
    assert result.moved == (0,) and result.motion_s > 1.0
    assert result.pushed_m == pytest.approx(float(np.linalg.norm(stroke.end - stroke.start)),
                                            abs=1e-4)  # the line starts where IK put the tip
    # Toppled onto a broad face: 3.5 cm tall now, inside the bin, and the cup can seal on it.
    assert w.top_z(0) == pytest.approx(w.layout.source_bin.floor_z + 0.035, abs=0.004)
    assert w.container_of(0) == "source_bin"
    _, _, sp = _soap_point(w)
    assert sp is not None and sp.quality > 0.5
    assert np.abs(arm.arm.q - arm.arm.robot.home).max() < 1e-3  # back home, out of view


class FlatteningArm:
    """A stand-in arm that can pick nothing on edge, and whose push lays the object flat."""

    def __init__(self, world, can_push=True):
        self.world, self.pushes, self.picked = world, [], []
        if not can_push:
            self.push = None

    def plan(self, suction, destination, label=None, pile_top_z=None):
        return suction, destination

    def execute(self, plan):
        obj = self.world.objects[0]
        box = next(c for c in self.world.layout.containers if c.name == plan[1])
        pb.resetBasePositionAndOrientation(obj.body_id, (*box.center_xy, 0.06), (0, 0, 0, 1),
                                           physicsClientId=self.world.client)
        self.picked.append(obj.spec.name)
        return PickResult(obj.instance_id, True, 4.0)

    def push(self, stroke):
        self.pushes.append(stroke)
        obj = self.world.objects[0]
        pb.resetBasePositionAndOrientation(
            obj.body_id, (*SOAP_XY, self.world.layout.source_bin.floor_z + 0.02), (0, 0, 0, 1),
            physicsClientId=self.world.client)
        return PushResult("travel", 0.08, (obj.instance_id,), 3.0)


def test_the_loop_pushes_when_nothing_can_be_sealed_on_then_picks(soap_on_edge):
    arm, records = FlatteningArm(soap_on_edge), []
    spec = TaskSpec(max_attempts=5, suction=suction_params(), push=push_params())
    ep = run_task(soap_on_edge, OracleSegmenter(), arm, spec, records.append)
    assert len(arm.pushes) == 1 and arm.picked == ["irish_spring_soap"]
    assert [r["outcome"] for r in records] == ["success"]  # the push is not an attempt
    assert records[0]["attempt"] == 0
    assert ep["status"] == "completed" and ep["attempts"] == 1
    (push,) = ep["pushes"]
    assert push["object"] == "irish_spring_soap" and push["instance_id"] == 0
    assert push["moved"] == [0] and push["stopped_by"] == "travel"
    assert push["left_source"] == []  # laid flat inside the bin


def test_without_pushes_the_loop_ends_with_nothing_pickable(soap_on_edge):
    for arm, spec in ((FlatteningArm(soap_on_edge, can_push=False), TaskSpec()),
                      (FlatteningArm(soap_on_edge), TaskSpec(max_pushes=0))):
        spec = TaskSpec(max_attempts=5, suction=suction_params(), max_pushes=spec.max_pushes)
        ep = run_task(soap_on_edge, OracleSegmenter(), arm, spec, lambda r: None)
        assert ep["status"] == "nothing_pickable" and ep["attempts"] == 0
        assert ep["pushes"] == [] and ep["left_in_source"] == 1


def test_a_steep_face_is_tried_on_the_wider_cone_only_when_nothing_else_can_be():
    # A DVD case leaning 60°, held there (static): beyond the usual cone's reach (30° of tilt +
    # the seal's 20°) but within the wider one's (45° + 20°).
    w = World()
    try:
        w.add_object(resolve("robots_dvd"), (*SOAP_XY, w.layout.source_bin.floor_z + 0.09),
                     pb.getQuaternionFromEuler((np.radians(60.0), 0.0, 0.0)))
        pb.changeDynamics(w.objects[0].body_id, -1, mass=0.0, physicsClientId=w.client)
        arm = FlatteningArm(w, can_push=False)
        ep = run_task(w, OracleSegmenter(), arm,
                      TaskSpec(max_attempts=5, suction=suction_params()), lambda r: None)
        assert ep["status"] == "nothing_pickable" and arm.picked == []
        records = []
        spec = TaskSpec(max_attempts=5, suction=suction_params(),
                        steep_suction=suction_params(steep=True))
        ep = run_task(w, OracleSegmenter(), arm, spec, records.append)
        assert arm.picked == ["robots_dvd"] and ep["status"] == "completed"
        assert records[0]["steep_cone"]
        approach = np.asarray(records[0]["suction"]["approach"])
        assert np.degrees(np.arccos(-approach[2])) > 30.0  # tilted beyond the usual cone
    finally:
        w.close()


def _bar_against_the_wall(w, raised_m=0.0):
    """The bar on edge along the +y wall, 1 mm from it, on a static block `raised_m` tall."""
    geo = BinGeometry.from_container(w.layout.source_bin)
    y = geo.hi_xy[1] - 0.0175 - 0.001
    if raised_m > 0:
        pb.createMultiBody(0.0, pb.createCollisionShape(
            pb.GEOM_BOX, halfExtents=[0.05, 0.02, raised_m / 2], physicsClientId=w.client),
            basePosition=[0.5, y, geo.floor_z + raised_m / 2], physicsClientId=w.client)
    w.add_object(resolve("irish_spring_soap"), (0.5, y, geo.floor_z + raised_m + 0.031), ON_EDGE)
    pb.changeDynamics(w.objects[0].body_id, -1, mass=0.0, physicsClientId=w.client)
    obs = w.observe()
    return geo, plan_topple(obs.truth[0].visible, obs.depth, obs.K, obs.cam_pose, geo,
                            push_params())


def test_a_top_against_a_wall_is_met_by_a_stroke_shifted_away_from_it():
    # No stroke across the bar has room (the cup would have to go down between the bar and the
    # wall, or push it into the wall), and one along it through the top's middle would bring the
    # cup within 1.9 cm of the wall.
    w = World()
    try:
        geo, strokes = _bar_against_the_wall(w)
        assert strokes
        wall = push_params().cup_radius_m + push_params().wall_margin_m
        for s in strokes:
            assert abs(s.direction[0]) > 0.99  # along the wall
            assert s.start[1] < s.top[1] - 0.005  # the line shifted away from the wall...
            assert s.top[1] - s.start[1] <= push_params().cup_radius_m  # ...the cup still on the top
            assert geo.clearance_xy(np.stack([s.start[:2], s.end[:2]])).min() >= wall - 1e-9
    finally:
        w.close()


def test_a_top_against_a_wall_above_the_rim_is_not_pushed_along_it():
    # The same bar raised so that its top stands above the rim: pushed along the wall from
    # there, it could go over it.
    w = World()
    try:
        rim = w.layout.source_bin.rim_z
        floor = w.layout.source_bin.floor_z
        geo, strokes = _bar_against_the_wall(w, raised_m=rim - floor - 0.02)
        assert w.top_z(0) > rim
        assert strokes == []
    finally:
        w.close()


@pytest.mark.parametrize("cups, outcome", [(("large", "small"), "success"), (("large",), None)])
def test_glue_sticks_on_end_are_taken_with_the_inner_lip(cups, outcome):
    # On end, the glue sticks show a 9 × 3 cm top: the outer lip cannot lie on it all round,
    # the inner one can, and takes it at once. With the outer lip alone, the box is pushed over
    # first, which costs a push and, against a wall, may not be possible.
    w = World()
    try:
        w.add_object(resolve("glue_sticks"), (*SOAP_XY, w.layout.source_bin.floor_z + 0.081),
                     tuple(pb.getQuaternionFromEuler((0.0, np.pi / 2, 0.0))))
        w.settle()
        spec = TaskSpec(max_attempts=1, suction=suction_params(), push=push_params(),
                        inner_suction=suction_params(cup="small") if "small" in cups else None)
        records = []
        ep = run_task(w, OracleSegmenter(), PandaManipulator(w), spec, records.append)
    finally:
        w.close()
    if outcome is None:  # pushed over first, then picked lying on its broad face
        assert [p["object"] for p in ep["pushes"]] == ["glue_sticks"]
        assert records[0]["outcome"] == "success" and records[0]["suction"]["cup"] == "large"
    else:
        assert records[0]["outcome"] == outcome and records[0]["suction"]["cup"] == "small"
        assert ep["pushes"] == []


@pytest.fixture()
def soap_against_the_wall():
    """The bar on edge along the +y wall, 1 mm from it, free to fall."""
    w = World()
    geo = BinGeometry.from_container(w.layout.source_bin)
    w.add_object(resolve("irish_spring_soap"), (0.5, geo.hi_xy[1] - 0.0175 - 0.001,
                                                geo.floor_z + 0.031), ON_EDGE)
    w.settle()
    yield w, geo
    w.close()


def test_a_top_against_a_wall_is_dragged_away_from_it(soap_against_the_wall):
    w, geo = soap_against_the_wall
    obs = w.observe()
    drags = plan_drag(obs.truth[0].visible, obs.depth, obs.K, obs.cam_pose, geo, push_params())
    assert drags and all(d.press and d.kind == "drag" for d in drags)
    best = drags[0]
    assert best.direction[1] < -0.99  # across the bar, away from the wall
    params = push_params()
    assert best.start[2] == pytest.approx(best.top[2] - params.press_m)  # pressing on the top
    assert best.top[2] == pytest.approx(geo.floor_z + 0.06, abs=0.004)
    # The cup as near the top's middle (1.85 cm from the wall) as the wall allows: its edge
    # 5 mm (the margin) off the wall, 2.4 cm from it, so that its disc covers the 3.5 cm top
    # across, from 5 mm off the wall to past the top's far edge.
    wall = params.cup_radius_m + params.wall_margin_m
    assert geo.clearance_xy(best.start[:2])[0] == pytest.approx(wall, abs=0.003)
    far_edge = geo.hi_xy[1] - 0.001 - 0.035
    assert best.start[1] - params.cup_radius_m < far_edge - 0.003
    assert np.linalg.norm(best.end - best.start) == pytest.approx(params.drag_m)


def test_a_drag_is_shortened_to_the_room_a_wall_ahead_leaves(soap_against_the_wall):
    # The planner knows the bin only by its geometry: a bin whose far wall is nearer gives the
    # drag less room.
    w, geo = soap_against_the_wall
    obs = w.observe()
    params = push_params()
    wall = params.cup_radius_m + params.wall_margin_m
    start = plan_drag(obs.truth[0].visible, obs.depth, obs.K, obs.cam_pose, geo, params)[0].start
    for room, length in ((0.06, 0.06 - wall), (0.04, None)):  # from the start to the far wall
        narrow = replace(geo, lo_xy=(geo.lo_xy[0], float(start[1]) - room))
        drags = plan_drag(obs.truth[0].visible, obs.depth, obs.K, obs.cam_pose, narrow, params)
        if length is None:  # 1.6 cm left: less than MIN_DRAG_M
            assert drags == []
        else:
            assert np.linalg.norm(drags[0].end - drags[0].start) == pytest.approx(length,
                                                                                abs=0.003)
            assert narrow.clearance_xy(drags[0].end[:2])[0] >= wall - 1e-9


def test_the_arm_drags_a_bar_off_the_wall_onto_its_broad_face(soap_against_the_wall):
    w, geo = soap_against_the_wall
    obs = w.observe()
    drag = plan_drag(obs.truth[0].visible, obs.depth, obs.K, obs.cam_pose, geo, push_params())[0]
    arm = PandaManipulator(w)
    result = arm.push(drag)
    w.settle()
    assert result is not None and result.stopped_by == "travel" and result.moved == (0,)
    # Toppled away from the wall onto a broad face: 3.5 cm tall, in the bin, sealable.
    assert w.top_z(0) == pytest.approx(geo.floor_z + 0.035, abs=0.004)
    assert w.container_of(0) == "source_bin"
    _, _, sp = _soap_point(w)
    assert sp is not None and sp.quality > 0.5


class StandingArm(FlatteningArm):
    """A stand-in arm whose pushes and drags leave the object as it stands."""

    def push(self, stroke):
        self.pushes.append(stroke)
        return PushResult("travel", 0.05, (), 3.0)


class ShiftingArm(StandingArm):
    """...and whose strokes move it, yet leave it standing."""

    def push(self, stroke):
        super().push(stroke)
        return PushResult("travel", 0.05, (self.world.objects[0].instance_id,), 3.0)


@pytest.mark.parametrize("arm_class, kinds", [
    (StandingArm, ["push", "drag"]),  # neither moved it: each once
    (ShiftingArm, ["push", "push", "drag", "drag"]),  # each moved it: each once more
])
def test_an_object_left_standing_is_pushed_and_dragged_then_left(soap_on_edge, arm_class, kinds):
    arm = arm_class(soap_on_edge)
    spec = TaskSpec(max_attempts=5, suction=suction_params(), push=push_params())
    ep = run_task(soap_on_edge, OracleSegmenter(), arm, spec, lambda r: None)
    assert [p.kind for p in arm.pushes] == kinds
    assert [p["kind"] for p in ep["pushes"]] == kinds
    assert ep["status"] == "nothing_pickable" and ep["attempts"] == 0


def test_a_stroke_is_made_again_only_after_one_of_its_kind_that_moved_the_object():
    from picker.episode import _may_make
    assert _may_make("drag", []) and _may_make("drag", [("push", False)])
    assert not _may_make("drag", [("drag", False)])
    assert _may_make("drag", [("push", False), ("drag", True)])
    assert not _may_make("drag", [("drag", True), ("drag", True)])
