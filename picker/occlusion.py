"""The occlusion graph: which object lies on which, read from visible and occluded masks.

An edge A → B says that A hides B: A's visible mask covers more than `cover_threshold` of B's
occluded region (10% in the original system). The original followed only the best obstacle of a
target, five levels deep; here the whole graph is kept, so that every obstacle of a target is known
and can be removed in an order where each pick is of an object nothing else lies on.

Masks from a learned segmenter can make two objects hide each other. Such cycles are broken
deterministically, by dropping the weakest edge of each cycle, and are reported in `broken_edges`.
The weakest edge is the one with the fewest pixels of evidence (visible over occluded), not the
lowest coverage: when a large hidden region lies under B and a small, spurious one under A, both
coverages can be near 1, and only the pixel counts tell which relation the masks support.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

COVER_THRESHOLD = 0.1  # fraction of B's occluded region that A's visible mask must cover
FULLY_VISIBLE_MAX_OCCLUDED = 0.1  # occluded ratio up to which an object counts as fully visible


class Masked(Protocol):
    """Anything with a visible and an occluded mask: an Instance, or the simulator's truth."""

    visible: np.ndarray
    occluded: np.ndarray


@dataclass(frozen=True)
class Edge:
    occluder: int  # index of the object on top
    occluded: int  # index of the object underneath
    coverage: float  # |visible(occluder) ∩ occluded(occluded)| / |occluded(occluded)|


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Inclusive-exclusive (r0, c0, r1, c1) of a boolean mask, None when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1


def overlap_matrix(items: Sequence[Masked]) -> np.ndarray:
    """O[a, b] = pixels of b's occluded region under a's visible mask (0 on the diagonal). Only
    the overlap of the two masks' boxes is read."""
    n = len(items)
    overlap = np.zeros((n, n), dtype=np.int64)
    vis_boxes = [_bbox(np.asarray(it.visible, bool)) for it in items]
    occ_boxes = [_bbox(np.asarray(it.occluded, bool)) for it in items]
    for b in range(n):
        if occ_boxes[b] is None:
            continue
        ob = occ_boxes[b]
        for a in range(n):
            va = vis_boxes[a]
            if a == b or va is None:
                continue
            r0, c0 = max(va[0], ob[0]), max(va[1], ob[1])
            r1, c1 = min(va[2], ob[2]), min(va[3], ob[3])
            if r0 >= r1 or c0 >= c1:
                continue
            overlap[a, b] = np.count_nonzero(items[a].visible[r0:r1, c0:c1]
                                             & items[b].occluded[r0:r1, c0:c1])
    return overlap


def coverage_of(overlap: np.ndarray, items: Sequence[Masked]) -> np.ndarray:
    """C[a, b] = fraction of b's occluded region covered by a's visible mask, from the overlap
    matrix (0 where b has no occluded pixel)."""
    occ_area = np.array([int(np.count_nonzero(it.occluded)) for it in items], dtype=float)
    return np.divide(overlap, occ_area[None, :], out=np.zeros(overlap.shape),
                     where=occ_area[None, :] > 0)


def coverage_matrix(items: Sequence[Masked]) -> np.ndarray:
    """C[a, b] = fraction of b's occluded region covered by a's visible mask (0 on the diagonal
    and where b has no occluded pixel)."""
    return coverage_of(overlap_matrix(items), items)


def _find_cycle(succ: dict[int, set[int]], nodes: Sequence[int]) -> list[int] | None:
    """One directed cycle as a list of nodes [v0, v1, ..., vk] with edges vi → vi+1 and vk → v0,
    found by a depth-first search in index order (so the same graph gives the same cycle)."""
    state = {v: 0 for v in nodes}  # 0 unseen, 1 on the stack, 2 done
    for root in nodes:
        if state[root]:
            continue
        stack = [(root, iter(sorted(succ[root])))]
        path = [root]
        state[root] = 1
        while stack:
            v, it = stack[-1]
            w = next(it, None)
            if w is None:
                stack.pop()
                path.pop()
                state[v] = 2
            elif state[w] == 1:
                return path[path.index(w):]
            elif state[w] == 0:
                state[w] = 1
                path.append(w)
                stack.append((w, iter(sorted(succ[w]))))
    return None


def _occluded_ratio(item: Masked) -> float:
    """occluded / (visible + occluded) pixels; 0 for an empty object."""
    n_vis = int(np.count_nonzero(item.visible))
    n_occ = int(np.count_nonzero(item.occluded))
    return n_occ / (n_vis + n_occ) if n_vis + n_occ else 0.0


