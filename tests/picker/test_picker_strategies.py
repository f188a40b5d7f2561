"""The strategies as pure functions, on frames painted by hand (see test_picker_occlusion), and
the target loop played out on them: pick, remove the object, repaint, decide again."""
from collections import Counter

import numpy as np
import pytest

from perception.types import Instance
from picker.occlusion import OcclusionGraph
from picker.strategies import (CARDBOARD_BOX, DESTINATION_BIN, _ranked_lazily, decide,
                               last_resort_picking, naive_picking, random_picking,
                               target_picking)
from test_picker_occlusion import paint


def visible_only(instances):
    """What a camera can report: objects with at least one visible pixel (keeps the indices of
    the painted list, by label)."""
    return [i for i in instances if i.visible.any()]


def test_random_picks_the_fully_visible_object_naive_the_largest():
    # A big object (0) with a small one (1) lying on it.
    inst = paint((20, 20), [(0, 0, 20, 20), (6, 6, 14, 14)])  # 64 of 400 px hidden
    g = OcclusionGraph(inst)
    d = random_picking(inst, g)
    # Only the fully visible one: the big one is no fallback, lifting it would drag the other.
    assert d.candidates == (1,) and d.destination == DESTINATION_BIN
    assert d.reason == "fully_visible"
    # The naive baseline pulls the big one out from under the small one.
    assert naive_picking(inst).candidates == (0, 1)
    assert decide("naive", inst, g).candidates == (0, 1)
    assert decide("occlusion", inst, g).candidates == (1,)


def test_fully_visible_objects_nothing_lies_on_come_first():
    # A (0) with a sliver of B (1) on it (5% of A hidden: still fully visible), B, and C (2)
    # apart with nothing on it; C has the worse suction quality yet comes before A.
    inst = paint((20, 40), [(0, 0, 20, 20), (0, 19, 20, 24), (0, 28, 20, 38)])
    g = OcclusionGraph(inst)
    assert g.fully_visible() == [0, 1, 2] and g.occluders(0) == [1]
    q = {0: 0.9, 1: 0.5, 2: 0.3}
    asked = []
    d = random_picking(inst, g, lambda i: asked.append(i) or q[i])
    assert d.candidates == (1,) and 0 not in asked  # A's rank is not needed yet
    assert list(d.ranked()) == [1, 2, 0] and d.next() is None


def test_score_then_suction_quality_break_ties():
    inst = paint((10, 30), [(0, 0, 10, 8), (0, 10, 10, 18), (0, 20, 10, 28)])  # three apart
    g = OcclusionGraph(inst)
    q = {0: 0.2, 1: 0.9, 2: 0.5}
    assert list(random_picking(inst, g, q.get).ranked()) == [1, 2, 0]
    scored = [Instance(i.label, i.name, s, i.bbox, i.visible, i.occluded)
              for i, s in zip(inst, (0.95, 0.6, 0.95))]
    assert list(random_picking(scored, OcclusionGraph(scored), q.get).ranked()) == [2, 0, 1]
    asked = []
    random_picking(inst, g, lambda i: asked.append(i) or 0.0)
    assert sorted(asked) == [0, 1, 2]
    # quality breaks ties only: asked of the two that share a score, not of the third
    asked.clear()
    random_picking(scored, OcclusionGraph(scored), lambda i: asked.append(i) or q[i])
    assert sorted(asked) == [0, 2]
    apart = [Instance(i.label, i.name, s, i.bbox, i.visible, i.occluded)
             for i, s in zip(inst, (0.9, 0.8, 0.7))]
    asked.clear()
    assert list(random_picking(apart, OcclusionGraph(apart), asked.append).ranked()) == [0, 1, 2]
    assert asked == []


