"""OcclusionGraph on masks built by hand: objects are rectangles stacked in a known order, painted
from the bottom up, so every expected relation is known before the graph is built."""
import numpy as np
import pytest

from perception.types import Instance, mask_bbox
from picker.occlusion import OcclusionGraph, coverage_matrix


def paint(shape, rects):
    """Instances of rectangles (r0, c0, r1, c1) listed bottom first: each one's visible part is
    what no later rectangle covers; its occluded part is the rest of it."""
    wholes = []
    for r0, c0, r1, c1 in rects:
        m = np.zeros(shape, bool)
        m[r0:r1, c0:c1] = True
        wholes.append(m)
    out = []
    for k, whole in enumerate(wholes):
        above = np.zeros(shape, bool)
        for m in wholes[k + 1:]:
            above |= m
        vis, occ = whole & ~above, whole & above
        out.append(Instance(label=k + 1, name=f"obj{k}", score=1.0, bbox=mask_bbox(whole),
                            visible=vis, occluded=occ))
    return out


def edge_set(graph):
    return {(e.occluder, e.occluded) for e in graph.edges}


def assert_valid_removal(seq, target, lies_on):
    """Each pick has nothing still in the bin lying on it (`lies_on[v]`: what lies on v, given by
    hand), and the target comes last."""
    assert seq[-1] == target
    assert len(seq) == len(set(seq))
    remaining = set(seq)
    for v in seq:
        assert not (lies_on.get(v, set()) & remaining), f"{v} picked with {lies_on[v] & remaining} on it"
        remaining.remove(v)


def test_chain():
    # A (0) under B (1) under C (2), each shifted right by 3 columns.
    a, b, c = 0, 1, 2
    inst = paint((4, 12), [(0, 0, 4, 6), (0, 3, 4, 9), (0, 6, 4, 12)])
    g = OcclusionGraph(inst)
    assert edge_set(g) == {(b, a), (c, b)}
    assert g.coverage[b, a] == pytest.approx(1.0)
    assert g.coverage[c, a] == 0.0  # C lies on B only
    assert g.occluders(a) == [b]
    assert g.obstacles(a) == [b, c]
    assert g.removal_sequence(a) == [c, b, a]
    assert g.fully_visible() == [c]
    assert g.broken_edges == []


def test_fork_two_objects_on_one_and_one_on_two():
    # T (0) wide at the bottom; B1 (1) on its left, B2 (2) on its right, nothing on them.
    t, b1, b2 = 0, 1, 2
    inst = paint((6, 12), [(1, 0, 5, 12), (0, 0, 6, 4), (0, 9, 6, 12)])
    g = OcclusionGraph(inst)
    assert edge_set(g) == {(b1, t), (b2, t)}
    # T's occluded region is 4×4 + 4×3 = 28 px: B1 covers 16 of them, B2 12.
    assert g.coverage[b1, t] == pytest.approx(16 / 28)
    assert g.coverage[b2, t] == pytest.approx(12 / 28)
    assert g.obstacles(t) == [b1, b2]
    seq = g.removal_sequence(t)
    assert sorted(seq[:2]) == [b1, b2] and seq[-1] == t
    # Reversed fork: D (2) lies on E1 (0) and E2 (1).
    e1, e2, d = 0, 1, 2
    g = OcclusionGraph(paint((4, 12), [(0, 0, 4, 5), (0, 7, 4, 12), (0, 3, 4, 9)]))
    assert edge_set(g) == {(d, e1), (d, e2)}
    assert g.occludees(d) == [e1, e2]
    assert g.obstacles(e1) == [d] and g.obstacles(e2) == [d]
    assert g.removal_sequence(e2) == [d, e2]


def test_fully_visible_target_and_thresholds():
    # T (0) 10×10 with a 1×10 strip of it under S (1): occluded ratio exactly 0.1.
    inst = paint((12, 10), [(0, 0, 10, 10), (9, 0, 12, 10)])
    g = OcclusionGraph(inst)
    assert inst[0].occluded_ratio == pytest.approx(0.1)
    assert g.fully_visible() == [0, 1]  # ≤ 0.1 counts as fully visible
    assert g.clear() == [1]  # T is fully visible, but S lies on a strip of it
    assert g.removal_sequence(1) == [1]
    assert g.obstacles(1) == []
    # An occluder has to cover strictly more than the threshold of the occluded region.
    occ = np.zeros((10, 10), bool)
    occ[0, :] = True  # 10 occluded pixels
    vis_t = ~occ
    vis_s = np.zeros((10, 10), bool)
    vis_s[0, :1] = True  # covers exactly 1 of them: 10%
    mk = lambda v, o: Instance(1, "x", 1.0, (0, 0, 10, 10), v, o)
    items = [mk(vis_t, occ), mk(vis_s, np.zeros_like(occ))]
    assert coverage_matrix(items)[1, 0] == pytest.approx(0.1)
    assert edge_set(OcclusionGraph(items)) == set()
    assert edge_set(OcclusionGraph(items, cover_threshold=0.05)) == {(1, 0)}
    with pytest.raises(ValueError, match="cover_threshold"):
        OcclusionGraph(items, cover_threshold=1.5)


