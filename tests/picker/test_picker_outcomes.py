"""Outcome classification from staged simulator states: objects put in known places of the cell,
the facts read back through the world's methods, and the verdict checked against the taxonomy."""
import numpy as np
import pybullet as pb
import pytest

from picker.outcomes import (AttemptFacts, Outcome, classify, containers, match_instance,
                             truth_obstacles)
from scenes.catalog import resolve
from scenes.world import World

DEST = "destination_bin"
IN_DEST = (0.05, 0.50, 0.04)
IN_BOX = (0.05, -0.50, 0.04)
ON_TABLE = (0.30, 0.30, 0.03)


@pytest.fixture(scope="module")
def world():
    w = World()
    w.add_object(resolve("green_book"), (0.50, 0.0, 0.017))  # 0: lies flat on the floor
    w.add_object(resolve("crayons"), (0.52, 0.02, 0.037))  # 1: lies on the book
    w.add_object(resolve("expo_eraser"), (0.40, -0.13, 0.03))  # 2: beside them
    yield w
    w.close()


def move(world, instance_id, position):
    body = world.object(instance_id).body_id
    pb.resetBasePositionAndOrientation(body, position, (0, 0, 0, 1), physicsClientId=world.client)


@pytest.fixture()
def staged(world):
    """Puts the three objects back at their start before each case."""
    start = {0: (0.50, 0.0, 0.017), 1: (0.52, 0.02, 0.037), 2: (0.40, -0.13, 0.03)}
    for i, p in start.items():
        move(world, i, p)
    return world


def test_containers_read_the_cell(staged):
    assert containers(staged) == {0: "source_bin", 1: "source_bin", 2: "source_bin"}
    move(staged, 2, IN_DEST)
    move(staged, 1, ON_TABLE)
    move(staged, 0, IN_BOX)
    assert containers(staged) == {0: "cardboard_box", 1: None, 2: DEST}


def verdict(world, before, **facts):
    facts.setdefault("destination", DEST)
    return classify(AttemptFacts(before=before, after=containers(world), **facts))


def test_success(staged):
    before = containers(staged)
    move(staged, 2, IN_DEST)
    v = verdict(staged, before, intended=2, sealed=2, held_after_lift=True)
    assert v.outcome is Outcome.SUCCESS and v.left_source == (2,)


def test_double_pick(staged):
    before = containers(staged)
    move(staged, 0, IN_DEST)
    move(staged, 1, (0.07, 0.48, 0.06))  # the crayons came along on the book
    v = verdict(staged, before, intended=0, sealed=0, held_after_lift=True)
    assert v.outcome is Outcome.DOUBLE_PICK and v.left_source == (0, 1)


def test_dropped_on_the_way(staged):
    before = containers(staged)
    move(staged, 2, ON_TABLE)
    assert verdict(staged, before, intended=2, sealed=2, held_after_lift=True).outcome \
        is Outcome.DROPPED
    # Lifted out, then fell back into the source bin.
    move(staged, 2, (0.45, 0.05, 0.03))
    assert verdict(staged, before, intended=2, sealed=2, held_after_lift=True).outcome \
        is Outcome.DROPPED


def test_collision_when_the_object_stays(staged):
    before = containers(staged)
    v = verdict(staged, before, intended=0, sealed=0, held_after_lift=False)
    assert v.outcome is Outcome.COLLISION
    # The arm knocked another object out while the one aimed at stayed.
    move(staged, 2, ON_TABLE)
    assert verdict(staged, before, intended=0, sealed=0, held_after_lift=False).outcome \
        is Outcome.COLLISION


def test_grasp_failed(staged):
    before = containers(staged)
    assert verdict(staged, before, intended=1, sealed=None).outcome is Outcome.GRASP_FAILED
    # Sealed on a neighbour, which even reached the bin: still a failed grasp of the object.
    move(staged, 2, IN_DEST)
    v = verdict(staged, before, intended=1, sealed=2, held_after_lift=True)
    assert v.outcome is Outcome.GRASP_FAILED and "sealed on object 2" in v.detail
    assert verdict(staged, before, intended=None, sealed=2).outcome is Outcome.GRASP_FAILED


def test_wrong_object_and_target_success(staged):
    before = containers(staged)
    move(staged, 1, IN_BOX)
    v = verdict(staged, before, destination="cardboard_box", intended=1, sealed=1,
                held_after_lift=True, target=0)
    assert v.outcome is Outcome.WRONG_OBJECT
    move(staged, 1, (0.52, 0.02, 0.037))
    move(staged, 0, IN_BOX)
    v = verdict(staged, before, destination="cardboard_box", intended=0, sealed=0,
                held_after_lift=True, target=0)
    assert v.outcome is Outcome.SUCCESS
    # the target with a non-target on it, both into the box: a wrong object, not a double pick
    move(staged, 1, np.asarray(IN_BOX) + (0.0, 0.0, 0.05))
    v = verdict(staged, before, destination="cardboard_box", intended=0, sealed=0,
                held_after_lift=True, target=0)
    assert v.outcome is Outcome.WRONG_OBJECT and v.left_source == (0, 1)


def test_unreachable_needs_no_motion(staged):
    before = containers(staged)
    assert verdict(staged, before, planned=False).outcome is Outcome.UNREACHABLE


def test_truth_obstacles_and_matching(staged):
    obs = staged.observe()
    names = {t.instance_id: t.name for t in obs.truth}
    assert names == {0: "composition_book", 1: "crayons", 2: "expo_eraser"}
    assert truth_obstacles(obs.truth, 0) == [1]  # the crayons lie on the book
    assert truth_obstacles(obs.truth, 1) == [] and truth_obstacles(obs.truth, 2) == []
    assert truth_obstacles(obs.truth, 99) == []
    crayons = next(t for t in obs.truth if t.instance_id == 1)
    eroded = crayons.visible & np.roll(crayons.visible, 3, axis=0)
    assert match_instance(eroded, obs.truth) == 1
    assert match_instance(np.zeros_like(eroded), obs.truth) is None


def test_an_object_on_the_heap_above_the_destination_rim_counts_as_delivered(staged):
    from picker.outcomes import above_rim
    rim = staged.layout.destination_bin.rim_z
    move(staged, 2, (0.05, 0.50, rim + 0.05))  # resting on what fills the bin
    assert staged.container_of(2) is None  # the world's own judgement: above the rim
    assert containers(staged)[2] == DEST and above_rim(staged, 2)
    move(staged, 2, (0.05, 0.50, rim + 0.40))  # in the air
    assert containers(staged)[2] is None
    move(staged, 2, (0.50, 0.0, 0.30))  # above the source bin: no heap allowance there
    assert containers(staged)[2] is None
    move(staged, 2, IN_DEST)
    assert containers(staged)[2] == DEST and not above_rim(staged, 2)