def test_objects_a_neighbour_rises_above_go_after_the_others():
    # Three clear objects by decreasing score; the depth shows a neighbour rising above 0's edge
    # (something the masks missed may lie on it): it goes last of the clear ones, the others
    # keep their order by score.
    inst = paint((10, 30), [(0, 0, 10, 8), (0, 10, 10, 18), (0, 20, 10, 28)])
    scored = [Instance(i.label, i.name, s, i.bbox, i.visible, i.occluded)
              for i, s in zip(inst, (0.9, 0.8, 0.7))]
    g = OcclusionGraph(scored)
    assert list(random_picking(scored, g, raised=lambda i: i == 0).ranked()) == [1, 2, 0]
    d = decide("occlusion", scored, g, raised=lambda i: i in (0, 1))
    assert list(d.ranked()) == [2, 0, 1]
    # the depth image is looked at in score order only until the first candidate is settled,
    # each candidate once, the others only when the rest is reached
    asked = []
    d = random_picking(scored, g, raised=lambda i: asked.append(i) or i == 0)
    assert d.candidates == (1,) and asked == [0, 1]
    assert list(d.ranked()) == [1, 2, 0] and asked == [0, 1, 2]
    # a single candidate is not asked about
    asked = []
    one = scored[:1]
    assert random_picking(one, OcclusionGraph(one),
                          raised=lambda i: asked.append(i) or True).candidates == (0,)
    assert asked == []
    # the baseline ignores it
    assert decide("naive", scored, g, raised=lambda i: i == 0).candidates[0] == 0


def test_nothing_fully_visible_gives_the_least_occluded_first():
    # Bad masks: each of three objects claims a part of the others (no one fully visible).
    shape = (1, 30)
    vis = [np.zeros(shape, bool) for _ in range(3)]
    occ = [np.zeros(shape, bool) for _ in range(3)]
    vis[0][0, 0:10], occ[0][0, 10:12] = True, True  # ratio 2/12
    vis[1][0, 10:20], occ[1][0, 20:26] = True, True  # ratio 6/16
    vis[2][0, 20:30], occ[2][0, 0:4] = True, True  # ratio 4/14
    inst = [Instance(k + 1, "x", 1.0, (0, 0, 1, 30), v, o) for k, (v, o) in enumerate(zip(vis, occ))]
    d = random_picking(inst, OcclusionGraph(inst))
    assert d.candidates == (0, 2, 1) and d.reason == "least_occluded"


def test_fully_visible_target_goes_to_the_box():
    inst = paint((20, 20), [(0, 0, 10, 10), (10, 10, 20, 20)])
    d = target_picking(inst, OcclusionGraph(inst), target_label=1)
    assert d.candidates == (0,) and d.destination == CARDBOARD_BOX and d.target == 0


def play_target_task(rects, target_label, strategy="occlusion", max_picks=20):
    """Pick until the target goes to the box; each pick removes that rectangle. Returns the
    labels picked, in order, with the destination of each."""
    left = list(range(len(rects)))  # painted order = bottom first
    picks = []
    for _ in range(max_picks):
        inst = paint((20, 20), [rects[k] for k in left])
        inst = [Instance(left[k] + 1, i.name, i.score, i.bbox, i.visible, i.occluded)
                for k, i in enumerate(inst)]
        seen = visible_only(inst)
        d = decide(strategy, seen, OcclusionGraph(seen), target_label=target_label)
        picked = seen[d.candidates[0]].label
        picks.append((picked, d.destination))
        left.remove(picked - 1)
        if picked == target_label:
            return picks
    raise AssertionError("target never picked")


# T (label 1) under A (2) and B (3); C (4) on A and T; D (5) on B and T (see test_picker_occlusion).
BURIED = [(5, 5, 15, 19), (3, 3, 10, 17), (10, 3, 17, 17), (0, 0, 7, 20), (13, 0, 20, 13)]
LIES_ON = {1: {2, 3, 4, 5}, 2: {4}, 3: {5}}


def test_target_loop_digs_out_a_target_under_two_hidden_objects():
    picks = play_target_task(BURIED, target_label=1)
    labels = [p for p, _ in picks]
    assert len(picks) == 5 and labels[-1] == 1
    assert [dest for _, dest in picks] == [DESTINATION_BIN] * 4 + [CARDBOARD_BOX]
    remaining = set(labels)
    for lab in labels:  # never pulls an object out from under another
        assert not (LIES_ON.get(lab, set()) & remaining)
        remaining.remove(lab)


