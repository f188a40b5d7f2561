"""python -m picker.benchmark [--piles N] [--repeats R] [--seed S] [--task T] [--json]

The plan time of the task loop (floor 20 ms: from the instances to a planned pick) measured so
that two runs compare. A trial run's mean plan time moves by some 15% with the machine, the same
work measured on different days. Here the first decision of each of N piles (episodes 0..N-1 of
`stats --seed S`) is planned R times, each time on the same scene rebuilt from its seed, and per
pile the fastest of the R counts: the work is the same each time (checked: every repeat picks
the same object at the same suction point), so the slower ones waited on something else. The
figures are the mean and the largest of those per-pile minima (wall clock; the floor is judged
on their mean), with the CPU time and the shares of the decision (filters, graph, decision,
suction points) and of the arm's planner (IK, trajectories, collision checks) of the same plans.
A pile whose first pick is random picking's last resort is counted apart (`last_resort_*`): it
is reached only after the usual decision, the wider cone and the pushes found nothing, so its
plan holds all of those (some 140 ms), and it is as rare in the task loop as it is common
among first frames.

Exit status 1 when the floor is missed, 2 on bad arguments.
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np

from picker.simulated import run_episode
from picker.strategies import UNDER_UNPICKABLE
from picker.trials import FLOOR_PLAN_MS, TrialConfig, UsageError, episode_seed
from scenes.cli import Parser

TIMES = ("plan_ms", "plan_cpu_ms", "decide_ms", "motion_plan_ms")


def first_plan(config: TrialConfig, index: int) -> dict | None:
    """The first attempt's record of episode `index`, or None when it planned nothing."""
    records: list[dict] = []
    run_episode(config, index, episode_seed(config.seed, index), records.append, max_attempts=1)
    if not records or records[0].get("plan_ms") is None or records[0]["suction"] is None:
        return None
    return records[0]


def bench(config: TrialConfig, piles: int, repeats: int) -> dict:
    per_pile, planned, deterministic = [], 0, True
    for i in range(piles):
        runs = [first_plan(config, i) for _ in range(repeats)]
        if any(r is None for r in runs):
            continue  # nothing to plan on this pile's first frame
        planned += 1
        chosen = {(r["object"], tuple(r["suction"]["position"])) for r in runs}
        deterministic &= len(chosen) == 1
        fastest = min(runs, key=lambda r: r["plan_ms"])
        per_pile.append({k: fastest[k] for k in TIMES}
                        | {"plan_ms_min": min(r["plan_ms"] for r in runs),
                           "plan_ms_max": max(r["plan_ms"] for r in runs),
                           "last_resort": fastest["reason"] == UNDER_UNPICKABLE})
    out = {"task": config.task, "perception": config.perception, "seed": config.seed,
           "piles": piles, "planned": planned, "repeats": repeats,
           "deterministic": deterministic, "load_average": os.getloadavg()[0]}
    return out | summarise(per_pile)


def summarise(per_pile: list[dict]) -> dict:
    """The figures of the piles' fastest plans (each a dict of TIMES, plan_ms_min, plan_ms_max
    and last_resort): the means over the usual plans, the floor judged on them, and the last
    resort's plans apart."""
    usual = [p for p in per_pile if not p["last_resort"]]
    rest = [p for p in per_pile if p["last_resort"]]
    out: dict = {"last_resort_piles": len(rest)}
    if rest:
        out["last_resort_mean_plan_ms"] = float(np.mean([p["plan_ms"] for p in rest]))
    if usual:
        out.update({f"mean_{k}": float(np.mean([p[k] for p in usual])) for k in TIMES})
        out["max_plan_ms"] = float(max(p["plan_ms"] for p in usual))
        # how far the repeats of one pile spread: what a single measurement can be off by
        out["mean_repeat_spread_ms"] = float(np.mean([p["plan_ms_max"] - p["plan_ms_min"]
                                                      for p in usual]))
        out["floor_plan_ms"] = FLOOR_PLAN_MS
        out["floor_met"] = out["mean_plan_ms"] <= FLOOR_PLAN_MS
    return out


def main(argv=None) -> int:
    p = Parser(prog="python -m picker.benchmark",
               description="The task loop's plan time, comparable across runs.")
    p.add_argument("--piles", type=int, default=20, help="piles (episodes 0..N-1; default 20)")
    p.add_argument("--repeats", type=int, default=3, help="plans of each pile (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", default="random", choices=("random", "target"))
    p.add_argument("--object", default="green_book", help="the target (with --task target)")
    p.add_argument("--perception", default="oracle", choices=("oracle", "learned"),
                   help="default oracle: the plan time without the model's")
    p.add_argument("--last-resort", action="store_true",
                   help="random picking's last resort (as `run_demo.py stats --last-resort`)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.piles < 1 or args.repeats < 1:
        p.error("--piles and --repeats must be >= 1")
    try:
        config = TrialConfig(task=args.task, episodes=args.piles, seed=args.seed,
                             perception=args.perception,
                             target=args.object if args.task == "target" else None,
                             last_resort=args.last_resort)
        result = bench(config, args.piles, args.repeats)
    except UsageError as err:
        print(f"picker.benchmark: error: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    elif "mean_plan_ms" not in result:
        print("no pile planned anything but the last resort" if result["planned"]
              else "no pile had anything to plan")
    else:
        r = result
        print(f"{r['planned']} of {r['piles']} piles planned {r['repeats']} times each "
              f"({'the same pick every time' if r['deterministic'] else 'PICKS DIFFERED'}), "
              f"load average {r['load_average']:.2f}")
        print(f"plan time, fastest of the repeats: {r['mean_plan_ms']:.1f} ms wall, "
              f"{r['mean_plan_cpu_ms']:.1f} ms CPU (largest {r['max_plan_ms']:.1f} ms wall; floor "
              f"{FLOOR_PLAN_MS:.0f} ms {'met' if r['floor_met'] else 'MISSED'}); decision "
              f"{r['mean_decide_ms']:.1f} ms, arm's planner {r['mean_motion_plan_ms']:.1f} ms; "
              f"repeats of a pile spread by {r['mean_repeat_spread_ms']:.1f} ms on average")
    if result["last_resort_piles"] and not args.json:
        print(f"of the piles planned, {result['last_resort_piles']} planned random picking's "
              f"last resort, after the pushes: {result['last_resort_mean_plan_ms']:.1f} ms mean "
              f"(not in the plan time above)")
    if not result["deterministic"]:
        return 1
    return 0 if result.get("floor_met", True) else 1


if __name__ == "__main__":
    raise SystemExit(main())
