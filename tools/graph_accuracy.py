"""python -m tools.graph_accuracy --data DIR [--checkpoint CKPT] [--every N] [--json]

How far the planner can trust a segmenter, without running the arm: on the frames of a dataset,
the occlusion graph of the segmenter's instances against the graph of the ground truth.

mPQ scores masks; the planner reads only relations from them. What costs a pick is an object
taken as free that has something on it: lifting it drags the other along (a double pick). So
besides the edges' precision and recall, this counts, of the objects the planner takes as clear
(fully visible, nothing on it), those that truly are, and how often random picking's first choice
is an object that is truly more than `FULLY_VISIBLE_MAX_OCCLUDED` hidden. The same first-choice
rate with the ground truth as perception is printed beside it, as the floor of that figure.

A detection matches the ground-truth object whose visible mask it overlaps with IoU above 0.5
(at most one can, since the true visible masks are disjoint); of two detections of one object
the higher score keeps it. Unmatched detections count against the clear precision and the first
choice. Dataset frames carry no bin geometry, so the planner's in-bin filter is not applied; they
carry the depth image and the camera, so the first choice demotes objects a neighbour rises above
(`picker.contacts`), as the task loop does.
"""
from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from perception.checkpoint import CheckpointError
from perception.cli import apply_threads
from perception.data import OCCLUDED, VISIBLE, list_frames, load_frame, read_class_names
from perception.segmenter import ROBOT_SCORE_THRESH, LearnedSegmenter
from perception.types import ImageFrame, Instance, mask_bbox
from picker.contacts import rises_above
from picker.occlusion import FULLY_VISIBLE_MAX_OCCLUDED, Masked, OcclusionGraph
from picker.strategies import random_picking
from scenes.cli import Parser

MATCH_IOU = 0.5  # visible-mask IoU above which a detection is the object


@dataclass
class GraphCounts:
    """Counts summed over frames; the rates are their ratios (None when undefined)."""

    frames: int = 0
    objects: int = 0  # ground-truth objects with a visible pixel
    detections: int = 0
    matched: int = 0  # detections matched to an object
    true_edges: int = 0  # edges of the true graph between matched objects
    predicted_edges: int = 0  # edges of the predicted graph between matched detections
    correct_edges: int = 0  # in both
    clear: int = 0  # detections the planner takes as clear
    clear_correct: int = 0  # ... that are matched and truly at most FULLY_VISIBLE_MAX_OCCLUDED hidden
    first_picks: int = 0  # frames with a detection, so a first choice
    first_buried: int = 0  # ... where it is unmatched or truly more hidden than that
    oracle_first_buried: int = 0  # on the same frames, with the ground truth as perception

    def add(self, other: "GraphCounts") -> None:
        for k, v in asdict(other).items():
            setattr(self, k, getattr(self, k) + v)

    def rates(self) -> dict:
        def ratio(a: int, b: int) -> float | None:
            return a / b if b else None
        return {"detection_recall": ratio(self.matched, self.objects),
                "edge_precision": ratio(self.correct_edges, self.predicted_edges),
                "edge_recall": ratio(self.correct_edges, self.true_edges),
                "clear_precision": ratio(self.clear_correct, self.clear),
                "first_buried_rate": ratio(self.first_buried, self.first_picks),
                "oracle_first_buried_rate": ratio(self.oracle_first_buried, self.first_picks)}


def truth_instances(frame: dict) -> list[Instance]:
    """The frame's objects with a visible pixel, as instances of score 1 (what the oracle
    segmenter gives in the simulator)."""
    out = []
    for label, m in zip(frame["labels"], frame["masks"]):
        vis, occ = m == VISIBLE, m == OCCLUDED
        if vis.any():
            out.append(Instance(label=int(label), name=str(label), score=1.0,
                                bbox=mask_bbox(vis | occ), visible=vis, occluded=occ))
    return out


def match(detections: Sequence[Masked], truth: Sequence[Masked],
          scores: Sequence[float]) -> dict[int, int]:
    """Detection index -> truth index, for visible IoU > MATCH_IOU; one detection per object,
    the highest score first."""
    areas_t = [int(np.count_nonzero(t.visible)) for t in truth]
    out: dict[int, int] = {}
    taken: set[int] = set()
    for d in sorted(range(len(detections)), key=lambda i: (-scores[i], i)):
        vis = detections[d].visible
        n = int(np.count_nonzero(vis))
        for t, tr in enumerate(truth):
            if t in taken:
                continue
            both = int(np.count_nonzero(vis & tr.visible))
            if both and both / (n + areas_t[t] - both) > MATCH_IOU:
                out[d] = t
                taken.add(t)
                break
    return out


Camera = tuple[np.ndarray, np.ndarray, np.ndarray]  # depth (m), K, cam_pose of a frame