def test_target_not_detected_means_random_picking_until_it_shows():
    # T (1) entirely under S (2), S partly under R (3).
    rects = [(5, 5, 10, 10), (4, 4, 12, 12), (0, 0, 6, 20)]
    inst = paint((20, 20), rects)
    assert not inst[0].visible.any()
    seen = visible_only(inst)
    d = decide("occlusion", seen, OcclusionGraph(seen), target_label=1)
    assert d.reason == "target_not_detected" and d.destination == DESTINATION_BIN
    assert seen[d.candidates[0]].label == 3  # the fully visible one, not the one under it
    picks = play_target_task(rects, target_label=1)
    assert [p for p, _ in picks] == [3, 2, 1]


def test_naive_target_picking_ignores_what_lies_on_the_target():
    picks = play_target_task(BURIED, target_label=1, strategy="naive")
    assert picks == [(1, CARDBOARD_BOX)]


def test_unknown_strategy_is_refused():
    with pytest.raises(ValueError, match="valid: support, occlusion, naive"):
        decide("greedy", [], OcclusionGraph([]))


def test_empty_frame_gives_no_candidates():
    assert random_picking([], OcclusionGraph([])).empty
    assert target_picking([], OcclusionGraph([]), 8).empty


def test_what_lies_on_a_little_of_a_fully_visible_target_goes_first():
    # T (0) 10×20 with S (1) over a 1×20 strip of it: 10% hidden, fully visible by the rule,
    # yet S would come along.
    inst = paint((12, 20), [(0, 0, 10, 20), (9, 0, 12, 20)])
    g = OcclusionGraph(inst)
    assert g.fully_visible() == [0, 1] and g.obstacles(0) == [1]
    d = target_picking(inst, g, target_label=1)
    assert d.candidates == (1,) and d.destination == DESTINATION_BIN and d.reason == "clear_target"
    assert d.fallback.candidates == (0,) and d.fallback.destination == CARDBOARD_BOX


def test_a_fully_visible_obstacle_with_a_little_on_it_is_the_fallback():
    # T (0) under B (1); C (2) lies on 5% of B. C goes first; B is the fallback.
    inst = paint((20, 30), [(5, 0, 15, 20), (0, 5, 20, 20), (0, 19, 20, 28)])
    g = OcclusionGraph(inst)
    assert g.obstacles(0) == [1, 2] and g.occluders(1) == [2]
    assert g.occluded_ratio(1) <= 0.1
    d = target_picking(inst, g, target_label=1)
    assert d.candidates == (2,) and d.reason == "obstacle"
    assert d.next().candidates == (1,) and d.next().destination == DESTINATION_BIN


def test_obstacles_with_others_on_them_are_the_last_resort_least_buried_first():
    # BURIED: C (index 3) and D (4) lie free on A (1) and B (2); A is 57% hidden, B 41%. When
    # neither C nor D can be picked, B and then A go to the destination bin, with what lies on
    # them; the target never goes there.
    inst = paint((20, 20), BURIED)
    g = OcclusionGraph(inst)
    d = target_picking(inst, g, target_label=1)
    # the removal sequence's head, then the other free one, then the buried ones
    assert d.reason == "obstacle" and len(d.candidates) == 1
    assert sorted(d.ranked()) == [3, 4]
    last = d.next()
    assert last.reason == "obstacle_buried" and last.candidates == (2, 1)
    assert last.destination == DESTINATION_BIN
    # the target is 86% hidden: never tried under its obstacles
    assert g.occluded_ratio(0) > 0.5 and last.next() is None
    assert g.occluded_ratio(2) < g.occluded_ratio(1)


def test_a_target_mostly_in_view_is_tried_itself_when_no_obstacle_can_be_picked():
    # T (0), 10 x 20, with B (1) on a quarter of it: B goes first; should B be unpickable, the
    # target goes to the box with B on it rather than stay in the bin.
    inst = paint((20, 30), [(5, 0, 15, 20), (0, 15, 20, 25)])
    g = OcclusionGraph(inst)
    assert g.occluded_ratio(0) == pytest.approx(0.25)
    d = target_picking(inst, g, target_label=1)
    assert d.candidates == (1,) and d.reason == "obstacle" and d.destination == DESTINATION_BIN
    last = d.next()
    assert last.candidates == (0,) and last.destination == CARDBOARD_BOX
    assert last.reason == "target_under_unpickable" and last.next() is None
    # with B over more than half of it, the target stays where it is
    inst = paint((20, 30), [(5, 0, 15, 20), (0, 8, 20, 25)])
    g = OcclusionGraph(inst)
    assert g.occluded_ratio(0) > 0.5
    assert target_picking(inst, g, target_label=1).next() is None


