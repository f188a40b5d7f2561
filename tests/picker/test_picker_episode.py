"""The task loop's logic in the simulated cell, with a stand-in arm that moves the object under the
suction point straight to its destination (the real arm is exercised by the end-to-end test)."""
import numpy as np
import pybullet as pb
import pytest

from perception.oracle import OracleSegmenter
from picker.episode import LOW_SEAL_QUALITY, PickResult, TaskSpec, _demote, choose, run_task
from picker.strategies import Decision
from picker.suction_point import SuctionPoint, approach_variants
from scenes.catalog import resolve
from scenes.world import World

BOOK, CRAYONS, ERASER = (0.50, 0.0, 0.017), (0.52, 0.02, 0.037), (0.40, -0.13, 0.03)


class TeleportArm:
    """Plans everything; executing a plan puts the body under the suction point into the middle
    of the destination, as a perfect arm would."""

    def __init__(self, world, reachable=True, place_z=0.06):
        self.world, self.reachable, self.picked, self.place_z = world, reachable, [], place_z
        self.told: list[int | None] = []  # the label each plan was told

    def plan(self, suction, destination, label=None, pile_top_z=None):
        self.told.append(label)
        return (suction, destination) if self.reachable else None

    def execute(self, plan):
        suction, destination = plan
        w = self.world
        p = np.asarray(suction.position)
        hit = pb.rayTest((p + [0, 0, 0.05]).tolist(), (p - [0, 0, 0.01]).tolist(),
                         physicsClientId=w.client)[0][0]
        obj = next((o for o in w.objects if o.body_id == hit), None)
        if obj is None:
            return PickResult(None, False, 1.0, "no body under the cup")
        box = next(c for c in w.layout.containers if c.name == destination)
        pb.resetBasePositionAndOrientation(obj.body_id, (*box.center_xy, self.place_z),
                                           (0, 0, 0, 1), physicsClientId=w.client)
        self.picked.append(obj.spec.name)
        return PickResult(obj.instance_id, True, 4.0)


@pytest.fixture()
def world():
    w = World()
    w.add_object(resolve("green_book"), BOOK)
    w.add_object(resolve("crayons"), CRAYONS)  # lies on the book
    w.add_object(resolve("expo_eraser"), ERASER)
    w.settle()
    yield w
    w.close()


def test_random_picking_clears_the_bin_top_first(world):
    arm, records = TeleportArm(world), []
    ep = run_task(world, OracleSegmenter(), arm, TaskSpec(max_attempts=10), records.append)
    assert ep["status"] == "completed" and ep["completed"] and ep["attempts"] == 3
    assert arm.picked.index("crayons") < arm.picked.index("composition_book")
    assert [r["outcome"] for r in records] == ["success"] * 3
    first = records[0]
    assert first["reason"] == "fully_visible" and first["n_instances"] == 3
    assert first["plan_ms"] > 0 and first["motion_s"] == 4.0
    assert first["suction"]["quality"] > 0.5
    assert all(r["destination"] == "destination_bin" for r in records)


def test_naive_picking_pulls_the_book_first(world):
    arm = TeleportArm(world)
    run_task(world, OracleSegmenter(), arm, TaskSpec(strategy="naive", max_attempts=10),
             lambda r: None)
    assert arm.picked[0] == "composition_book"  # the largest visible area


def test_target_picking_removes_the_obstacle_then_boxes_the_target(world):
    arm, records = TeleportArm(world), []
    ep = run_task(world, OracleSegmenter(), arm, TaskSpec(target_label=8, max_attempts=10),
                  records.append)
    assert arm.picked == ["crayons", "composition_book"]
    assert [r["destination"] for r in records] == ["destination_bin", "cardboard_box"]
    assert arm.told == [r["label"] for r in records]  # the detected object's, for its payload
    assert ep["status"] == "completed" and ep["target_boxed"]
    assert ep["picks_to_target"] == 2 and ep["min_obstacles"] == 1
    assert records[1]["is_target"] and not records[0]["is_target"]


def test_absent_target_ends_as_target_not_found(world):
    arm = TeleportArm(world)
    ep = run_task(world, OracleSegmenter(), arm, TaskSpec(target_label=37, max_attempts=10),
                  lambda r: None)
    assert ep["status"] == "target_not_found" and not ep["target_boxed"]
    assert len(arm.picked) == 3  # random picking emptied the bin looking for it


