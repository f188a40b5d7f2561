"""perception: pixels to instances, never loading the simulator.

Public modules (imported on demand, not by the package):

- `types`: the `Instance` value and the `Segmenter` protocol the planner reads;
- `oracle`: `OracleSegmenter`, the simulator's exact masks of what the camera sees;
- `segmenter`: `LearnedSegmenter`, the shipped model as the robot runs it;
- `model`: the occlusion segmentation network (`OcclusionSegmentationModel`, `ModelConfig`);
- `completion`: the masks completed from object models fitted to the depth image;
- `data`, `train`, `evaluate`, `metrics`: its data, training (`python -m perception.train`),
  evaluation and the paper's mPQ (`python -m perception.evaluate`);
- `coco`: datasets in the COCO-amodal layout, from any source (`--coco FILE --images DIR` of
  training and evaluation), and our npz dataset exported to it (`python -m perception.coco`);
- `checkpoint`, `shipped`: reading checkpoints; the shipped model and its test figures;
- `benchmark`: the segmenter's latency and quality floors (`python -m perception.benchmark`).

The research tools that study the model (recall, bounds, experiment tables) live in `tools/`.
"""
__all__ = ["types", "oracle", "segmenter", "model", "completion", "data", "coco", "train",
           "evaluate", "metrics", "checkpoint", "shipped", "benchmark"]