def test_target_under_two_objects_that_are_hidden_themselves():
    # T (0) at the bottom, A (1) on its upper half and B (2) on its lower half, C (3) on A and
    # on the top rows of T, D (4) on B and the bottom rows of T. Only rows 7-14 × cols 17-18 of T
    # show (16 px).
    t, a, b, c, d = range(5)
    inst = paint((20, 20), [(5, 5, 15, 19), (3, 3, 10, 17), (10, 3, 17, 17),
                            (0, 0, 7, 20), (13, 0, 20, 13)])
    g = OcclusionGraph(inst)
    assert edge_set(g) == {(a, t), (b, t), (c, a), (c, t), (d, b), (d, t)}
    # T's occluded region: rows 5-6 × cols 5-18 (under C, 28 px) and rows 7-14 × cols 5-16
    # (96 px): 124 px. A shows rows 7-9 × cols 5-16 of it: 36 px.
    assert int(inst[t].visible.sum()) == 16 and int(inst[t].occluded.sum()) == 124
    assert g.coverage[a, t] == pytest.approx(36 / 124)
    assert g.coverage[c, t] == pytest.approx(28 / 124)
    assert g.coverage[c, a] == pytest.approx(1.0)
    assert g.occluded_ratio(a) > 0.5 and g.occluded_ratio(b) > 0.3  # both hidden themselves
    assert g.occluders(t) == [a, b, c, d]
    assert g.obstacles(t) == [a, b, c, d]
    lies_on = {t: {a, b, c, d}, a: {c}, b: {d}}
    seq = g.removal_sequence(t)
    assert_valid_removal(seq, t, lies_on)
    assert len(seq) == 5
    # Whatever the tie-break, the order stays valid.
    assert_valid_removal(g.removal_sequence(t, key=lambda v: -v), t, lies_on)
    assert g.fully_visible() == [c, d]


def test_cycle_is_broken_at_its_weakest_edge_and_reported():
    # Bad masks: A and B each claim to lie on the other.
    shape = (4, 10)
    va, oa, vb, ob = (np.zeros(shape, bool) for _ in range(4))
    va[:, 0:4], oa[:, 5:8] = True, True  # A: visible cols 0-3, occluded cols 5-7 (12 px)
    vb[:, 5:10], ob[:, 2:5] = True, True  # B: visible cols 5-9, occluded cols 2-4 (12 px)
    mk = lambda v, o: Instance(1, "x", 1.0, (0, 0, 4, 10), v, o)
    g = OcclusionGraph([mk(va, oa), mk(vb, ob)])
    assert g.coverage[1, 0] == pytest.approx(12 / 12)  # B's visible covers all of A's occluded
    assert g.coverage[0, 1] == pytest.approx(8 / 12)  # A's visible covers cols 2-3 of B's
    assert [(e.occluder, e.occluded) for e in g.broken_edges] == [(0, 1)]
    assert edge_set(g) == {(1, 0)}
    assert g.removal_sequence(0) == [1, 0]
    assert g.removal_sequence(1) == [1]


def test_a_cycle_of_two_full_coverages_keeps_the_relation_with_more_pixels():
    # The learned model's mistake in a target episode: the book (A) is mostly hidden, all of its
    # 36 occluded pixels under another book (B), and B has a spurious 4-pixel occluded region
    # under A's visible strip. Both coverages are 1; the pixels show that B lies on A.
    shape = (6, 10)
    va, oa, vb, ob = (np.zeros(shape, bool) for _ in range(4))
    va[:, 0:2] = True
    oa[:, 2:8] = True            # 36 px, all under B's visible mask
    vb[:, 2:10] = True
    ob[0:2, 0:2] = True          # 4 px, all under A's visible mask
    mk = lambda v, o: Instance(1, "x", 1.0, (0, 0, 6, 10), v, o)
    g = OcclusionGraph([mk(va, oa), mk(vb, ob)])
    assert g.coverage[1, 0] == pytest.approx(1.0) and g.coverage[0, 1] == pytest.approx(1.0)
    assert g.overlap[1, 0] == 36 and g.overlap[0, 1] == 4
    assert [(e.occluder, e.occluded) for e in g.broken_edges] == [(0, 1)]
    assert edge_set(g) == {(1, 0)} and g.obstacles(0) == [1]


def test_three_cycle_is_deterministic():
    # A → B → C → A with coverages 0.5, 0.25, 0.75 (4-pixel occluded regions, one per object).
    shape = (1, 12)
    vis = [np.zeros(shape, bool) for _ in range(3)]
    occ = [np.zeros(shape, bool) for _ in range(3)]
    occ[1][0, 0:4] = True
    vis[0][0, 0:2] = True          # A covers 2/4 of B's occluded region
    occ[2][0, 4:8] = True
    vis[1][0, 4:5] = True          # B covers 1/4 of C's
    occ[0][0, 8:12] = True
    vis[2][0, 8:11] = True         # C covers 3/4 of A's
    mk = lambda v, o: Instance(1, "x", 1.0, (0, 0, 1, 12), v, o)
    items = [mk(v, o) for v, o in zip(vis, occ)]
    g1, g2 = OcclusionGraph(items), OcclusionGraph(items)
    assert [(e.occluder, e.occluded, e.coverage) for e in g1.broken_edges] == [(1, 2, 0.25)]
    assert edge_set(g1) == edge_set(g2) == {(0, 1), (2, 0)}
    assert g1.removal_sequence(1) == [2, 0, 1]


def test_empty_and_single():
    assert len(OcclusionGraph([])) == 0
    one = paint((3, 3), [(0, 0, 3, 3)])
    g = OcclusionGraph(one)
    assert g.fully_visible() == [0] and g.removal_sequence(0) == [0]
