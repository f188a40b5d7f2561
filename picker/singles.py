"""python -m picker.singles [--drops 20] [--seed 100005] [--perception oracle] [--workers 2]
                          [--objects NAME,NAME...] --out DIR [--json]

Every object the cup should take, in every resting pose: each suctionable catalog object dropped
alone into the source bin `--drops` times (each drop a random pose, seeded as a trial's
episodes), and picked by the planner. Per object, the drops whose object ended in the
destination bin, the attempts and their success; each object's run is a trial folder of its own
(DIR/<object>/), resumable like any other. The floor: every object picked in at least 98% of
its drops. Exit status 1 when an object misses it, 2 on bad arguments.
"""
from __future__ import annotations

import sys
from pathlib import Path

from picker.trials import (TrialConfig, run_command, run_trials, seed_set, target_spec,
                           trial_parser)
from scenes.catalog import OBJECTS

FLOOR_PICKED = 0.98  # of each object's drops


def object_row(name: str, summary: dict) -> dict:
    return {"object": name, "drops": summary["episodes"], "picked": summary["objects_cleared"],
            "picked_rate": summary["objects_cleared_rate"], "attempts": summary["attempts"],
            "success_rate": summary["success_rate"],
            "stopped": summary["unfinished_by_status"],
            "floor_met": (summary["objects_cleared_rate"] or 0.0) >= FLOOR_PICKED}


def run(names: list[str], drops: int, seed: int, perception: str, workers: int, out: Path,
        resume: bool = False) -> dict:
    from picker.simulated import run_episode  # the simulator loads once the arguments are good
    rows = []
    for name in names:
        config = TrialConfig(task="random", episodes=drops, seed=seed, n_objects=1,
                             perception=perception, pool=(name,))
        summary = run_trials(config, out / name, run_episode, workers=workers, resume=resume)
        rows.append(object_row(name, summary))
        print(f"{name:26s} picked {rows[-1]['picked']}/{drops}", file=sys.stderr, flush=True)
    picked = sum(r["picked"] for r in rows)
    return {"seed": seed, "seed_set": seed_set(seed), "perception": perception, "drops": drops,
            "objects": rows, "picked": picked, "picked_rate": picked / (drops * len(rows)),
            "floor": FLOOR_PICKED, "floor_met": all(r["floor_met"] for r in rows)}


def table(result: dict) -> str:
    lines = ["| object | picked | attempts | attempt success | unfinished |", "|---|---|---|---|---|"]
    for r in result["objects"]:
        stops = ", ".join(f"{k} {v}" for k, v in r["stopped"].items()) or "–"
        lines.append(f"| {r['object']} | {r['picked']} of {r['drops']} | {r['attempts']} | "
                     f"{100 * (r['success_rate'] or 0):.1f}% | {stops} |")
    lines.append(f"| all | {result['picked']} of {result['drops'] * len(result['objects'])} "
                 f"({100 * result['picked_rate']:.1f}%) | | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = trial_parser("python -m picker.singles", __doc__, count="--drops", count_default=20)
    parser.add_argument("--objects", default=None,
                        help="catalog names joined by commas (default: every suctionable one)")
    args = parser.parse_args(argv)

    def work() -> dict:
        names = ([target_spec(n.strip()).name for n in args.objects.split(",") if n.strip()]
                 if args.objects else [o.name for o in OBJECTS if o.suctionable])
        return run(names, args.drops, args.seed, args.perception, args.workers, args.out,
                   args.resume)
    return run_command(parser, args, "--drops", work, table, lambda r: r["floor_met"])


if __name__ == "__main__":
    raise SystemExit(main())
