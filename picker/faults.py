"""python -m picker.faults [--episodes 100] [--seed 100005] [--perception oracle] [--workers 2]
                         [--faults NAME=VALUE;NAME=VALUE...] --out DIR [--resume] [--json]

How picking holds up when the cell is less kind than the simulator's defaults: the same piles
picked with no fault and under each fault alone (`scenes.faults`; by default the magnitudes of
a structured-light camera, a calibration a few millimetres off, and objects and a vacuum off
from their specifications), each a trial folder of its own (DIR/none/, DIR/<fault>/), resumable
like any other, and DIR/report.md setting them side by side. The floor: no crash, and attempt
success at least 95% under each fault. Exit status 1 when a run misses it, 2 on bad arguments.
"""
from __future__ import annotations

import sys
from pathlib import Path

from picker.trials import (TrialConfig, UsageError, run_command, run_trials, seed_set,
                           trial_parser)
from scenes.faults import Faults

DEFAULT_FAULTS = ("depth_noise=0.002", "depth_holes=0.03", "extrinsics_mm=5",
                  "extrinsics_deg=0.5", "mass_scale=1.3", "friction_scale=0.7",
                  "vacuum_scale=0.7")
FLOOR_SUCCESS = 0.95  # attempt success under each single fault


def fault_sets(text: str | None) -> list[str]:
    """The runs: no fault, then each set given (`;` between sets), spelt one way."""
    given = DEFAULT_FAULTS if text is None else [t for t in text.split(";") if t.strip()]
    try:
        sets = ["none"] + [Faults.parse(t).text() for t in given]
    except ValueError as err:
        raise UsageError(f"--faults: {err}") from None
    if len(set(sets)) < len(sets):
        raise UsageError("--faults: each set of faults once, and none of them empty")
    return sets


def row(name: str, summary: dict) -> dict:
    return {"faults": name, "episodes": summary["episodes"], "attempts": summary["attempts"],
            "success_rate": summary["success_rate"], "double_pick_rate":
            summary["double_pick_rate"], "bins_cleared_rate": summary["bins_cleared_rate"],
            "suction_on_object_rate": summary["suction_on_object_rate"],
            "errors": summary["errors"],
            "floor_met": summary["errors"] == 0 and (summary["success_rate"] or 0.0)
            >= FLOOR_SUCCESS}


def run(sets: list[str], episodes: int, seed: int, perception: str, workers: int, out: Path,
        resume: bool = False) -> dict:
    from picker.report import write_report  # the simulator loads once the arguments are good
    from picker.simulated import run_episode
    rows, runs = [], {}
    for faults in sets:
        config = TrialConfig(task="random", episodes=episodes, seed=seed, perception=perception,
                             faults=faults)
        name = faults.replace(",", "+")
        runs[name] = out / name
        summary = run_trials(config, runs[name], run_episode, workers=workers, resume=resume)
        rows.append(row(faults, summary))
        print(f"{faults:26s} attempt success {100 * (summary['success_rate'] or 0):.1f}%",
              file=sys.stderr, flush=True)
    write_report(runs, out, title="random picking under faults of the cell")
    return {"seed": seed, "seed_set": seed_set(seed), "perception": perception,
            "episodes": episodes, "runs": rows, "floor": FLOOR_SUCCESS,
            "floor_met": all(r["floor_met"] for r in rows)}


def table(result: dict) -> str:
    lines = ["| faults | attempts | attempt success | double picks | bins cleared | "
             "suction points on the object | errors |", "|---|---|---|---|---|---|---|"]
    pct = lambda v, d=1: "–" if v is None else f"{100 * v:.{d}f}%"  # noqa: E731
    for r in result["runs"]:
        lines.append(f"| {r['faults']} | {r['attempts']} | {pct(r['success_rate'])} | "
                     f"{pct(r['double_pick_rate'], 2)} | {pct(r['bins_cleared_rate'])} | "
                     f"{pct(r['suction_on_object_rate'])} | {r['errors']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = trial_parser("python -m picker.faults", __doc__)
    parser.add_argument("--faults", default=None,
                        help="sets of faults joined by ';' (default: each of "
                             f"{', '.join(DEFAULT_FAULTS)} alone)")
    args = parser.parse_args(argv)
    return run_command(parser, args, "--episodes", lambda: run(
        fault_sets(args.faults), args.episodes, args.seed, args.perception, args.workers,
        args.out, args.resume), table, lambda r: r["floor_met"])


if __name__ == "__main__":
    raise SystemExit(main())
