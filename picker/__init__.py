"""picker: decisions on what the camera sees, and the task loop around them.

Public modules (imported on demand, not by the package):

- `episode`: the task loop (`Episode`, `run_task`, `TaskSpec`, the loop's `Manipulator` protocol);
- `look`: one frame as the planner sees it, with its suction points (`Look`);
- `occlusion`, `support`: the occlusion graph and the support graph (`OcclusionGraph`,
  `SupportGraph`);
- `strategies`: the decisions (`support`, `occlusion` (the paper's rule), `naive`; target picking);
- `suction_point`, `push`, `filters`, `contacts`: where the cup goes, pushes and drags, the
  original robot's filters;
- `extrinsics`: the camera's pose checked against the cell's fixed surfaces (`FixedSurfaces`);
- `outcomes`: an attempt's outcome, from the simulator's truth;
- `arm`: `PandaManipulator`, the motion package's arm behind the loop's `Manipulator` protocol;
- `simulated`: one episode of a trial run in the simulated cell (`run_episode`);
- `trials`, `report`, `singles`, `benchmark`: trial runs, their reports, the single-object and
  plan-time benchmarks.
"""
__all__ = ["episode", "look", "occlusion", "support", "strategies", "suction_point", "push",
           "filters", "contacts", "extrinsics", "outcomes", "arm", "simulated", "trials", "report", "singles",
           "benchmark"]
