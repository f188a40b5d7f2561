"""Which object to pick next, and where it goes: pure functions of the instances of one frame.

Each strategy ranks candidates best first; the task loop tries them in that order until one has
a suction point and a motion plan. `quality(i)` gives the suction quality of instance i in [0, 1];
it costs a suction-point search, so the strategies ask it only of the objects whose rank it sets
(the fully visible ones, or the free obstacles of a target). `raised(i)` says whether the depth
image shows a neighbour rising above instance i's edge (`picker.contacts`): something the masks
missed may lie on it.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import numpy as np

from picker.occlusion import OcclusionGraph
from picker.support import SupportGraph

if TYPE_CHECKING:  # the type only: perception's module pulls in the simulator's camera
    from perception.types import Instance

DESTINATION_BIN = "destination_bin"
CARDBOARD_BOX = "cardboard_box"
# support: what rests on what (`picker.support`), the default; occlusion: the paper's rule (an
# object at most 10% hidden is free); naive: the largest visible area, whatever lies on it
STRATEGIES = ("support", "occlusion", "naive")
# A hidden object is tried as a last resort (a hidden target when none of its obstacles can be
# picked; in random picking, one that only unpickable objects lie on) only while most of it is
# in view: more hidden than this, lifting it would drag more of what lies on it than itself.
LAST_RESORT_MAX_OCCLUDED = 0.5
UNDER_UNPICKABLE = "under_unpickable"  # the reason of random picking's last resort

Quality = Callable[[int], float]
Raised = Callable[[int], bool]


@dataclass(frozen=True)
class Decision:
    candidates: tuple[int, ...]  # indices into the frame's instances, best first
    destination: str  # DESTINATION_BIN or CARDBOARD_BOX
    reason: str  # why these candidates: see the strategies below
    target: int | None = None  # index of the target instance when it was detected
    # Further candidates after `candidates`, for the same destination, and what to do when no
    # candidate can be picked; callables give them only when they are reached, since ranking
    # them may cost suction points.
    more: Callable[[], tuple[int, ...]] | None = None
    fallback: "Decision | Callable[[], Decision] | None" = None

    @property
    def empty(self) -> bool:
        return not self.candidates and self.more is None

    def ranked(self) -> Iterator[int]:
        """All candidates, best first (the further ones ranked when reached)."""
        yield from self.candidates
        if self.more is not None:
            yield from self.more()

    def next(self) -> "Decision | None":
        """The fallback, built now when it was deferred."""
        return self.fallback() if callable(self.fallback) else self.fallback


def _no_quality(_: int) -> float:
    return 0.0


def _not_raised(_: int) -> bool:
    return False


def _ranked(indices: Sequence[int], instances: Sequence[Instance],
            quality: Quality, raised: Raised = _not_raised) -> list[int]:
    """Those no neighbour rises above first; then highest score first; equal scores by suction
    quality, then by index. Quality is asked only of candidates that share their score with
    another (it costs a suction point); `raised` only when there is more than one candidate."""
    first, rest = _ranked_lazily(indices, instances, quality, raised)
    return [*first, *rest()]


def _ranked_lazily(indices: Sequence[int], instances: Sequence[Instance], quality: Quality,
                   raised: Raised = _not_raised
                   ) -> tuple[tuple[int, ...], Callable[[], tuple[int, ...]]]:
    """`_ranked`'s order as its first candidate and a callable for the others. `raised` (a
    look at the depth image) is asked in score order only until a candidate no neighbour rises
    above is found, which leads; the others are judged when the rest is asked for."""
    shared = Counter(instances[i].score for i in indices)

    def by_score(i: int) -> tuple[float, float, int]:
        score = instances[i].score
        return -score, (-quality(i) if shared[score] > 1 else 0.0), i

    order = sorted(indices, key=by_score)
    if len(order) < 2:
        return tuple(order), tuple
    judged: dict[int, bool] = {}

    def is_raised(i: int) -> bool:
        if i not in judged:
            judged[i] = raised(i)
        return judged[i]

    first = next((i for i in order if not is_raised(i)), order[0])

    def rest() -> tuple[int, ...]:
        # a stable sort: each group keeps the score order
        return tuple(sorted((i for i in order if i != first), key=is_raised))

    return (first,), rest


def random_picking(instances: Sequence[Instance], graph: OcclusionGraph,
                   quality: Quality | None = None, raised: Raised | None = None) -> Decision:
    """Occlusion-aware clearing of the bin: only fully visible objects are candidates while
    there are any; those nothing at all lies on come first, then those a little is on (ranked
    only when reached). Within each, objects no neighbour rises above go first, then by score,
    then suction quality. When no object is fully visible, all are candidates, the least
    occluded first. An object with something on it is never a fallback for a fully visible one
    that cannot be picked: lifting it would drag the other along (a double pick). Only the
    first candidate is settled at once; the others, and what judging them costs, when they are
    reached (`Decision.ranked`)."""
    quality = quality or _no_quality
    raised = raised or _not_raised
    free = graph.fully_visible()
    if free:
        clear = graph.clear()
        touched = [i for i in free if graph.occluders(i)]
        first, others = _ranked_lazily(clear or touched, instances, quality, raised)

        def more() -> tuple[int, ...]:
            if not clear:
                return others()
            return (*others(), *_ranked(touched, instances, quality, raised))

        further = len(clear or touched) > 1 or (bool(clear) and bool(touched))
        return Decision(first, DESTINATION_BIN, "fully_visible", more=more if further else None)
    ranked = sorted(range(len(instances)),
                    key=lambda i: (graph.occluded_ratio(i), -instances[i].score, i))
    return Decision(tuple(ranked), DESTINATION_BIN, "least_occluded")


def support_picking(instances: Sequence[Instance], graph: OcclusionGraph,
                    quality: Quality | None = None, raised: Raised | None = None) -> Decision:
    """Clearing the bin by what rests on what (`graph` a `picker.support.SupportGraph`): only
    objects nothing rests on are candidates. Those at most 10% hidden by what might rest on them
    come first, ranked as `random_picking` ranks them, then the others, least hidden first. An
    object that something rests on is never lifted: it would drag that along."""
    quality = quality or _no_quality
    raised = raised or _not_raised
    free = [i for i in range(len(instances)) if not graph.occluders(i)]
    clear = [i for i in free if graph.occluded_ratio(i) <= graph.fully_visible_max_occluded]
    hidden = tuple(sorted((i for i in free if i not in clear),
                          key=lambda i: (graph.occluded_ratio(i), -instances[i].score, i)))
    if not clear:
        return Decision(hidden, DESTINATION_BIN, "least_occluded")
    first, others = _ranked_lazily(clear, instances, quality, raised)

    def more() -> tuple[int, ...]:
        return (*others(), *hidden)

    further = len(clear) > 1 or bool(hidden)
    return Decision(first, DESTINATION_BIN, "fully_visible", more=more if further else None)


LIFT_LOADED = "lift_loaded"  # the reason of support picking's last resort


def loaded_picking(instances: Sequence[Instance], graph: SupportGraph) -> Decision | None:
    """Support picking's last resort, when no free object can be picked or pushed over: an
    object something rests on, the least loaded first: the fewest objects that rest on it
    alone (one that also rests on another is held back by it, and more likely slides off),
    then the fewest on it, then the fewest of their pixels straight above it. What rests on it
    may slide off or come along (a double pick); giving up would leave both in the bin for
    good. None when nothing is loaded."""
    loaded = [i for i in range(len(instances)) if graph.occluders(i)]
    if not loaded:
        return None

    def alone_on(i: int) -> int:
        return sum(1 for a in graph.occluders(i) if graph.occludees(a) == [i])

    ranked = sorted(loaded, key=lambda i: (alone_on(i), len(graph.occluders(i)), graph.load_px(i),
                                           graph.occluded_ratio(i), -instances[i].score, i))
    return Decision(tuple(ranked), DESTINATION_BIN, LIFT_LOADED)


def last_resort(strategy: str, instances: Sequence[Instance], graph: OcclusionGraph,
                lift_from_under: bool = False) -> Decision | None:
    """What random picking tries before it gives the bin up: for `support`, the least loaded
    object; for `occlusion`, with `lift_from_under`, an object from under unpickable ones
    (`last_resort_picking`); None otherwise."""
    if strategy == "support":
        return loaded_picking(instances, graph)
    if strategy == "occlusion" and lift_from_under:
        return last_resort_picking(instances, graph)
    return None


def last_resort_picking(instances: Sequence[Instance], graph: OcclusionGraph) -> Decision | None:
    """What random picking may still try when none of its candidates can be picked or pushed
    over (the loop asks, before it gives the bin up): the objects that nothing but fully visible
    objects lie on, at most LAST_RESORT_MAX_OCCLUDED hidden; those nothing detected lies on
    (hidden by a wall) first, then the least hidden, then by score. What lies on such an object
    is stuck where it is, leaning on a wall or stood on edge: lifting the object from under it
    may bring it along (a double pick) or let it slide off, where giving up would leave both in
    the bin for good. None when there is no such object."""
    free = set(graph.fully_visible())
    if not free:
        return None  # random picking's candidates were every object, least hidden first
    under = [i for i in range(len(instances)) if i not in free
             and set(graph.occluders(i)) <= free
             and graph.occluded_ratio(i) <= LAST_RESORT_MAX_OCCLUDED]
    if not under:
        return None
    ranked = sorted(under, key=lambda i: (bool(graph.occluders(i)), graph.occluded_ratio(i),
                                          -instances[i].score, i))
    return Decision(tuple(ranked), DESTINATION_BIN, UNDER_UNPICKABLE)


def naive_picking(instances: Sequence[Instance], graph: OcclusionGraph | None = None,
                  quality: Quality | None = None) -> Decision:
    """The baseline that ignores occlusion: the largest visible area first."""
    area = [int(np.count_nonzero(inst.visible)) for inst in instances]
    ranked = sorted(range(len(instances)), key=lambda i: (-area[i], i))
    return Decision(tuple(ranked), DESTINATION_BIN, "largest_visible")


def target_picking(instances: Sequence[Instance], graph: OcclusionGraph, target_label: int,
                   quality: Quality | None = None, raised: Raised | None = None) -> Decision:
    """Dig out the target: pick it into the cardboard box when fully visible (after what little
    lies on it, if that can be picked); otherwise remove the first objects of its removal
    sequence (whatever is free of obstacles itself) into the destination bin. An undetected
    target means random picking until it shows."""
    quality = quality or _no_quality
    found = [i for i, inst in enumerate(instances) if inst.label == target_label]
    if not found:
        return replace(random_picking(instances, graph, quality, raised),
                       reason="target_not_detected")
    target = max(found, key=lambda i: (instances[i].score, -i))
    obstacles = set(graph.obstacles(target))
    pick_target = Decision((target,), CARDBOARD_BOX, "target", target)
    if graph.occluded_ratio(target) <= graph.fully_visible_max_occluded:
        if not obstacles:
            return pick_target
        # Fully visible, yet something lies on a little of it and would come along: that goes
        # first when it can be picked, the target itself otherwise.
        free = [v for v in obstacles if not set(graph.occluders(v)) & obstacles]
        return Decision(tuple(_ranked(free, instances, quality)), DESTINATION_BIN,
                        "clear_target", target, fallback=pick_target)
    if not obstacles:
        # Hidden, but by nothing that was detected (a missed object, or the bin's wall):
        # the target itself is the only thing to try.
        return Decision((target,), CARDBOARD_BOX, "target_occluded_by_nothing_seen", target)
    return _obstacles_first(instances, graph, target, obstacles, quality)


def _obstacles_first(instances: Sequence[Instance], graph: OcclusionGraph, target: int,
                     obstacles: set[int], quality: Quality) -> Decision:
    """The obstacles of a hidden target, removed into the destination bin before it, and the
    fallbacks when none of them can be picked."""
    seq = graph.removal_sequence(target)
    # Every obstacle nothing else lies on may go first; the removal sequence's head leads, the
    # others follow when it cannot be picked. Should none of those be pickable, a fully visible
    # obstacle with a little on it may go; then an obstacle with more on it: into the
    # destination bin, what lies on it comes along (a double pick, but no wrong object in the
    # box) or slides off. The graph has no cycles, so the target lies on none of its obstacles
    # and never comes along. Each fallback is ranked only when it is needed.
    free = [v for v in obstacles if not set(graph.occluders(v)) & obstacles]
    head = seq[0]
    others = [v for v in free if v != head]
    touched = [v for v in obstacles if v not in free
               and graph.occluded_ratio(v) <= graph.fully_visible_max_occluded]
    buried = sorted((v for v in obstacles if v not in free and v not in touched),
                    key=lambda v: (graph.occluded_ratio(v), -instances[v].score, v))

    # When no obstacle at all can be picked (none can be sealed on, or reached), the target
    # itself, if most of it is in view: what lies on it may slide off, or come along into the
    # box; giving up would leave it in the bin for certain.
    last_resort = (Decision((target,), CARDBOARD_BOX, "target_under_unpickable", target)
                   if graph.occluded_ratio(target) <= LAST_RESORT_MAX_OCCLUDED else None)

    def buried_ones() -> Decision:
        return Decision(tuple(buried), DESTINATION_BIN, "obstacle_buried", target,
                        fallback=last_resort)

    def touched_ones() -> Decision:
        return Decision(tuple(_ranked(touched, instances, quality)),
                        DESTINATION_BIN, "obstacle_touched", target,
                        fallback=buried_ones if buried else last_resort)

    def other_free_ones() -> tuple[int, ...]:
        return tuple(_ranked(others, instances, quality))

    return Decision((head,), DESTINATION_BIN, "obstacle", target,
                    more=other_free_ones if others else None,
                    fallback=touched_ones if touched else (buried_ones if buried else last_resort))


def naive_target_picking(instances: Sequence[Instance], target_label: int) -> Decision:
    """The baseline that ignores occlusion: the target straight away when it is seen, whatever
    lies on it; the largest visible object otherwise."""
    found = [i for i, inst in enumerate(instances) if inst.label == target_label]
    if not found:
        return Decision(naive_picking(instances).candidates, DESTINATION_BIN, "target_not_detected")
    target = max(found, key=lambda i: (instances[i].score, -i))
    return Decision((target,), CARDBOARD_BOX, "target", target)


def check_strategy(strategy: str) -> None:
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; valid: {', '.join(STRATEGIES)}")


def relations(strategy: str, instances: Sequence[Instance], depth: np.ndarray, K: np.ndarray,
              cam_pose: np.ndarray) -> OcclusionGraph:
    """The graph a strategy decides on: what rests on what for `support`, what hides what
    otherwise."""
    check_strategy(strategy)
    if strategy == "support":
        return SupportGraph(instances, depth, K, cam_pose)
    return OcclusionGraph(instances)


def decide(strategy: str, instances: Sequence[Instance], graph: OcclusionGraph,
           target_label: int | None = None, quality: Quality | None = None,
           raised: Raised | None = None) -> Decision:
    """The next pick for the task (random when `target_label` is None) and strategy; for
    `support`, `graph` is the support graph (`relations`)."""
    check_strategy(strategy)
    if target_label is not None:
        if strategy == "naive":
            return naive_target_picking(instances, target_label)
        return target_picking(instances, graph, target_label, quality, raised)
    if strategy == "naive":
        return naive_picking(instances, graph, quality)
    if strategy == "support":
        return support_picking(instances, graph, quality, raised)
    return random_picking(instances, graph, quality, raised)
