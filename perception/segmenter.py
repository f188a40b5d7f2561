"""LearnedSegmenter: the trained model behind the planner's Segmenter protocol, with the original
robot's filters on its detections."""
from __future__ import annotations

from pathlib import Path

import torch

from perception.checkpoint import load_model
from perception.data import OCCLUDED, VISIBLE, model_image
from perception.decoding import robot_instances
from perception.shipped import ROBOT_COMPLETES, SHIPPED_CHECKPOINT
from perception.types import MASK_NMS_THRESH, MIN_VISIBLE_RATIO, Instance, mask_bbox

ROBOT_SCORE_THRESH = 0.5
ROBOT_NMS_THRESH = 0.3  # per class, on boxes
# Masks averaged with those of the left-right mirror, for a second pass of the backbone and the
# mask head: on stage 5's 30 validation piles, raw mPQ +0.97 ± 0.23. The 180-degree turn instead
# did as well on stage 7's test set (+0.12 ± 0.11) and picked no better; all three mirrors gave
# +0.32 ± 0.11 for two passes more, over the latency floor (records/RESULTS.md, "Which mirrors").
ROBOT_MASK_MIRRORS = ("h",)
# RPN proposals per frame for the box head, where the checkpoints keep 64 (the paper: 1000): the
# heavily hidden objects, whose visible parts are small, rank low among the proposals. On the 30
# validation piles: mPQ +0.54 ± 0.38 as scored, +1.09 ± 0.48 with the masks completed (128: +0.49
# and +0.93; 512 the same as 256, as fewer survive the RPN's NMS); on the test set +0.63 ± 0.24
# and +0.85 ± 0.32. `segment` a fifth slower; the picks hardly change, as the gain lies in
# detections under ROBOT_SCORE_THRESH (records/RESULTS.md, "More proposals").
ROBOT_PROPOSALS = 256


class LearnedSegmenter:
    """segment(observation) -> instances, from the camera's RGB image (and its depth image, for an
    RGB-D model), never the simulator's truth.

    `threads` sets torch's CPU threads for the process (None leaves them): with several worker
    processes on a small machine, one thread each avoids oversubscription, which slows every
    call many times over.

    The box head scores `proposals` RPN proposals per frame. Each mask is averaged with those
    the model predicts on the `mask_mirrors` of the image (of perception.model.MIRRORS; one more
    pass of the backbone and the mask head each). With
    `complete` (the robot's default, `perception.shipped.ROBOT_COMPLETES`), the kept masks are
    then completed from the objects' models fitted to the depth image (perception.completion),
    which needs the observation's depth, K and cam_pose, and filtered again as completed.

    Without a checkpoint, the model shipped in the package is used. A missing, truncated or
    foreign checkpoint raises perception.checkpoint.CheckpointError with
    a one-line message naming the file."""

    def __init__(self, checkpoint: Path | str | None = None, score_thresh: float = ROBOT_SCORE_THRESH,
                 nms_thresh: float = ROBOT_NMS_THRESH, mask_nms_thresh: float = MASK_NMS_THRESH,
                 min_visible_ratio: float = MIN_VISIBLE_RATIO, threads: int | None = None,
                 mask_mirrors: tuple[str, ...] = ROBOT_MASK_MIRRORS,
                 proposals: int = ROBOT_PROPOSALS, complete: bool = ROBOT_COMPLETES):
        if threads is not None:  # process-wide: one per worker process when several run at once
            torch.set_num_threads(threads)
        self.checkpoint = Path(checkpoint) if checkpoint else SHIPPED_CHECKPOINT
        self.model, self.class_names, _ = load_model(self.checkpoint)
        self.model.set_inference(score_thresh=score_thresh, nms_thresh=nms_thresh,
                                 mask_mirrors=mask_mirrors, proposals=proposals)
        self.model.predict_semantic = False  # the planner needs the instances only
        self.rgbd = self.model.config.rgbd  # the depth image is a fourth input channel
        self.mask_nms_thresh = mask_nms_thresh
        self.min_visible_ratio = min_visible_ratio
        self.complete = complete

    def segment(self, observation) -> list[Instance]:
        with torch.no_grad():
            image = model_image(observation.rgb, getattr(observation, "depth", None),
                                self.rgbd)
            out = self.model([image])[0]
        masks = out["masks"].numpy()
        scores, labels = out["scores"].tolist(), out["labels"].tolist()
        geometry = None
        if self.complete:
            geometry = tuple(getattr(observation, k, None) for k in ("depth", "K", "cam_pose"))
            if any(g is None for g in geometry):
                raise ValueError("completing the masks needs the observation's depth, K and "
                                 "cam_pose (or complete=False)")
        keep, masks = robot_instances(masks, scores, out["boxes"].tolist(), labels, geometry,
                                      self.min_visible_ratio, self.mask_nms_thresh)
        instances = []
        for i, mask in zip(keep, masks):
            vis, occ = mask == VISIBLE, mask == OCCLUDED
            instances.append(Instance(label=labels[i], name=self.class_names[labels[i]],
                                      score=scores[i], bbox=mask_bbox(vis | occ), visible=vis,
                                      occluded=occ))
        return instances