@pytest.mark.parametrize("strategy, reasons", [
    ("occlusion", ["fully_visible"]),
    # support picking lifts the book from under the crayons before it gives up
    ("support", ["fully_visible", "lift_loaded"])])
def test_an_arm_that_reaches_nothing_gives_up_at_once(world, strategy, reasons):
    # Nothing moves after an unreachable attempt: the objects the arm could not plan are left
    # alone, and the book under the crayons is no candidate while they lie on it, but as the
    # support strategy's last resort.
    records = []
    ep = run_task(world, OracleSegmenter(), TeleportArm(world, reachable=False),
                  TaskSpec(strategy=strategy, max_attempts=10), records.append)
    assert [r["outcome"] for r in records] == ["unreachable"] * len(reasons)
    assert [r["reason"] for r in records] == reasons
    # every candidate worth a plan was tried, at a second place as well
    assert records[0]["candidates_tried"] == 4
    assert ep["status"] == "nothing_pickable" and ep["left_in_source"] == 3
    assert "frame" in records[0]  # failures keep their decision frame


def test_after_an_unreachable_attempt_an_object_not_yet_planned_is_picked():
    # Four objects apart on the floor, each fully visible; the arm refuses its first MAX_PLANS
    # plans. They cover three objects (a point and a second point each); the fourth, not yet
    # planned, is picked on the next look, and the three are left alone.
    from picker.episode import MAX_PLANS
    w = World()
    for name, xy in (("expo_eraser", (0.36, -0.10)), ("scotch_sponges", (0.36, 0.10)),
                     ("mouse_traps", (0.62, -0.10)), ("glue_sticks", (0.62, 0.10))):
        w.add_object(resolve(name), (*xy, 0.03))
    w.settle()
    arm = TeleportArm(w)
    plans = {"n": 0}
    plan = arm.plan

    def refuse_at_first(suction, destination, label=None, pile_top_z=None):
        plans["n"] += 1
        return None if plans["n"] <= MAX_PLANS else plan(suction, destination, label)
    arm.plan = refuse_at_first
    records = []
    try:
        ep = run_task(w, OracleSegmenter(), arm, TaskSpec(max_attempts=10), records.append)
    finally:
        w.close()
    # the fourth goes first; the three left alone get one more try before the bin is given up,
    # since it has changed since they were, and the arm now plans them
    assert [r["outcome"] for r in records] == ["unreachable"] + ["success"] * 4
    assert records[0]["candidates_tried"] == MAX_PLANS
    assert len(arm.picked) == 4 and ep["left_in_source"] == 0
    assert ep["status"] == "completed"


def test_an_arm_that_never_seals_is_stuck_after_failures_in_a_row(world):
    arm = TeleportArm(world)
    arm.execute = lambda plan: PickResult(None, False, 2.0, "no seal")
    records = []
    ep = run_task(world, OracleSegmenter(), arm,
                  TaskSpec(max_attempts=10, max_failures_in_a_row=3), records.append)
    assert [r["outcome"] for r in records] == ["grasp_failed"] * 3
    assert ep["status"] == "stuck"
    # The failure memory turns the loop to the other candidate rather than repeat itself.
    assert records[0]["object"] != records[1]["object"]


def test_an_object_whose_approach_struck_the_arm_is_not_tried_again(world):
    # The arm strikes something above the cup on every descent: each candidate is tried once,
    # where after a seal that did not form it is tried twice; then the loop stops. (Nothing
    # moves: the same pile serves both runs.)
    tried = {}
    for struck in (True, False):
        arm = TeleportArm(world)
        arm.execute = lambda plan: PickResult(None, False, 2.0, "no seal", arm_struck=struck)
        records = []
        ep = run_task(world, OracleSegmenter(), arm,
                      TaskSpec(max_attempts=10, max_failures_in_a_row=10), records.append)
        tried[struck] = [r["object"] for r in records]
        assert all(r["outcome"] == "grasp_failed" for r in records)
        assert ep["status"] != "completed" and ep["left_in_source"] == 3
    assert len(tried[True]) == len(set(tried[True])) >= 2
    assert sorted(tried[False]) == sorted(tried[True] * 2)


