"""The picking demo and its trial statistics.

  python run_demo.py random [--seed S] [--objects N] [--perception learned|oracle]
                            [--checkpoint PATH] [--[no-]complete] [--strategy occlusion|naive]
                            [--last-resort] [--gui] [--out DIR]
  python run_demo.py target --object green_book [same options]
  python run_demo.py stats --task random|target [--object NAME] --episodes K [--seed S]
                           [--workers W] [--strategy occlusion,naive] [--out DIR] [--resume] [--json]

`random` moves every object of a seeded pile from the source bin to the destination bin; `target`
removes what hides the target into the destination bin, then puts the target into the cardboard
box. Both print one line per attempt and a summary. `stats` runs headless trials into DIR
(attempts.jsonl, episodes.jsonl, summary.json, report.md with figures); with several strategies,
each gets DIR/<strategy>/ on the same seeds and DIR/report.md sets them side by side.
Exit status: 0, or 2 for bad input (one line on stderr).
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
from pathlib import Path

# Only modules that do not load the simulator come first: bad input is refused in one line,
# before pybullet prints its banner.
from picker.trials import (DEFAULT_N_OBJECTS, TASKS, TrialConfig, UsageError, check_run_dir,
                           run_trials, stopped)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        raise UsageError(f"{message} (see: python run_demo.py {self.prog.split()[-1]} --help)"
                         if " " in self.prog else message)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="run_demo.py", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="{random,target,stats}")
    for name, text in (("random", "clear a pile into the destination bin"),
                       ("target", "dig out one object and put it into the cardboard box")):
        _add_demo_parser(sub, name, text)
    _add_stats_parser(sub)
    return parser


def _add_pick_options(p, many_strategies: bool = False) -> None:
    """The options of every command that picks: the piles, the perception, the strategy, the
    cell."""
    p.add_argument("--seed", type=int, default=0, help="seed of the piles (default 0)")
    p.add_argument("--objects", type=int, default=DEFAULT_N_OBJECTS,
                   help=f"objects per pile (default {DEFAULT_N_OBJECTS})")
    p.add_argument("--perception", default="learned",
                   help="learned (the shipped model, or --checkpoint's) | oracle (the "
                        "simulator's truth of what the camera sees); default learned")
    p.add_argument("--checkpoint", default=None,
                   help="another trained model for --perception learned (perception.train's "
                        "RUN/best.pt; default: the model shipped in the package)")
    p.add_argument("--complete", action=argparse.BooleanOptionalAction, default=None,
                   help="--perception learned: the model's masks completed from the objects' "
                        "models fitted to the depth image, the default (test mPQ 68.3); "
                        "--no-complete: the masks as the network draws them")
    p.add_argument("--strategy", default="support",
                   help="support (what rests on what) | occlusion (the paper's 10%% rule) | "
                        "naive" + (", or several: support,occlusion,naive" if many_strategies
                                   else "") + " (default support)")
    p.add_argument("--cups", default="large,small",
                   help="the cup's lips the planner may choose between per pick: large (the "
                        "outer lip), small (the inner lip, for faces narrower than the cup); "
                        "default large,small")
    p.add_argument("--out", type=Path, default=None, help="folder for the records")
    p.add_argument("--faults", default="none", metavar="NAME=VALUE,...",
                   help="faults of the cell the planner is not told of: depth_noise (m), "
                        "depth_holes (share of pixels), extrinsics_mm, extrinsics_deg, "
                        "mass_scale, friction_scale, vacuum_scale (default none)")
    p.add_argument("--pipeline", action=argparse.BooleanOptionalAction, default=True,
                   help="look at the bin while the arm carries the last pick away, from a "
                        "frame taken once it has left the camera's view, so that the arm "
                        "waits only for the compute that outlasts its motion (the default); "
                        "--no-pipeline: look once the arm is back")
    p.add_argument("--last-resort", action="store_true",
                   help="random picking lifts an object from under those it cannot pick or "
                        "push over, rather than give the bin up: fewer objects left behind, "
                        "more double picks")


def _add_demo_parser(sub, name: str, text: str) -> None:
    p = sub.add_parser(name, help=text)
    if name == "target":
        p.add_argument("--object", required=True, help="the target, e.g. green_book")
    _add_pick_options(p)
    p.add_argument("--gui", action="store_true",
                   help="open the pybullet window (needs a display), each decision drawn in "
                        "it; it stays open after the episode until closed")
    p.add_argument("--gui-hold", type=float, default=None, metavar="SECONDS",
                   help="with --gui: close the window this long after the episode")
    p.add_argument("--video", type=Path, default=None, metavar="FILE.mp4",
                   help="record the episode, headless, from beside the cell")


def _add_stats_parser(sub) -> None:
    p = sub.add_parser("stats", help="headless trials with statistics and a report")
    p.add_argument("--task", required=True, help="random | target")
    p.add_argument("--object", default=None, help="the target of the target task")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--video-episodes", type=int, default=0, metavar="N",
                   help="record the first N episodes of each strategy into --out's videos/")
    p.add_argument("--backend", default="local",
                   help="local (this machine's processes, the default) or ray (picker.cluster)")
    p.add_argument("--address", default=None,
                   help="with --backend ray: a Ray cluster's address, or auto (default: a Ray "
                        "of --workers CPUs started here)")
    p.add_argument("--save-dataset", type=Path, metavar="DIR",
                   help="save every frame the robot acts on, with its exact masks, as a dataset "
                        "(npz piles and COCO-amodal) to fine-tune the segmenter on")
    _add_pick_options(p, many_strategies=True)


def _names(text: str) -> tuple[str, ...]:
    """The names of a comma-separated option."""
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _check_perception(config: TrialConfig) -> None:
    if config.perception == "learned":
        if not Path(config.checkpoint).is_file():
            raise UsageError(f"{config.checkpoint}: no such checkpoint file")
        from picker.simulated import make_segmenter
        # a bad checkpoint: UsageError
        make_segmenter(config.perception, config.checkpoint, config.complete)


def _print_attempt(rec: dict) -> None:
    occ = rec.get("occluded_ratio")
    print(f"  #{rec['attempt']:<2d} {str(rec.get('object')):28s} "
          f"occluded {'  –  ' if occ is None else f'{100 * occ:4.1f}%'}  "
          f"-> {rec.get('destination', ''):15s} {rec['outcome']:13s} "
          f"plan {rec.get('plan_ms') or 0:6.1f} ms  motion {rec.get('motion_s', 0):5.2f} s"
          + (f"  ({rec['detail']})" if rec["outcome"] != "success" and rec.get("detail") else ""),
          flush=True)


def _print_summary(s: dict) -> None:
    def pct(v):
        return "–" if v is None else f"{100 * v:.1f}%"

    fails = ", ".join(f"{k} {v}" for k, v in s["failures"].items() if v) or "none"
    print(f"{s['attempts']} attempts, {s['successes']} successes ({pct(s['success_rate'])}); "
          f"failures: {fails}")
    pph, plan = s["picks_per_hour"], s["mean_plan_ms"]
    print(f"episodes completed {s['episodes_completed']}/{s['episodes']}; picks per hour "
          f"{'–' if pph is None else f'{pph:.0f}'}; mean plan time "
          f"{'–' if plan is None else f'{plan:.1f} ms'}")
    if s.get("objects"):
        print(f"objects cleared {s['objects_cleared']}/{s['objects']} "
              f"({pct(s['objects_cleared_rate'])}); bins cleared {s['bins_cleared']}/"
              f"{s['episodes']} ({pct(s['bins_cleared_rate'])}); {s['seed_set']} seeds; "
              f"picks per hour with compute as CPU time {s['picks_per_hour_cpu'] or 0:.0f}")
        print(f"objects left in the source bin {s['objects_left']}/{s['objects']}, lost outside "
              f"every container {s.get('objects_lost', 0)}; pushes "
              f"{s['pushes']} ({s['pushes_moved']} moved something); attempts on the wider cone "
              f"{s['steep_cone_attempts']} ({s['steep_cone_successes']} successes)")
    if s["task"] == "target":
        print(f"target in the box in {pct(s['target_success_rate'])} of episodes; mean picks to "
              f"target {s['mean_picks_to_target']}, mean minimal obstacles {s['mean_min_obstacles']}")


def demo(args) -> int:
    config = TrialConfig(task=args.command, episodes=1, seed=args.seed, n_objects=args.objects,
                         strategy=args.strategy, perception=args.perception,
                         target=args.object if args.command == "target" else None,
                         checkpoint=args.checkpoint, last_resort=args.last_resort,
                         complete=args.complete, cups=_names(args.cups), faults=args.faults,
                         pipelined=args.pipeline)
    _check_perception(config)
    if args.gui and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        # pybullet would print "cannot connect to X server" and then hang
        raise UsageError("--gui needs a display, and DISPLAY is not set: film the episode "
                         "headless with --video FILE.mp4, or run under a virtual display "
                         "(xvfb-run)")
    if args.gui_hold is not None and (not args.gui or args.gui_hold < 0):
        raise UsageError(f"--gui-hold takes seconds (0 or more) and goes with --gui; got "
                         f"{args.gui_hold}" + ("" if args.gui else " without --gui"))
    from picker.simulated import run_episode
    target = config.target
    if args.video is not None:
        _check_video_path(args.video)
    if args.out:
        check_run_dir(config, args.out, resume=False, resumable=False)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "run"
        print(f"{args.command} picking, seed {args.seed}, {config.n_objects} objects, "
              f"{args.strategy} strategy, {args.perception} perception"
              + (", masks completed from the fitted models" if config.complete else "")
              + (f", target {target}" if target else ""), flush=True)
        episodes = []
        summary = run_trials(config, out, functools.partial(run_episode, gui=args.gui,
                                                       redraw_missing_target=False,
                                                       video=args.video,
                                                       gui_hold_s=args.gui_hold),
                             on_attempt=_print_attempt, on_episode=episodes.append)
        ep = episodes[0]
        if ep["status"] == "target_not_in_scene":
            raise UsageError(ep["detail"])
        if ep["status"] == "error":
            print(ep["traceback"], file=sys.stderr)
        print(f"episode {ep['status']}: {ep.get('successes', 0)} of {ep.get('n_objects', 0)} "
              f"objects picked, {ep.get('left_in_source', '–')} left in the source bin")
        for push in ep.get("pushes", []):
            print(f"  pushed {push['object']} over ({push['stopped_by']}, "
                  f"{100 * push['pushed_m']:.0f} cm; moved {len(push['moved'])} object(s))")
        _print_summary(summary)
        if args.out:
            print(f"records in {out}")
        if args.video is not None and ep.get("video"):
            print(f"video in {args.video}")
    return 0


def _check_video_path(path: Path) -> None:
    if path.suffix.lower() != ".mp4":
        raise UsageError(f"--video {path}: give a file name ending in .mp4")
    if path.parent.exists() and not path.parent.is_dir():
        raise UsageError(f"--video {path}: {path.parent} is not a folder")
    path.parent.mkdir(parents=True, exist_ok=True)


def _stats_configs(args) -> dict[str, TrialConfig]:
    """One run's settings per strategy named, the command line checked (UsageError)."""
    task = args.task
    if task not in TASKS:
        raise UsageError(f"unknown task {task!r}; valid: {', '.join(TASKS)}")
    if task == "target" and not args.object:
        raise UsageError("the target task needs --object NAME")
    if task == "random" and args.object:
        raise UsageError("--object belongs to the target task (--task target)")
    strategies = [s.strip() for s in args.strategy.split(",") if s.strip()]
    if not strategies or len(set(strategies)) != len(strategies):
        raise UsageError("--strategy takes one name or distinct names joined by commas")
    configs = {s: TrialConfig(task=task, episodes=args.episodes, seed=args.seed,
                              n_objects=args.objects, strategy=s, perception=args.perception,
                              target=args.object, checkpoint=args.checkpoint,
                              last_resort=args.last_resort, complete=args.complete,
                              cups=_names(args.cups), faults=args.faults,
                              pipelined=args.pipeline)
               for s in strategies}
    if args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    if args.video_episodes < 0:
        raise UsageError(f"--video-episodes must be 0 or more, got {args.video_episodes}")
    from picker.cluster import check_backend
    check_backend(args.backend, args.address)
    if args.save_dataset is not None and (args.save_dataset.exists()
                                          and not args.save_dataset.is_dir()):
        raise UsageError(f"--save-dataset {args.save_dataset} is not a folder")
    return configs