class OcclusionGraph:
    """Occlusion relations among the instances of one frame; nodes are indices into `instances`.

    After construction the graph is acyclic: `edges` are the relations kept, `broken_edges` those
    dropped to break cycles (empty for consistent masks)."""

    def __init__(self, instances: Sequence[Masked], cover_threshold: float = COVER_THRESHOLD,
                 fully_visible_max_occluded: float = FULLY_VISIBLE_MAX_OCCLUDED):
        if not 0.0 <= cover_threshold < 1.0:
            raise ValueError(f"cover_threshold must lie in [0, 1), got {cover_threshold}")
        self.instances = list(instances)
        self.cover_threshold = cover_threshold
        self.fully_visible_max_occluded = fully_visible_max_occluded
        self.overlap = overlap_matrix(self.instances)  # pixels of evidence of each relation
        self._ratio = [_occluded_ratio(it) for it in self.instances]
        self.coverage = coverage_of(self.overlap, self.instances)
        n = len(self.instances)
        self._pred: dict[int, set[int]] = {v: set() for v in range(n)}  # occluders of v
        self._succ: dict[int, set[int]] = {v: set() for v in range(n)}  # what v occludes
        for a, b in zip(*np.nonzero(self._related())):
            self._add(int(a), int(b))
        self.broken_edges: list[Edge] = self._break_cycles()

    def _related(self) -> np.ndarray:
        """R[a, b]: the edge a → b, before cycles are broken (a graph of other relations, such as
        `picker.support.SupportGraph`, says here which)."""
        return self.coverage > self.cover_threshold

    def __len__(self) -> int:
        return len(self.instances)

    def _add(self, a: int, b: int) -> None:
        self._succ[a].add(b)
        self._pred[b].add(a)

    def _remove(self, a: int, b: int) -> None:
        self._succ[a].discard(b)
        self._pred[b].discard(a)

    def _break_cycles(self) -> list[Edge]:
        broken = []
        nodes = list(range(len(self)))
        while (cycle := _find_cycle(self._succ, nodes)) is not None:
            ring = [(cycle[k], cycle[(k + 1) % len(cycle)]) for k in range(len(cycle))]
            # The weakest evidence goes: the fewest pixels, then the lowest coverage; ties by
            # index, so that the result never depends on order.
            a, b = min(ring, key=lambda e: (self.overlap[e], self.coverage[e], e))
            self._remove(a, b)
            broken.append(Edge(a, b, float(self.coverage[a, b])))
        return broken

    @property
    def edges(self) -> list[Edge]:
        return [Edge(a, b, float(self.coverage[a, b]))
                for a in range(len(self)) for b in sorted(self._succ[a])]

    def occluded_ratio(self, i: int) -> float:
        return self._ratio[i]

    def fully_visible(self) -> list[int]:
        """Indices whose occluded ratio is at most `fully_visible_max_occluded`."""
        return [i for i in range(len(self))
                if self.occluded_ratio(i) <= self.fully_visible_max_occluded]

    def clear(self) -> list[int]:
        """Fully visible indices that nothing lies on: what random picking takes first."""
        return [i for i in self.fully_visible() if not self._pred[i]]

    def occluders(self, i: int) -> list[int]:
        """What lies directly on i."""
        return sorted(self._pred[i])

    def occludees(self, i: int) -> list[int]:
        """What i lies directly on."""
        return sorted(self._succ[i])

    def obstacles(self, i: int) -> list[int]:
        """Everything that lies on i directly or through others: what must go before i can."""
        seen: set[int] = set()
        todo = list(self._pred[i])
        while todo:
            v = todo.pop()
            if v not in seen:
                seen.add(v)
                todo.extend(self._pred[v] - seen)
        return sorted(seen)

    def removal_sequence(self, i: int, key: Callable[[int], object] | None = None) -> list[int]:
        """An order of picks ending with i in which nothing still in the bin lies on the object
        picked. Among objects free at the same time, the smallest `key` goes first (default: the
        least occluded, then the lowest index)."""
        key = key or (lambda v: (self.occluded_ratio(v), v))
        remaining = set(self.obstacles(i))
        order = []
        while remaining:
            free = [v for v in remaining if not (self._pred[v] & remaining)]
            v = min(free, key=key)  # never empty: the graph is acyclic
            order.append(v)
            remaining.remove(v)
        return order + [i]