def test_a_destination_heaped_above_its_rim_has_its_tote_exchanged(world):
    # The stand-in arm leaves every object resting high on the destination's heap (kept there
    # by making it static for the test: it must not fall before the check).
    rim = world.layout.destination_bin.rim_z
    arm = TeleportArm(world, place_z=rim + 0.05)
    real_execute = arm.execute

    def execute_and_freeze(plan):
        result = real_execute(plan)
        body = world.object(result.sealed).body_id
        pb.changeDynamics(body, -1, mass=0.0, physicsClientId=world.client)
        return result

    arm.execute = execute_and_freeze
    records = []
    ep = run_task(world, OracleSegmenter(), arm, TaskSpec(max_attempts=10), records.append)
    assert [r["outcome"] for r in records] == ["success"] * 3
    assert all(r["above_rim"] for r in records)
    assert ep["tote_swaps"] == 3 and ep["completed"] and ep["status"] == "completed"
    assert world.objects == []  # every object left the cell with its tote


def _sp(tilt_deg, quality=0.9):
    n = np.array([0.0, np.sin(np.radians(tilt_deg)), np.cos(np.radians(tilt_deg))])
    return SuctionPoint(np.zeros(3), n, -n, (0, 0), quality, 0.0, 1.0, 100)


class ScriptedArm:
    """Plans only what `accept(suction, destination)` allows; records what it was asked."""

    def __init__(self, accept):
        self.accept, self.asked, self.labels = accept, [], []

    def plan(self, suction, destination, label=None, pile_top_z=None):
        self.asked.append((suction, destination))
        self.labels.append(label)
        return "plan" if self.accept(suction, destination) else None


def test_choose_skips_what_cannot_seal_tries_less_tilted_approaches_then_the_fallback():
    points = {0: _sp(25.0, quality=0.0), 1: _sp(25.0), 2: _sp(0.0)}
    # Candidate 0 cannot seal (never planned); 1 plans only when nearly straight down.
    arm = ScriptedArm(lambda sp, dest: sp.approach[2] < -0.98)  # within about 11° of vertical
    fallback = Decision((2,), "cardboard_box", "target", 2)
    d = Decision((0, 1), "destination_bin", "clear_target", 2, fallback=fallback)
    c = choose(d, points.get, arm, variants=lambda i, sp: approach_variants(sp))
    assert c.index == 1 and c.decision is d and c.tried == 2
    assert c.suction.approach[2] == pytest.approx(-np.cos(np.radians(10.0)))  # 25° − 15°
    assert [sp is points[0] for sp, _ in arm.asked] == [False, False]
    # When no obstacle can be planned, the target itself is picked.
    arm = ScriptedArm(lambda sp, dest: dest == "cardboard_box")
    c = choose(d, points.get, arm, variants=lambda i, sp: approach_variants(sp))
    assert c.index == 2 and c.decision is fallback and c.plan == "plan"
    # Nothing worth a plan anywhere: considered stays 0, the loop gives up.
    c = choose(Decision((0,), "destination_bin", "x"), points.get, arm)
    assert c.considered == 0 and c.plan is None


def test_each_plan_is_told_the_label_of_its_candidate_fallbacks_included():
    points = {0: _sp(0.0), 1: _sp(0.0), 2: _sp(0.0)}
    labels = {0: 11, 1: 40, 2: 8}  # the epsom salts, the spray bottle, the book
    fallback = Decision((2,), "cardboard_box", "target", 2)
    d = Decision((0, 1), "destination_bin", "clear_target", 2, fallback=fallback)
    arm = ScriptedArm(lambda sp, dest: dest == "cardboard_box")
    c = choose(d, points.get, arm, label_of=labels.get)
    assert c.index == 2 and arm.labels == [11, 40, 8]
    arm = ScriptedArm(lambda sp, dest: True)
    choose(d, points.get, arm)
    assert arm.labels == [None]  # not told: the arm plans without a payload


def test_a_point_unlikely_to_seal_waits_for_the_other_candidates_then_gets_its_turn():
    rough = _sp(0.0, quality=LOW_SEAL_QUALITY - 0.01)
    points = {0: rough, 1: _sp(0.0, quality=LOW_SEAL_QUALITY), 2: _sp(0.0)}
    d = Decision((0, 1), "destination_bin", "fully_visible", more=lambda: (2,))
    arm = ScriptedArm(lambda sp, dest: True)
    c = choose(d, points.get, arm)
    assert c.index == 1 and [sp for sp, _ in arm.asked] == [points[1]]
    # when none of the others can be planned, the rough one is tried, before the fallback
    fallback = Decision((2,), "cardboard_box", "target", 2)
    d = Decision((0, 1), "destination_bin", "fully_visible", more=lambda: (2,),
                 fallback=fallback)
    arm = ScriptedArm(lambda sp, dest: sp is rough or dest == "cardboard_box")
    c = choose(d, points.get, arm)
    assert c.index == 0 and c.decision is d and c.considered == 3
    assert [sp for sp, _ in arm.asked] == [points[1], points[2], rough]