def _episode_fn(args, run_dir: Path, frames_dir: Path | None):
    """The episode function of a run: with videos of its first episodes and the frames saved
    as a dataset, when asked for."""
    from picker.simulated import run_episode
    options = {}
    if args.video_episodes:
        (run_dir / "videos").mkdir(parents=True, exist_ok=True)
        options.update(video_dir=run_dir / "videos", video_episodes=args.video_episodes)
    if frames_dir is not None:
        frames_dir.mkdir(parents=True, exist_ok=True)
        options.update(dataset_dir=frames_dir)
    return functools.partial(run_episode, **options) if options else run_episode


def _run_strategy(args, strategy: str, config: TrialConfig, run_dir: Path,
                  frames_dir: Path | None) -> dict:
    """One strategy's run, its dataset finished and its report written; its summary."""
    from picker.report import write_report
    done = [0]

    def progress(ep):
        done[0] += 1
        if not args.json:
            print(f"[{strategy}] episode {ep['episode']} {ep['status']} "
                  f"({done[0]} this run)", flush=True)

    summary = run_trials(config, run_dir, _episode_fn(args, run_dir, frames_dir),
                         workers=args.workers, resume=args.resume, on_episode=progress,
                         backend=args.backend, address=args.address)
    if frames_dir is not None:
        from picker.dataset import finish_dataset
        saved = finish_dataset(frames_dir)
        if not args.json:
            print(f"[{strategy}] dataset: {saved['frames']} frames of {saved['piles']} piles "
                  f"in {frames_dir}")
    write_report({strategy: run_dir}, run_dir)
    return summary


