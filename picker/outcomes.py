"""What happened in an attempt, judged from the simulator's truth, in the paper's taxonomy.

The planner never reads these facts: they come from the world (where each object is, what the cup
sealed on) and serve only to score the planner's decisions.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Mapping, Sequence

import numpy as np

from picker.occlusion import OcclusionGraph

SOURCE_BIN = "source_bin"


class Outcome(str, Enum):
    SUCCESS = "success"
    GRASP_FAILED = "grasp_failed"  # no seal: the suction point was off the object or on a bad surface
    COLLISION = "collision"  # the object could not be lifted out, or was pulled loose
    DOUBLE_PICK = "double_pick"  # more than one object left the source bin
    DROPPED = "dropped"  # lifted out, lost on the way
    UNREACHABLE = "unreachable"  # no candidate had a suction point and an IK solution
    WRONG_OBJECT = "wrong_object"  # target task: a non-target in the cardboard box
    ERROR = "error"  # the attempt raised


OUTCOMES = tuple(o.value for o in Outcome)
FAILURES = tuple(o.value for o in Outcome if o is not Outcome.SUCCESS)


@dataclass(frozen=True)
class AttemptFacts:
    """The simulator's account of one attempt. Object keys are the world's instance ids."""

    destination: str  # where the planner sent the object
    before: Mapping[int, str | None]  # container of every object before the attempt
    after: Mapping[int, str | None]  # ... and after it, once settled
    intended: int | None = None  # the object the planner aimed at (None: a phantom instance)
    sealed: int | None = None  # the object on the cup once it was switched on (None: no seal)
    held_after_lift: bool = False  # still on the cup after the lift out of the bin
    planned: bool = True  # False: no candidate could be planned, the arm did not move
    target: int | None = None  # target task: the target's instance id


@dataclass(frozen=True)
class Verdict:
    outcome: Outcome
    detail: str
    left_source: tuple[int, ...] = field(default=())  # objects that left the source bin


def classify(f: AttemptFacts) -> Verdict:
    """The outcome of an attempt. The checks go from what the whole cell shows (two objects
    out, a non-target in the box) to what happened to the one object aimed at."""
    if not f.planned:
        return Verdict(Outcome.UNREACHABLE, "no candidate had a suction point and an IK solution")
    left = tuple(sorted(i for i, c in f.before.items()
                        if c == SOURCE_BIN and f.after.get(i) != SOURCE_BIN))
    if f.target is not None:
        # the target task's worst failure, whatever else came along
        boxed = [i for i, c in f.after.items()
                 if c == "cardboard_box" and f.before.get(i) != "cardboard_box" and i != f.target]
        if boxed:
            return Verdict(Outcome.WRONG_OBJECT, f"non-target {boxed[0]} in the cardboard box", left)
    if len(left) > 1:
        return Verdict(Outcome.DOUBLE_PICK, f"{len(left)} objects left the source bin", left)
    if f.sealed is None:
        return Verdict(Outcome.GRASP_FAILED, "no seal", left)
    if f.sealed != f.intended:
        what = "a phantom instance" if f.intended is None else f"object {f.intended}"
        return Verdict(Outcome.GRASP_FAILED, f"aimed at {what}, sealed on object {f.sealed}", left)
    if not left:
        if not f.held_after_lift:
            return Verdict(Outcome.COLLISION, "lost on the lift: pulled loose or held down", left)
        return Verdict(Outcome.DROPPED, "fell back into the source bin on the way", left)
    if left[0] != f.intended:
        return Verdict(Outcome.COLLISION, f"object {left[0]} knocked out of the source bin", left)
    if f.after.get(f.intended) == f.destination:
        return Verdict(Outcome.SUCCESS, f"in the {f.destination}", left)
    where = f.after.get(f.intended) or "outside every container"
    return Verdict(Outcome.DROPPED, f"ended {where}, not in the {f.destination}", left)


# -- reading the truth through the world's methods ----------------------------------------------

HEAP_ALLOWANCE_M = 0.15  # how far above a destination's rim a heap of objects may rise


def container_of(world, instance_id: int) -> str | None:
    """The world's container of an object, or else a destination whose opening the object lies
    over, resting on the heap of objects already put there. The cell's destination bin is
    shallower than a pile of eight ARC objects is high, so later objects end up above its rim;
    they count as delivered (the picking worked), and `above_rim` tells how many there are."""
    where = world.container_of(instance_id)
    if where is not None:
        return where
    pos = world.object_pose(instance_id)[:3, 3]
    for box in world.layout.containers:
        if box.name == SOURCE_BIN:
            continue
        if box.contains_xy(pos[:2]) and box.rim_z < pos[2] <= box.rim_z + HEAP_ALLOWANCE_M:
            return box.name
    return None


def above_rim(world, instance_id: int) -> bool:
    """Whether the object lies on a heap above its container's rim (see `container_of`)."""
    return world.container_of(instance_id) is None and container_of(world, instance_id) is not None


def containers(world) -> dict[int, str | None]:
    """Where every object of the world is now (instance id -> container name or None)."""
    return {obj.instance_id: container_of(world, obj.instance_id) for obj in world.objects}


def match_instance(visible: np.ndarray, truth: Sequence) -> int | None:
    """The world's instance id of the object a perceived visible mask shows: the truth object
    whose visible mask it overlaps most (None when it overlaps none)."""
    best, best_overlap = None, 0
    for t in truth:
        overlap = int(np.count_nonzero(t.visible & visible))
        if overlap > best_overlap:
            best, best_overlap = t.instance_id, overlap
    return best


def truth_obstacles(truth: Sequence, target_instance: int) -> list[int]:
    """Instance ids of the objects that hide the target directly or through others, by the
    occlusion graph of the exact masks. An object that is itself entirely hidden has no visible
    pixels, so it hides nothing in this sense and is not counted: a lower bound of what must go."""
    ids = [t.instance_id for t in truth]
    if target_instance not in ids:
        return []
    graph = OcclusionGraph(truth)
    return sorted(ids[k] for k in graph.obstacles(ids.index(target_instance)))