def _raised(instances: Sequence[Instance], camera: Camera | None):
    if camera is None:
        return None
    return lambda i: rises_above(i, instances, *camera)


def frame_camera(frame: dict) -> Camera | None:
    """(depth, K, cam_pose) of a dataset frame, None when it lacks them."""
    if not all(k in frame for k in ("depth", "K", "cam_pose")):
        return None
    return frame["depth"], frame["K"], frame["cam_pose"]


def frame_counts(detections: Sequence[Instance], truth: Sequence[Instance],
                 camera: Camera | None = None) -> GraphCounts:
    """The counts of one frame; with its `camera` (depth, K, cam_pose), random picking's first
    choice sees the depth image, as in the task loop."""
    c = GraphCounts(frames=1, objects=len(truth), detections=len(detections))
    if not detections:  # no first choice: a frame missed shows in the detection recall
        return c
    true_graph = OcclusionGraph(truth)
    true_ratio = [true_graph.occluded_ratio(t) for t in range(len(truth))]
    m = match(detections, truth, [d.score for d in detections])
    c.matched = len(m)
    graph = OcclusionGraph(detections)
    predicted = {(m[e.occluder], m[e.occluded]) for e in graph.edges
                 if e.occluder in m and e.occluded in m}
    matched_truth = set(m.values())
    actual = {(e.occluder, e.occluded) for e in true_graph.edges
              if e.occluder in matched_truth and e.occluded in matched_truth}
    c.predicted_edges, c.true_edges = len(predicted), len(actual)
    c.correct_edges = len(predicted & actual)

    def truly_free(d: int) -> bool:
        return d in m and true_ratio[m[d]] <= FULLY_VISIBLE_MAX_OCCLUDED

    clear = graph.clear()
    c.clear = len(clear)
    c.clear_correct = sum(truly_free(d) for d in clear)
    c.first_picks = 1
    c.first_buried = int(not truly_free(
        random_picking(detections, graph, raised=_raised(detections, camera)).candidates[0]))
    if truth:
        first = random_picking(truth, true_graph, raised=_raised(truth, camera)).candidates[0]
        c.oracle_first_buried = int(true_ratio[first] > FULLY_VISIBLE_MAX_OCCLUDED)
    return c


def main(argv=None) -> int:
    p = Parser(prog="python -m tools.graph_accuracy",
               description="The segmenter's occlusion graph against the truth.")
    p.add_argument("--data", required=True, type=Path, help="dataset directory (scenes.generate)")
    p.add_argument("--checkpoint", type=Path, help="a trained model (default: the shipped one)")
    p.add_argument("--every", type=int, default=1, help="every N-th frame only (default 1)")
    p.add_argument("--score-thresh", type=float, default=None,
                   help="detection score threshold (default: the robot's, 0.5)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.every < 1:
        p.error("--every must be >= 1")
    if args.score_thresh is not None and not 0.0 <= args.score_thresh < 1.0:
        p.error("--score-thresh must lie in [0, 1)")
    apply_threads(p, args.threads)
    try:
        read_class_names(args.data)
        refs = list_frames(args.data)[::args.every]
        seg = LearnedSegmenter(args.checkpoint,
                               score_thresh=(ROBOT_SCORE_THRESH if args.score_thresh is None
                                             else args.score_thresh))
        total = GraphCounts()
        for ref in refs:
            frame = load_frame(ref.path)
            seen = seg.segment(ImageFrame(frame["img"], frame.get("depth"), frame.get("K"),
                                          frame.get("cam_pose")))
            total.add(frame_counts(seen, truth_instances(frame), frame_camera(frame)))
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"tools.graph_accuracy: error: {e}", file=sys.stderr)
        return 2
    result = {"data": str(args.data), "every": args.every,
              "checkpoint": str(seg.checkpoint), "score_thresh": seg.model.roi_heads.score_thresh,
              "counts": asdict(total), **total.rates()}
    if args.json:
        print(json.dumps(result))
        return 0
    r = {k: "-" if v is None else f"{100 * v:.1f}%" for k, v in total.rates().items()}
    print(f"{total.frames} frames of {args.data}, {total.detections} detections of "
          f"{total.objects} objects ({r['detection_recall']} found)")
    print(f"edges: precision {r['edge_precision']} of {total.predicted_edges}, "
          f"recall {r['edge_recall']} of {total.true_edges}")
    print(f"taken as clear: {total.clear}, truly at most "
          f"{FULLY_VISIBLE_MAX_OCCLUDED:.0%} hidden: {r['clear_precision']}")
    print(f"first choice of random picking truly hidden: {r['first_buried_rate']} of "
          f"{total.first_picks} frames (ground truth as perception: "
          f"{r['oracle_first_buried_rate']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
