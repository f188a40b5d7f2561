"""scenes: the simulated cell, the only package that knows the truth.

Public modules (the package imports none of them by itself, so that the planner's side can load
`scenes.catalog`, `scenes.observation` and `scenes.masks` on a robot without pybullet):

- `catalog`: the 40 objects (`OBJECTS`, `ObjectSpec`, `resolve`, `by_id`, `SUCTIONABLE_IDS`,
  `NOT_SUCTIONABLE_BECAUSE`);
- `cell`: where the containers stand (`CellLayout`, `Container`);
- `world`: the pybullet world, its piles, the camera's frames with the truth (`World`);
- `observation`: the frame record the other packages read (`Observation`, `ObjectTruth`);
- `camera`, `truth`, `masks`: the camera model, the exact visible and occluded masks;
- `generate`, `dataset`, `view`: datasets (`python -m scenes.generate`, `python -m scenes.view`);
- `files`: atomic writes and folder locks, for every package.
"""
__all__ = ["catalog", "cell", "world", "observation", "camera", "truth", "masks", "generate",
           "dataset", "view", "files"]