def test_an_unplannable_point_gets_one_more_point_on_the_same_object_before_the_next_one():
    first, second, there = _sp(0.0), _sp(0.0), _sp(0.0)
    points = {0: first, 1: second}
    asked_elsewhere = []

    def elsewhere(i, sp):
        asked_elsewhere.append((i, sp))
        return there if i == 0 else None

    d = Decision((0, 1), "destination_bin", "fully_visible")
    c = choose(d, points.get, ScriptedArm(lambda sp, dest: sp is there), elsewhere=elsewhere)
    assert c.index == 0 and c.suction is there and c.tried == 2
    assert asked_elsewhere == [(0, first)]
    # the other place cannot be planned either: the next candidate, which gets its own try
    asked_elsewhere.clear()
    c = choose(d, points.get, ScriptedArm(lambda sp, dest: sp is second), elsewhere=elsewhere)
    assert c.index == 1 and c.tried == 3 and asked_elsewhere == [(0, first)]
    # a point that cannot seal is never planned, wherever it lies
    there_unsealable = _sp(0.0, quality=0.0)
    c = choose(Decision((0,), "destination_bin", "x"), points.get,
               ScriptedArm(lambda sp, dest: sp is there_unsealable),
               elsewhere=lambda i, sp: there_unsealable)
    assert c.plan is None and c.tried == 1


def test_a_deferred_fallback_is_built_only_when_nothing_before_it_can_be_planned():
    points = {0: _sp(0.0), 1: _sp(0.0)}
    built = []

    def later():
        built.append(True)
        return Decision((1,), "destination_bin", "later")

    d = Decision((0,), "destination_bin", "first", fallback=later)
    c = choose(d, points.get, ScriptedArm(lambda sp, dest: True))
    assert c.index == 0 and not built
    c = choose(d, points.get, ScriptedArm(lambda sp, dest: sp is points[1]))
    assert c.index == 1 and c.decision.reason == "later" and len(built) == 1
    # demoted, it stays deferred, and is demoted in turn once built
    demoted = _demote(d, lambda i: 2 if i == 1 else 0)
    assert demoted.candidates == (0,) and len(built) == 1
    assert demoted.next().candidates == () and len(built) == 2


def test_an_object_that_failed_goes_after_the_further_candidates_which_stay_deferred():
    asked = []

    def further():
        asked.append(True)
        return (3, 4)

    d = Decision((1, 2), "destination_bin", "fully_visible", more=further)
    demoted = _demote(d, lambda i: {1: 1, 4: 2}.get(i, 0))
    assert demoted.candidates == (2,) and not asked
    # 1 failed once: after 3; 4 failed twice: left out
    assert list(demoted.ranked()) == [2, 3, 1] and len(asked) == 1
    points = {i: _sp(0.0) for i in range(5)}
    c = choose(demoted, points.get, ScriptedArm(lambda sp, dest: sp is points[3]))
    assert c.index == 3 and c.tried == 2


def test_an_object_that_failed_twice_is_left_alone(world):
    arm = TeleportArm(world)
    arm.execute = lambda plan: PickResult(None, False, 2.0, "no seal")
    records = []
    ep = run_task(world, OracleSegmenter(), arm, TaskSpec(strategy="occlusion", max_attempts=20),
                  records.append)
    tried = [r["object"] for r in records]
    assert sorted(tried) == ["crayons", "crayons", "expo_eraser", "expo_eraser"]
    # The book stays under the crayons: never a candidate while they lie on it.
    assert ep["status"] == "nothing_pickable" and ep["left_in_source"] == 3
    assert sorted(ep["left_objects"]) == sorted(ep["objects"])


def test_with_the_last_resort_the_book_under_what_was_left_alone_is_tried(world):
    arm = TeleportArm(world)
    arm.execute = lambda plan: PickResult(None, False, 2.0, "no seal")
    records = []
    ep = run_task(world, OracleSegmenter(), arm, TaskSpec(strategy="occlusion", max_attempts=20,
                                                          last_resort=True),
                  records.append)
    tried = [r["object"] for r in records]
    assert sorted(tried[:4]) == ["crayons", "crayons", "expo_eraser", "expo_eraser"]
    # The crayons, left alone, hold the book no longer: it is the last resort, and fails too;
    # five failures in a row end the episode.
    assert [(r["object"], r["reason"]) for r in records[4:]] == [
        ("composition_book", "under_unpickable")]
    assert ep["status"] == "stuck" and ep["left_in_source"] == 3