def stats(args) -> int:
    configs = _stats_configs(args)
    strategies = list(configs)
    several = len(strategies) > 1
    out = args.out or Path("runs") / f"stats-{args.task}"
    runs = {s: out / s if several else out for s in strategies}
    for strategy, config in configs.items():
        check_run_dir(config, runs[strategy], args.resume)
    _check_perception(next(iter(configs.values())))
    summaries = {}
    for strategy, config in configs.items():
        frames_dir = (None if args.save_dataset is None else
                      args.save_dataset / strategy if several else args.save_dataset)
        summaries[strategy] = _run_strategy(args, strategy, config, runs[strategy], frames_dir)
    if several:
        from picker.report import write_report
        write_report(runs, out, title=f"{args.task} picking: " + " versus ".join(strategies))
    if args.json:
        print(json.dumps(summaries if several else summaries[strategies[0]]))
    else:
        for strategy, s in summaries.items():
            print(f"== {strategy} ({runs[strategy]})")
            _print_summary(s)
        print(f"report: {out / 'report.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = None
    try:
        args = build_parser().parse_args(argv)
        return demo(args) if args.command in ("random", "target") else stats(args)
    except UsageError as err:
        print(f"run_demo.py: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        resumable = args is not None and args.command == "stats" and args.out is not None
        return stopped("run_demo.py", args.out if resumable else None, stop)


if __name__ == "__main__":
    raise SystemExit(main())