def test_random_picking_never_falls_back_to_an_object_with_something_on_it():
    # the same frame without a target: only the free ones, nothing under them
    inst = paint((20, 20), BURIED)
    d = random_picking(inst, OcclusionGraph(inst))
    assert set(d.ranked()) == {3, 4} and d.next() is None


def test_the_last_resort_is_what_only_unpickable_objects_lie_on():
    # A (0) under B (1) under S (2), S fully visible: a chain like a glue-stick pack leaning on a
    # book that lies on another. Should S be unpickable, B may go, not A (B lies on it).
    inst = paint((20, 40), [(0, 0, 10, 20), (0, 15, 10, 30), (0, 27, 10, 30)])
    g = OcclusionGraph(inst)
    assert g.fully_visible() == [2] and g.occluders(1) == [2] and g.occluders(0) == [1]
    assert g.occluded_ratio(1) == pytest.approx(30 / 150)
    assert random_picking(inst, g).candidates == (2,)
    last = last_resort_picking(inst, g)
    assert last.candidates == (1,) and last.reason == "under_unpickable"
    assert last.destination == DESTINATION_BIN and last.next() is None
    # E (3): 29% hidden by nothing detected (a wall): nothing can come along, so it goes first
    vis, occ = np.zeros((20, 40), bool), np.zeros((20, 40), bool)
    vis[12:20, 0:10], occ[12:20, 10:14] = True, True
    inst.append(Instance(4, "obj3", 1.0, (12, 0, 20, 14), vis, occ))
    g = OcclusionGraph(inst)
    assert g.occluders(3) == [] and 3 not in g.fully_visible()
    assert random_picking(inst, g).candidates == (2,)  # not a candidate of random picking
    assert last_resort_picking(inst, g).candidates == (3, 1)


def test_no_last_resort_under_more_than_half_or_without_a_fully_visible_object():
    # S covers 80% of B: lifting B would drag more of S than B
    inst = paint((20, 40), [(0, 0, 10, 20), (0, 15, 10, 30), (0, 18, 10, 30)])
    g = OcclusionGraph(inst)
    assert g.occluded_ratio(1) == pytest.approx(0.8) and last_resort_picking(inst, g) is None
    # nothing fully visible: random picking already had every object as a candidate
    shape = (1, 30)
    vis = [np.zeros(shape, bool) for _ in range(2)]
    occ = [np.zeros(shape, bool) for _ in range(2)]
    vis[0][0, 0:10], occ[0][0, 10:14] = True, True
    vis[1][0, 10:20], occ[1][0, 0:4] = True, True
    inst = [Instance(k + 1, "x", 1.0, (0, 0, 1, 30), v, o) for k, (v, o) in enumerate(zip(vis, occ))]
    g = OcclusionGraph(inst)
    assert g.fully_visible() == [] and last_resort_picking(inst, g) is None


def test_the_lazy_ranking_is_the_full_sort():
    # against the one-line definition: raised ones last, then by score, equal scores by
    # quality, then by index; random cases with ties in score and quality
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 7))
        scores = rng.choice([0.5, 0.7, 0.9], n)
        quality = rng.choice([0.2, 0.6, 1.0], n)
        raised = rng.random(n) < 0.4
        inst = [Instance(1, "x", float(s), (0, 0, 1, 1), np.ones((1, 1), bool),
                         np.zeros((1, 1), bool)) for s in scores]
        indices = [int(i) for i in rng.permutation(n)]
        shared = Counter(scores.tolist())
        expected = sorted(indices, key=lambda i: (bool(raised[i]) if n > 1 else False, -scores[i],
                                                  -quality[i] if shared[scores[i]] > 1 else 0.0,
                                                  i))
        first, rest = _ranked_lazily(indices, inst, lambda i: quality[i], lambda i: raised[i])
        assert [*first, *rest()] == expected