def test_what_lies_under_an_object_that_cannot_be_picked_is_the_last_resort(world):
    # The cup never seals on the crayons, which lie on the book: after their two failures the
    # book is lifted from under them rather than the bin given up (`last_resort`; without it,
    # the test above).
    arm = TeleportArm(world)
    teleport = arm.execute

    def execute(plan):
        p = np.asarray(plan[0].position)
        hit = pb.rayTest((p + [0, 0, 0.05]).tolist(), (p - [0, 0, 0.01]).tolist(),
                         physicsClientId=world.client)[0][0]
        if next(o for o in world.objects if o.body_id == hit).spec.name == "crayons":
            return PickResult(None, False, 2.0, "no seal")
        return teleport(plan)

    arm.execute = execute
    records = []
    ep = run_task(world, OracleSegmenter(), arm, TaskSpec(strategy="occlusion", max_attempts=20,
                                                          last_resort=True),
                  records.append)
    outcomes = [(r["object"], r["reason"], r["outcome"]) for r in records]
    assert sorted(outcomes[:3]) == [("crayons", "fully_visible", "grasp_failed")] * 2 + [
        ("expo_eraser", "fully_visible", "success")]
    assert outcomes[3] == ("composition_book", "under_unpickable", "success")
    assert records[3]["occluded_ratio"] > 0.1  # the crayons still lay on it
    assert len(records) == 4 and ep["status"] == "nothing_pickable"
    assert ep["left_objects"] == ["crayons"]


def test_a_retry_on_an_object_that_did_not_seal_goes_elsewhere_on_it(world):
    # The lip failed to seal where it touched (an edge, a gap): the same place would fail again.
    arm = TeleportArm(world)
    arm.execute = lambda plan: PickResult(None, False, 2.0, "no seal")
    records = []
    run_task(world, OracleSegmenter(), arm, TaskSpec(max_attempts=20), records.append)
    for name in ("crayons", "expo_eraser"):
        first, second = [np.array(r["suction"]["position"]) for r in records
                         if r["object"] == name]
        # ELSEWHERE_RADIUS_M away in the image, about as far on these near-level tops
        assert np.linalg.norm(first - second) > 0.035, name


def test_a_retry_after_a_lost_seal_may_go_to_the_same_place(world):
    # Sealed, then lost on the way (held down, too heavy): the place was not what failed.
    arm = TeleportArm(world)

    def seal_then_drop(plan):
        p = np.asarray(plan[0].position)
        hit = pb.rayTest((p + [0, 0, 0.05]).tolist(), (p - [0, 0, 0.01]).tolist(),
                         physicsClientId=world.client)[0][0]
        sealed = next(o.instance_id for o in world.objects if o.body_id == hit)
        return PickResult(sealed, False, 2.0, "sealed@descend, dropped@lift")

    arm.execute = seal_then_drop
    records = []
    run_task(world, OracleSegmenter(), arm, TaskSpec(max_attempts=20), records.append)
    eraser = [np.array(r["suction"]["position"]) for r in records if r["object"] == "expo_eraser"]
    assert len(eraser) == 2 and np.linalg.norm(eraser[0] - eraser[1]) < 0.005


@pytest.mark.parametrize("standing, full", [(True, True), (False, False)])
def test_a_tote_is_full_when_an_object_rises_over_its_rim(standing, full):
    # The epsom salts box (18 x 12 x 6 cm) in the middle of the destination (rim 12 cm): standing
    # on end its centre is at 10 cm, inside the tote, but its top at 19 cm rises 7 cm over the
    # rim, and what is dropped on it next bounces out; lying flat its top is at 7 cm.
    from picker.episode import _swap_full_totes
    with World() as w:
        box = w.layout.destination_bin
        spec = resolve("epsom_salts")
        z = box.floor_z + (0.09 if standing else 0.03)
        # a quarter turn about y stands the 18 cm side up
        q = (0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)) if standing else (0, 0, 0, 1)
        obj = w.add_object(spec, (*box.center_xy, z), q)
        assert w.container_of(obj.instance_id) == box.name
        assert w.top_z(obj.instance_id) == pytest.approx(z + (0.09 if standing else 0.03), abs=2e-3)
        delivered = {}
        assert _swap_full_totes(w, delivered) == int(full)
        assert delivered == ({obj.instance_id: box.name} if full else {})
        assert len(w.objects) == (0 if full else 1)
