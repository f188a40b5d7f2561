"""python -m picker.soak [--episodes 1000] [--seed 100010] [--workers 2] --out DIR [--resume]
                        [--check] [--json]

What only a long run shows: random picking with the simulator's masks over many piles, then
its records checked. No episode ended in an error; every episode is recorded once, with its
attempts numbered from 0 without a gap or a repeat, and no attempt belongs to an episode that
is not recorded; and each worker process's resident memory stayed flat, under 10% growth from
the episodes it ran at the 50th (and past its own first 25, for a worker that `--resume`
started) to the end of the run. `--check` checks a run already made
(any trial folder whose episodes record their worker's memory). Exit status 1 when a check
fails, 2 on bad arguments.
"""
from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from picker.outcomes import Outcome
from picker.trials import (RUN_FILE, TrialConfig, UsageError, load_run, run_command, run_trials,
                           seed_set, summarize, trial_parser)

SOAK_SEED = 100010  # a reporting seed of its own: the soak's piles are only reported on
FROM_EPISODE = 50  # memory is judged from here on: the caches of the first piles have filled
WINDOW = 10  # episodes whose median resident memory stands for a worker's start and end
# a worker's own first episodes, not judged either: by the 50th episode each of two workers has
# run 25; a worker that `--resume` starts later warms up the same way
WORKER_WARMUP = 25
MAX_GROWTH = 0.10


def record_checks(attempts: list[dict], episodes: list[dict], planned: int) -> dict:
    """Counts of what a run's records should never show: errors, episodes missing, recorded
    twice or beyond the plan, attempts repeated, skipped or without their episode."""
    indices = Counter(e["episode"] for e in episodes)
    numbers = defaultdict(list)
    for a in attempts:
        numbers[a["episode"]].append(a["attempt"])
    repeated = sum(len(ns) - len(set(ns)) for ns in numbers.values())
    gaps = sum(sorted(set(ns)) != list(range(len(set(ns)))) for ns in numbers.values())
    return {
        "error_episodes": sum(e.get("status") == "error" for e in episodes),
        "error_attempts": sum(a.get("outcome") == Outcome.ERROR.value for a in attempts),
        "missing_episodes": len(set(range(planned)) - set(indices)),
        "duplicated_episodes": sum(n - 1 for n in indices.values()),
        "unplanned_episodes": sum(1 for i in indices if not 0 <= i < planned),
        "duplicated_attempts": repeated,
        "episodes_with_skipped_attempts": gaps,
        "attempts_without_episode": sum(len(v) for i, v in numbers.items() if i not in indices),
    }


def memory_by_worker(episodes: list[dict], from_episode: int = FROM_EPISODE,
                     window: int = WINDOW, warmup: int = WORKER_WARMUP) -> list[dict]:
    """Per worker process (by PID): its resident memory over the episodes it ran from
    `from_episode` on, past its own first `warmup` episodes (a worker started by `--resume`
    fills its caches as the first ones did), in episode order (each worker takes the lowest
    index left, so the order of its episodes is the order in which it ran them). `growth`
    compares the median of its last `window` episodes with that of its first `window`; a worker
    with fewer than 2 windows of episodes is listed and not judged."""
    runs, ran = defaultdict(list), Counter()
    for e in sorted(episodes, key=lambda e: e["episode"]):
        if e.get("rss_mb") is None:
            continue
        ran[e["worker_pid"]] += 1
        if e["episode"] >= from_episode and ran[e["worker_pid"]] > warmup:
            runs[e["worker_pid"]].append(e["rss_mb"])
    rows = []
    for pid, rss in runs.items():
        judged = len(rss) >= 2 * window
        start, end = float(np.median(rss[:window])), float(np.median(rss[-window:]))
        rows.append({"worker_pid": pid, "episodes": len(rss), "start_mb": start, "end_mb": end,
                     "peak_mb": float(max(rss)),
                     "growth": end / start - 1 if judged else None,
                     "peak_growth": max(rss) / start - 1 if judged else None})
    return rows


def check(out: Path) -> dict:
    """The checks of the soak on the run in `out`."""
    if not (out / RUN_FILE).is_file():
        raise UsageError(f"{out} holds no run ({RUN_FILE} is missing): run the soak first")
    config, attempts, episodes = load_run(out)
    if episodes and all(e.get("rss_mb") is None for e in episodes):
        raise UsageError(f"{out}: its episodes do not record their worker's memory (a run made "
                         "before the soak's records, or on a system without /proc)")
    summary = summarize(config, attempts, episodes)
    counts = record_checks(attempts, episodes, config.episodes)
    workers = memory_by_worker(episodes)
    judged = [w for w in workers if w["growth"] is not None]
    return {"out": str(out), "seed": config.seed, "seed_set": seed_set(config.seed),
            "episodes": len(episodes), "planned": config.episodes, **counts,
            "workers": workers, "max_growth": MAX_GROWTH,
            "memory_flat": bool(judged) and all(w["growth"] < MAX_GROWTH for w in judged),
            "records_clean": not any(counts.values()),
            "attempts": summary["attempts"], "success_rate": summary["success_rate"],
            "double_pick_rate": summary["double_pick_rate"],
            "bins_cleared_rate": summary["bins_cleared_rate"],
            "picks_per_hour": summary.get("picks_per_hour")}


def text(result: dict) -> str:
    pct = lambda v: "–" if v is None else f"{100 * v:.1f}%"  # noqa: E731
    lines = [f"{result['episodes']} of {result['planned']} episodes, seed {result['seed']} "
             f"({result['seed_set']}); {result['attempts']} attempts, attempt success "
             f"{pct(result['success_rate'])}, bins cleared {pct(result['bins_cleared_rate'])}",
             "records: " + ", ".join(f"{k.replace('_', ' ')} {result[k]}" for k in (
                 "error_episodes", "error_attempts", "missing_episodes", "duplicated_episodes",
                 "unplanned_episodes", "duplicated_attempts", "episodes_with_skipped_attempts",
                 "attempts_without_episode"))]
    for w in result["workers"]:
        growth = ("not judged (too few episodes)" if w["growth"] is None else
                  f"growth {pct(w['growth'])} (peak {pct(w['peak_growth'])})")
        lines.append(f"worker {w['worker_pid']}: {w['episodes']} episodes from the "
                     f"{FROM_EPISODE}th, {w['start_mb']:.0f} -> {w['end_mb']:.0f} MiB, {growth}")
    verdict = result["records_clean"] and result["memory_flat"]
    lines.append("soak " + ("passed" if verdict else "FAILED") +
                 f" (records clean: {result['records_clean']}, memory flat under "
                 f"{pct(result['max_growth'])}: {result['memory_flat']})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = trial_parser("python -m picker.soak", __doc__, count_default=1000, seed=SOAK_SEED,
                          workers=2, perception=False)
    parser.add_argument("--check", action="store_true", help="check the run in --out only")
    args = parser.parse_args(argv)

    def work() -> dict:
        if not args.check:
            from picker.simulated import run_episode  # the simulator, once the arguments are good
            config = TrialConfig(task="random", episodes=args.episodes, seed=args.seed,
                                 perception="oracle")
            run_trials(config, args.out, run_episode, workers=args.workers, resume=args.resume)
        return check(args.out)
    return run_command(parser, args, "--episodes", work, text,
                       lambda r: r["records_clean"] and r["memory_flat"])


if __name__ == "__main__":
    raise SystemExit(main())
