"""Many episodes of a task: seeded, optionally in parallel worker processes, streamed to disk as
each attempt completes, resumable, and summarised.

Files of a run folder:
  run.json        the configuration (a resumed run must match it)
  attempts.jsonl  one JSON line per attempt, written and flushed as the attempt completes
  episodes.jsonl  one JSON line per finished episode (its seed, status, traceback on error)
  summary.json    the figures of `summarize`, rewritten after every episode
Only the main process writes; workers send their records through a queue. An episode is finished
once its line is in episodes.jsonl: a resumed run keeps those and reruns the others from scratch,
dropping any attempts they had streamed, so the same seed always gives the same records.
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import json
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
import traceback
from collections import Counter
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from perception.shipped import ROBOT_COMPLETES, SHIPPED_CHECKPOINT
from picker.outcomes import FAILURES, Outcome
from picker.strategies import STRATEGIES
from scenes.catalog import SUCTIONABLE_IDS, ObjectSpec, resolve
from scenes.cli import Parser, Terminated, sigterm_as_interrupt
from scenes.faults import Faults
from scenes.files import (FolderLocked, folder_lock, replaced_atomically,
                          write_text_atomic)

TASKS = ("random", "target")
CUPS = ("large", "small")  # motion.suction.CUPS, named here without loading the simulator
LARGE = CUPS[0]
DEFAULT_N_OBJECTS = 8  # objects per pile of the demo and the trials
PERCEPTIONS = ("oracle", "learned")
RUN_FILE, ATTEMPTS_FILE, EPISODES_FILE, SUMMARY_FILE = (
    "run.json", "attempts.jsonl", "episodes.jsonl", "summary.json")
FRAMES_DIR = "frames"
ORPHAN_CHECK_S = 1.0  # how often an idle worker checks that the main process still runs
STOP_WAIT_S = 1.0  # how long a stopped run waits for its busy workers before ending them
MAX_FRAMES = 40  # decision frames kept per run folder

# The evaluation protocol: piles are told apart by the run's --seed (episode i of seed S is
# seeded by SeedSequence([S, i])). Rules are developed on tuning seeds only; the figures a
# release reports come from reporting seeds, which nobody looks at while tuning.
TUNING_SEEDS = range(0, 100_000)
REPORTING_SEEDS = range(100_000, 200_000)
# The headline runs: --seed 100005 --episodes 200. A reporting seed whose records were read
# beyond its summary while rules were still being changed is spent, no longer held out:
# 100000 (its report led to a larger inner lip) and 100001 (its failed attempts were listed
# before the drags and the seal's standoff were built); 100002 to 100004 gave earlier
# releases' figures; 100010 is the soak's (`picker.soak`); see docs/PICKING.md.
REPORTING_SEED = 100_005
HEADLINE_PILES = 200


def seed_set(seed: int) -> str:
    """Which of the protocol's seed ranges a run's seed lies in: tuning, reporting or other."""
    if seed in TUNING_SEEDS:
        return "tuning"
    return "reporting" if seed in REPORTING_SEEDS else "other"


# The issues' floors, on reporting seeds over at least HEADLINE_PILES piles; learned perception
# has floors of its own.
FLOOR_SUCCESS_RATE = {"oracle": 0.99, "learned": 0.98}
FLOOR_MIN_ATTEMPTS = 100
FLOOR_DOUBLE_PICK_RATE = {"oracle": 0.005, "learned": 0.01}
FLOOR_OBJECTS_CLEARED = {"oracle": 0.99, "learned": 0.97}
FLOOR_BINS_CLEARED = {"oracle": 0.95, "learned": 0.90}
FLOOR_TARGET_SUCCESS_RATE = {"oracle": 0.99, "learned": 0.97}
FLOOR_PICKS_TO_TARGET_FACTOR = 1.1  # oracle; mean picks ≤ factor × (mean minimal obstacles + 1)
FLOOR_PICKS_PER_HOUR = {"oracle": 750.0, "learned": 700.0}  # compute counted as CPU time
FLOOR_PLAN_MS = 20.0


class UsageError(ValueError):
    """Bad input from the command line: reported in one line, exit status 2."""


def target_spec(name: str) -> ObjectSpec:
    """The catalog object of a target name (or alias, any case); UsageError listing the valid
    names otherwise."""
    try:
        return resolve(name)
    except ValueError as err:
        raise UsageError(str(err)) from None


def pile_pool(target: ObjectSpec | None, names: tuple[str, ...] | None = None) -> list[int]:
    """Catalog ids piles are drawn from: the named objects, or by default those a suction cup
    can hold, as in the paper's trials; and the target whatever it is."""
    ids = list(SUCTIONABLE_IDS) if names is None else [resolve(n).id for n in names]
    if target is not None and target.id not in ids:
        ids.append(target.id)
    return ids


@dataclass(frozen=True)
class TrialConfig:
    task: str = "random"  # "random" or "target"
    episodes: int = 1
    seed: int = 0
    n_objects: int = DEFAULT_N_OBJECTS  # objects dropped into the source bin per episode
    strategy: str = "support"
    perception: str = "learned"  # the shipped model; "oracle" reads the simulator's truth
    target: str | None = None  # catalog name of the target (target task)
    checkpoint: str | None = None  # the learned perception's model; None: the shipped one
    # the learned perception's masks completed from the objects' fitted models
    # (perception.completion); None: as the robot does (ROBOT_COMPLETES) for the learned
    # perception, never for the oracle, whose masks are the truth
    complete: bool | None = None
    # random picking's last resort (`picker.strategies.last_resort_picking`): fewer objects left
    # in the bin, for more double picks
    last_resort: bool = False
    # the cup's lips the planner may choose between per pick: "large" (the outer lip) and
    # "small" (the inner lip, for faces narrower than the cup)
    cups: tuple[str, ...] = CUPS
    # catalog names the piles are drawn from; None: the suctionable objects
    pool: tuple[str, ...] | None = None
    # faults of the cell (`scenes.faults.Faults.parse`): what a real camera and real objects
    # do that the simulator's defaults do not; "none" for none
    faults: str = "none"
    # look at the bin while the arm carries the last pick away (`TaskSpec.pipelined`)
    pipelined: bool = True

    def __post_init__(self):
        if self.task not in TASKS:
            raise UsageError(f"unknown task {self.task!r}; valid: {', '.join(TASKS)}")
        if self.strategy not in STRATEGIES:
            raise UsageError(f"unknown strategy {self.strategy!r}; valid: {', '.join(STRATEGIES)}")
        if self.perception not in PERCEPTIONS:
            raise UsageError(f"unknown perception {self.perception!r}; valid: {', '.join(PERCEPTIONS)}")
        if self.checkpoint is not None and self.perception != "learned":
            raise UsageError("--checkpoint goes with --perception learned only")
        if self.complete and self.perception != "learned":
            raise UsageError("--complete goes with --perception learned only")
        if self.complete is None:  # the run records what it did
            object.__setattr__(self, "complete", self.perception == "learned" and ROBOT_COMPLETES)
        if self.perception == "learned" and self.checkpoint is None:
            # the run records which model it used
            object.__setattr__(self, "checkpoint", str(SHIPPED_CHECKPOINT))
        cups = tuple(self.cups)
        unknown = [c for c in cups if c not in CUPS]
        if unknown or not cups or len(set(cups)) < len(cups) or LARGE not in cups:
            raise UsageError(f"--cups takes distinct names of {', '.join(CUPS)} joined by commas, "
                             f"{LARGE} among them; got {','.join(cups) or 'nothing'}")
        object.__setattr__(self, "cups", cups)  # a list read back from run.json compares equal
        try:  # one spelling per set of faults
            object.__setattr__(self, "faults", Faults.parse(self.faults).text())
        except ValueError as err:
            raise UsageError(f"--faults: {err}") from None
        if self.seed < 0:
            raise UsageError(f"--seed must be a non-negative integer, got {self.seed}")
        if self.episodes < 1:
            raise UsageError(f"--episodes must be at least 1, got {self.episodes}")
        if (self.task == "target") != (self.target is not None):
            raise UsageError("the target task needs --object NAME, and only it takes one")
        target = target_spec(self.target) if self.target is not None else None
        if target is not None:
            object.__setattr__(self, "target", target.name)  # one spelling per object
        if self.pool is not None:
            names = tuple(target_spec(n).name for n in self.pool)  # one spelling per object
            if not names or len(set(names)) < len(names):
                raise UsageError("a pile pool takes distinct object names")
            object.__setattr__(self, "pool", names)
        pool = pile_pool(target, self.pool)
        if not 1 <= self.n_objects <= len(pool):
            raise UsageError(f"--objects must lie in 1..{len(pool)} (the objects a suction cup "
                             f"can hold), got {self.n_objects}")

    def differences(self, other: "TrialConfig") -> list[str]:
        """Fields, other than the number of episodes, in which two runs differ."""
        return [f.name for f in fields(self)
                if f.name != "episodes" and getattr(self, f.name) != getattr(other, f.name)]


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode `index` of a run seeded with `seed`: independent of the order in
    which episodes run and of how many there are."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


# An episode: (config, index, seed, emit) -> its record; `emit` streams each attempt's record.
EpisodeFn = Callable[[TrialConfig, int, int, Callable[[dict], None]], dict]


def write_json(path: Path, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_jsonl(path: Path) -> list[dict]:
    """The records of a JSON-lines file. A last line cut short by an interruption is dropped;
    a bad line anywhere else is an error."""
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    records = []
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as err:
            if k == len(lines) - 1:
                break
            raise UsageError(f"{path}: line {k + 1} is not JSON ({err.msg})") from err
    return records


def _run_one(config: TrialConfig, index: int, episode_fn: EpisodeFn,
             emit: Callable[[dict], None]) -> dict:
    """One episode; one that raises becomes an `error` attempt and an `error` episode."""
    seed = episode_seed(config.seed, index)
    n_emitted = 0
    t0 = time.perf_counter()

    def counted(record: dict) -> None:
        nonlocal n_emitted
        n_emitted += 1
        emit({**record, "episode": index})

    try:
        record = episode_fn(config, index, seed, counted)
    except Exception:  # a failed episode must not end the batch: record it and go on
        tb = traceback.format_exc()
        counted({"attempt": n_emitted, "outcome": Outcome.ERROR.value,
                 "detail": tb.strip().splitlines()[-1], "plan_ms": None, "motion_s": 0.0,
                 "compute_s": 0.0})
        record = {"status": "error", "traceback": tb}
    wall_s = round(time.perf_counter() - t0, 3)
    release_free_heap()
    record.update(episode=index, seed=seed, wall_s=wall_s, worker_pid=os.getpid(),
                  rss_mb=resident_mb())
    return record


def release_free_heap() -> bool:
    """Hands the heap's free pages back to the system (glibc's malloc_trim): an episode
    allocates and frees a world's worth of simulator and image memory, and glibc keeps what is
    freed, so that a worker's resident memory creeps up by fragments over hundreds of episodes
    with none of it in use. Whether it ran (False where there is no glibc)."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    try:
        return getattr(ctypes.CDLL("libc.so.6"), "malloc_trim", None)
    except OSError:  # not glibc
        return None


def resident_mb() -> float | None:
    """This process's resident memory (MiB) now, where the system says (Linux); a soak run
    (`picker.soak`) follows it episode by episode to catch a leak."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return round(pages * os.sysconf("SC_PAGE_SIZE") / 2**20, 1)


def _one_compute_thread() -> None:
    """Worker processes share the cores: with a thread pool each (torch's, OpenMP's), they stall
    one another, which slows the learned segmenter many times over."""
    os.environ["OMP_NUM_THREADS"] = "1"  # read when torch loads, if it has not yet
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _worker(slot: int, config: TrialConfig, episode_fn: EpisodeFn, tasks, results) -> None:
    """Runs the episodes the main process hands out, until told to stop, or until the main
    process is gone (killed: nobody would write what follows, so the worker does not go on)."""
    _one_compute_thread()
    # Ctrl-C reaches the whole process group: the main process alone answers it, and stops
    # the workers (`_run_parallel`)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()
    while True:
        try:
            index = tasks.get(timeout=ORPHAN_CHECK_S)
        except queue.Empty:
            if os.getppid() != parent:
                results.cancel_join_thread()  # no reader is left for what is queued
                return
            continue
        if index is None:
            return
        record = _run_one(config, index, episode_fn,
                          lambda rec, i=index: results.put(("attempt", slot, i, rec)))
        results.put(("episode", slot, index, record))


class _RunFiles:
    """The run folder's streams, written by the main process only. An attempt record may carry
    a decision frame (a dict of arrays under "frame"): it is saved beside, as frames/*.npz, and
    the record keeps its path."""

    def __init__(self, out: Path):
        self.out = out
        self.attempts = open(out / ATTEMPTS_FILE, "a")
        self.episodes = open(out / EPISODES_FILE, "a")
        frames = out / FRAMES_DIR
        self.n_frames = len(list(frames.glob("*.npz"))) if frames.exists() else 0

    def _save_frame(self, record: dict) -> None:
        frame = record.pop("frame", None)
        if not isinstance(frame, dict) or self.n_frames >= MAX_FRAMES:
            return
        (self.out / FRAMES_DIR).mkdir(exist_ok=True)
        rel = f"{FRAMES_DIR}/ep{record['episode']:04d}_att{record.get('attempt', 0):02d}.npz"
        with replaced_atomically(self.out / rel) as tmp:
            np.savez_compressed(tmp, **frame)
        self.n_frames += 1
        record["frame"] = rel

    def attempt(self, record: dict) -> None:
        self._save_frame(record)
        self.attempts.write(json.dumps(record, sort_keys=True) + "\n")
        self.attempts.flush()

    def episode(self, record: dict) -> None:
        self.episodes.write(json.dumps(record, sort_keys=True) + "\n")
        self.episodes.flush()

    def close(self) -> None:
        self.attempts.close()
        self.episodes.close()


def check_run_dir(config: TrialConfig, out: Path, resume: bool, resumable: bool = True) -> None:
    """Refuses a folder that holds another run, or a run to resume with other settings (reads
    only; safe to call before anything starts). `resumable`: whether the command can take
    --resume (what the refusal suggests)."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder: choose a folder for the records")
    run_file = out / RUN_FILE
    has_data = any((out / name).exists() for name in (ATTEMPTS_FILE, EPISODES_FILE))
    if not (run_file.exists() or has_data):
        return
    if not resume:
        raise UsageError(f"{out} already holds a run: "
                         + ("pass --resume to continue it, or " if resumable else "")
                         + "choose another --out")
    if not run_file.exists():
        raise UsageError(f"{out} holds results but no {RUN_FILE}: cannot resume it")
    try:
        previous = config_of(json.loads(run_file.read_text())["config"])
    except (ValueError, KeyError, TypeError) as err:
        raise UsageError(f"{run_file} is not a run description ({err})") from None
    diff = previous.differences(config)
    if diff:
        raise UsageError(f"{out} was run with other settings ({', '.join(diff)}): "
                         "resume with the same ones, or choose another --out")


def prepare_run(config: TrialConfig, out: Path, resume: bool) -> list[int]:
    """Checks the run folder, keeps the finished episodes of an earlier run (when resuming) and
    returns the indices still to run."""
    check_run_dir(config, out, resume)
    _make_dir(out)
    run_file = out / RUN_FILE
    episodes = {}
    for rec in read_jsonl(out / EPISODES_FILE):
        episodes.setdefault(rec["episode"], rec)
    done = set(episodes)  # all kept, even beyond a smaller --episodes: nothing is thrown away
    attempts = [a for a in read_jsonl(out / ATTEMPTS_FILE) if a["episode"] in done]
    # Rewrite both streams without the unfinished episodes' lines, atomically.
    write_text_atomic(out / ATTEMPTS_FILE, "".join(json.dumps(a, sort_keys=True) + "\n" for a in attempts))
    write_text_atomic(out / EPISODES_FILE, "".join(json.dumps(episodes[i], sort_keys=True) + "\n"
                                               for i in sorted(done)))
    planned = max([config.episodes] + [i + 1 for i in done])
    write_json(run_file, {"config": {**asdict(config), "episodes": planned}})
    return [i for i in range(config.episodes) if i not in done]


def config_of(recorded: dict) -> TrialConfig:
    """The configuration a run.json records; settings added since take the value the older
    runs ran with."""
    recorded = dict(recorded)
    recorded.setdefault("complete", False)  # before the completion of the masks: without it
    recorded.setdefault("cups", [LARGE])  # before the cup's inner lip: the outer one alone
    recorded.setdefault("faults", "none")  # before the faults: none
    recorded.setdefault("pipelined", False)  # before the pipelined look: one look at a time
    return TrialConfig(**recorded)


def load_run(out: Path) -> tuple[TrialConfig, list[dict], list[dict]]:
    config = config_of(json.loads((out / RUN_FILE).read_text())["config"])
    return config, read_jsonl(out / ATTEMPTS_FILE), read_jsonl(out / EPISODES_FILE)


def stopped(prog: str, out: Path | None, stop: KeyboardInterrupt) -> int:
    """Says in one line that a run was stopped (Ctrl-C, or SIGTERM: `Terminated`) and how to go
    on with it; the exit status that goes with the signal."""
    terminated = isinstance(stop, Terminated)
    print(f"{prog}: " + ("stopped (SIGTERM)" if terminated else "interrupted") + (
        f"; the finished episodes are kept in {out}: the same command with --resume runs the "
        "others" if out is not None else ""), file=sys.stderr)
    return 143 if terminated else 130


def trial_parser(prog: str, doc: str, count: str = "--episodes", count_default: int = 100,
                 seed: int = REPORTING_SEED, workers: int = 1, perception: bool = True
                 ) -> Parser:
    """The command line of a command that makes trial runs (`picker.faults`, `picker.singles`,
    `picker.soak`): how many (`count`), --seed, --perception, --workers, --out, --resume and
    --json; the description is the second paragraph of the module's `doc`."""
    parser = Parser(prog=prog, description=doc.split("\n\n")[1])
    parser.add_argument(count, type=int, default=count_default)
    parser.add_argument("--seed", type=int, default=seed)
    if perception:
        parser.add_argument("--perception", default="oracle")
    parser.add_argument("--workers", type=int, default=workers)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--json", action="store_true")
    return parser


def run_command(parser: Parser, args, count: str, work: Callable[[], dict],
                text: Callable[[dict], str], passed: Callable[[dict], bool]) -> int:
    """Runs a trial command's `work` and prints its result (`text`, or JSON with --json): exit
    status 0 when it `passed`, 1 when not, 2 on bad input (one line), 130 or 143 when stopped
    (with the line that says how to resume)."""
    try:
        n = getattr(args, count.lstrip("-").replace("-", "_"))
        if n < 1:
            raise UsageError(f"{count} must be at least 1, got {n}")
        result = work()
    except KeyboardInterrupt as stop:
        return stopped(parser.prog, args.out, stop)
    except UsageError as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2) if args.json else text(result))
    return 0 if passed(result) else 1


def run_trials(config: TrialConfig, out: Path, episode_fn: EpisodeFn, workers: int = 1,
               resume: bool = False, on_attempt: Callable[[dict], None] | None = None,
               on_episode: Callable[[dict], None] | None = None, backend: str = "local",
               address: str | None = None) -> dict:
    """Runs the episodes still to run, streaming their records into `out`; returns the summary
    of every finished episode of the run (also in summary.json). `backend`: this machine's
    process pool ("local") or Ray ("ray", `picker.cluster`: a local Ray of `workers` CPUs, or
    the cluster at `address`)."""
    if workers < 1:
        raise UsageError(f"--workers must be at least 1, got {workers}")
    from picker.cluster import check_backend
    check_backend(backend, address)
    out = Path(out)
    with sigterm_as_interrupt(), _run_lock(out):
        return _run_locked(config, out, episode_fn, workers, resume, on_attempt, on_episode,
                           backend, address)


@contextlib.contextmanager
def _run_lock(out: Path) -> Iterator[None]:
    """The run folder, made and locked for one run at a time (UsageError when another holds
    it)."""
    _make_dir(out)
    try:
        with folder_lock(out):
            yield
    except FolderLocked as err:
        raise UsageError(str(err)) from None


def _make_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file, not a folder: choose a folder for the records")
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not os.access(out, os.W_OK):
            raise PermissionError(13, "Permission denied")
    except OSError as err:
        raise UsageError(f"--out {out} cannot be written ({err.strerror}): choose a folder you "
                         "can write to") from None


def _run_locked(config: TrialConfig, out: Path, episode_fn: EpisodeFn, workers: int,
                resume: bool, on_attempt: Callable[[dict], None] | None,
                on_episode: Callable[[dict], None] | None, backend: str = "local",
                address: str | None = None) -> dict:
    todo = prepare_run(config, out, resume)
    files = _RunFiles(out)

    def attempt(rec: dict) -> None:
        files.attempt(rec)
        if on_attempt:
            on_attempt(rec)

    def episode(rec: dict) -> None:
        files.episode(rec)
        write_json(out / SUMMARY_FILE, summarize(*load_run(out)))
        if on_episode:
            on_episode(rec)

    try:
        if backend == "ray" and todo:
            from picker.cluster import run_on_ray
            run_on_ray(config, episode_fn, todo, workers, attempt, episode, address)
        elif workers == 1 or len(todo) <= 1:
            for index in todo:
                episode(_run_one(config, index, episode_fn, attempt))
        else:
            _run_parallel(config, episode_fn, todo, min(workers, len(todo)), attempt, episode)
    finally:
        files.close()
    summary = summarize(*load_run(out))
    write_json(out / SUMMARY_FILE, summary)
    return summary


def _run_parallel(config: TrialConfig, episode_fn: EpisodeFn, todo: list[int], workers: int,
                  attempt: Callable[[dict], None], episode: Callable[[dict], None]) -> None:
    """The episodes `todo` run by `workers` processes (`_EpisodePool`), their records passed to
    `attempt` and `episode` as they come."""
    pool = _EpisodePool(config, episode_fn, todo, attempt, episode)
    try:
        pool.run(workers)
    finally:
        pool.close()


class _EpisodePool:
    """Each worker gets one episode at a time from the main process, which therefore always
    knows what a worker was doing: one that dies (a crash inside the simulator) has its episode
    recorded as an error and is replaced."""

    def __init__(self, config: TrialConfig, episode_fn: EpisodeFn, todo: list[int],
                 attempt: Callable[[dict], None], episode: Callable[[dict], None]):
        self.config, self.episode_fn = config, episode_fn
        self.attempt, self.episode = attempt, episode
        # no fork: the simulator and OpenMP threads do not survive it
        self.ctx = mp.get_context("spawn")
        self.results = self.ctx.Queue()
        self.slots: list[tuple] = []  # (process, its task queue)
        self.pending = list(reversed(todo))  # popped from the end: lowest index first
        self.assigned: dict[int, int] = {}  # slot -> episode index

    def run(self, workers: int) -> None:
        for slot in range(workers):
            self.slots.append(self.start(slot))
            self.assign(slot)
        while self.assigned:
            try:
                message = self.results.get(timeout=1.0)
            except queue.Empty:
                self.replace_the_dead()
                continue
            self.take(*message)

    def start(self, slot: int) -> tuple:
        tasks = self.ctx.Queue()
        p = self.ctx.Process(target=_worker, args=(slot, self.config, self.episode_fn, tasks,
                                                   self.results), daemon=True)
        p.start()
        return p, tasks

    def assign(self, slot: int) -> None:
        if self.pending:
            self.assigned[slot] = self.pending.pop()
            self.slots[slot][1].put(self.assigned[slot])

    def replace_the_dead(self) -> None:
        """A worker that died with an episode: the episode an error, a new worker in its slot."""
        for slot, (p, _) in enumerate(self.slots):
            if p.exitcode is None or slot not in self.assigned:
                continue
            index = self.assigned.pop(slot)
            self.episode({"episode": index, "seed": episode_seed(self.config.seed, index),
                          "status": "error",
                          "traceback": f"worker process died with exit code {p.exitcode}"})
            self.slots[slot] = self.start(slot)
            self.assign(slot)

    def take(self, kind: str, slot: int, index: int, payload: dict) -> None:
        """A worker's record: an attempt streamed, or its episode's end (then the next)."""
        if self.assigned.get(slot) != index:
            return  # a record of an episode already written off
        if kind == "attempt":
            self.attempt(payload)
        else:
            del self.assigned[slot]
            self.episode(payload)
            self.assign(slot)

    def close(self) -> None:
        """Stops the workers: at once when idle (the run is over); a worker still in an episode
        (the run was stopped) is given STOP_WAIT_S in all, then terminated: its episode is not
        recorded, and `--resume` runs it again."""
        for p, tasks in self.slots:
            tasks.put(None)
        deadline = time.monotonic() + STOP_WAIT_S
        for p, _ in self.slots:
            p.join(timeout=max(deadline - time.monotonic(), 0.0))
        for p, _ in self.slots:
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)


# -- the figures of a run ---------------------------------------------------------------------

def _mean(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _rate(num: int, den: int) -> float | None:
    return num / den if den else None


def waited_s(attempt: dict, key: str = "compute_cpu_s") -> float:
    """The compute (CPU time, or wall time with key "compute_s") of an attempt's look and plan
    that the arm waited for: all of it, or, for a look pipelined beside the last pick's motion
    (`TaskSpec.pipelined`), what outlasted that motion, and after a stale frame a whole look more
    (the one on the stale frame ran beside the motion; it is taken to have cost the same)."""
    compute = attempt.get(key, attempt.get("compute_s", 0.0))
    if "look_overlap_s" not in attempt:
        return compute
    return (max(compute - attempt["look_overlap_s"], 0.0)
            + (compute if attempt["look_stale"] else 0.0))


def summarize(config: TrialConfig, attempts: list[dict], episodes: list[dict]) -> dict:
    """The figures of a run from its records (every finished episode counts)."""
    summary = {
        "task": config.task, "perception": config.perception, "strategy": config.strategy,
        "faults": config.faults,
        "seed": config.seed, "seed_set": seed_set(config.seed), "cups": list(config.cups),
        "n_objects": config.n_objects, "target": config.target,
        **_outcome_figures(config, attempts, episodes),
        **_clearing_figures(config, episodes),
        **_action_figures(attempts, episodes),
        **_time_figures(attempts, episodes),
    }
    if config.task == "target":
        summary.update(_target_figures(episodes))
    summary["floors"] = floors(summary)
    return summary


def _outcome_figures(config: TrialConfig, attempts: list[dict], episodes: list[dict]) -> dict:
    """How the attempts ended, and how many episodes ran to their end."""
    n_att = len(attempts)
    outcomes = [a["outcome"] for a in attempts]
    successes = outcomes.count(Outcome.SUCCESS.value)
    completed = sum(1 for e in episodes if e.get("completed"))
    return {
        "episodes": len(episodes), "episodes_planned": config.episodes,
        "attempts": n_att, "successes": successes, "success_rate": _rate(successes, n_att),
        "failures": {o: outcomes.count(o) for o in FAILURES},
        "double_pick_rate": _rate(outcomes.count(Outcome.DOUBLE_PICK.value), n_att),
        "collisions": outcomes.count(Outcome.COLLISION.value),
        # successes whose object came to rest on the heap above the destination's rim
        "delivered_above_rim": sum(1 for a in attempts if a.get("above_rim")),
        "tote_swaps": sum(e.get("tote_swaps", 0) for e in episodes),
        "episodes_completed": completed, "completion_rate": _rate(completed, len(episodes)),
        "errors": sum(1 for e in episodes if e.get("status") == "error"),
        "episode_status": {s: sum(1 for e in episodes if e.get("status") == s)
                           for s in sorted({e.get("status") for e in episodes})},
    }


def _clearing_figures(config: TrialConfig, episodes: list[dict]) -> dict:
    """How much of the piles stayed in the source bin when the episodes ended: the share of the
    piles' objects that ended in a destination, and outside every container; the episodes that
    ended with the source bin empty, and why each of the others stopped."""
    n_objects = sum(e.get("n_objects", 0) for e in episodes)
    n_left = sum(e.get("left_in_source", 0) for e in episodes)
    n_cleared = sum(e.get("cleared", 0) for e in episodes)
    # objects that ended outside every container: dropped on the way, or brought along by a
    # double pick and fallen off it (old records without `ended_in` count none)
    n_lost = sum(1 for e in episodes for where in e.get("ended_in", []) if where is None)
    # a bin is cleared when its episode ends with nothing in it (an error is never a clear bin)
    bins_cleared = sum(1 for e in episodes if e.get("status") != "error"
                       and "left_in_source" in e and e["left_in_source"] == 0)
    # the episodes that did not do the task (for a target, those that did not box it), and
    # what they left in the source bin
    unfinished = [{"episode": e.get("episode"), "status": e.get("status"),
                   "left": e.get("left_objects", [])} for e in episodes
                  if e.get("status") == "error" or (
                      not e.get("target_boxed") if config.task == "target"
                      else e.get("left_in_source", 0) > 0)]
    return {
        "objects": n_objects, "objects_left": n_left, "left_rate": _rate(n_left, n_objects),
        "objects_cleared": n_cleared, "objects_cleared_rate": _rate(n_cleared, n_objects),
        "objects_lost": n_lost, "lost_rate": _rate(n_lost, n_objects),
        "bins_cleared": bins_cleared, "bins_cleared_rate": _rate(bins_cleared, len(episodes)),
        "unfinished": unfinished,
        "unfinished_by_status": dict(sorted(Counter(u["status"] for u in unfinished).items())),
    }


def _action_figures(attempts: list[dict], episodes: list[dict]) -> dict:
    """Pushes made when nothing could be sealed on (not attempts), and those that moved
    something; attempts planned on the wider cone of approaches, and their successes; where
    the suction points lay; candidates dropped because the arm's planner raised instead of
    answering None."""
    pushes = [p for e in episodes for p in e.get("pushes", [])]
    steep = [a for a in attempts if a.get("steep_cone")]
    return {
        "pushes": len(pushes), "pushes_moved": sum(1 for p in pushes if p.get("moved")),
        "pushed_out_of_bin": sum(len(p.get("left_source", [])) for p in pushes),
        # the suction points that lay on the aimed-at object's true visible mask
        "suction_on_object_rate": _rate(
            sum(1 for a in attempts if a.get("suction_on_object")),
            sum(1 for a in attempts if a.get("suction_on_object") is not None)),
        "steep_cone_attempts": len(steep), "steep_cone_successes": sum(
            1 for a in steep if a["outcome"] == Outcome.SUCCESS.value),
        "motion_plan_errors": sum(e.get("plan_errors", 0) for e in episodes),
    }


def _time_figures(attempts: list[dict], episodes: list[dict]) -> dict:
    """The cycle and picks per hour (compute as wall time, and as this process's CPU time,
    which on a shared machine leaves out the other programs' turns on the cores), the planning
    times, and where a cycle's time goes."""
    n_att = len(attempts)
    successes = sum(1 for a in attempts if a["outcome"] == Outcome.SUCCESS.value)
    push_s = sum(p.get("motion_s", 0.0) for e in episodes for p in e.get("pushes", []))
    cycle_s = push_s + sum(a.get("motion_s", 0.0) + waited_s(a, "compute_s") for a in attempts)
    cpu_cycle_s = push_s + sum(a.get("motion_s", 0.0) + waited_s(a) for a in attempts)
    plan_ms = [a.get("plan_ms") for a in attempts if a.get("plan_ms") is not None]
    return {
        "cycle_s": cycle_s,
        "picks_per_hour_cpu": (3600.0 * successes / cpu_cycle_s if cpu_cycle_s > 0 else None),
        "mean_plan_cpu_ms": _mean(a.get("plan_cpu_ms") for a in attempts),
        "mean_cycle_s": cycle_s / n_att if n_att else None,
        "picks_per_hour": 3600.0 * successes / cycle_s if cycle_s > 0 else None,
        "mean_plan_ms": _mean(plan_ms),
        "p95_plan_ms": float(np.percentile(plan_ms, 95)) if plan_ms else None,
        "mean_perception_ms": _mean(a.get("perception_ms") for a in attempts),
        # plan_ms = decide_ms (filters, graph, decision, suction points) + motion_plan_ms (IK,
        # trajectories and their collision checks, in the arm's planner)
        "mean_decide_ms": _mean(a.get("decide_ms") for a in attempts),
        "mean_motion_plan_ms": _mean(a.get("motion_plan_ms") for a in attempts),
        # per attempt: the arm's stages (simulated), its pushes, and the compute it waited for
        "mean_stage_s": _stage_means(attempts),
        **_bound_ratios(attempts),
        "mean_push_s": push_s / n_att if n_att else None,
        "mean_compute_cpu_s": _mean(a.get("compute_cpu_s", a.get("compute_s"))
                                    for a in attempts),
        # pipelined looks: the compute the arm waited for, and the looks made on a frame taken
        # as the arm left the view (fresh) or made again (stale)
        "mean_wait_cpu_s": _mean(waited_s(a) for a in attempts),
        "pipelined_looks": sum(1 for a in attempts if a.get("look_overlap_s", 0.0) > 0
                               and not a.get("look_stale")),
        "stale_looks": sum(1 for a in attempts if a.get("look_stale")),
    }


def _target_figures(episodes: list[dict]) -> dict:
    """The target task's episodes that boxed it, and the picks and obstacles on the way; both
    over the episodes that boxed the target, so that they compare."""
    boxed = [e for e in episodes if e.get("target_boxed")]
    return {
        "target_success_rate": _rate(len(boxed), len(episodes)),
        "mean_picks_to_target": _mean(e.get("picks_to_target") for e in boxed),
        "mean_min_obstacles": _mean(e.get("min_obstacles") for e in boxed),
        "mean_min_obstacles_all": _mean(e.get("min_obstacles") for e in episodes),
    }


# the stages of a pick in the order the arm runs them (`motion.executor`), then the way home
STAGES = ("approach", "descend", "seal", "lift", "transfer", "lower", "release", "retreat", "home")


DWELL_STAGES = ("seal", "release")  # the arm holds still: process time, not motion


def _bound_ratios(attempts: list[dict]) -> dict[str, float | None]:
    """The arm's moving time (its stages less the dwells) over the attempts that moved, and
    that time over the lower bounds through the same configurations at the arm's limits
    (`motion.bounds`): through them, and stopping at each."""
    moved = [a for a in attempts if a.get("bound_s")]
    moving = sum(t for a in moved for name, t in a["stage_s"].items()
                 if name not in DWELL_STAGES)
    through = sum(a["bound_s"]["through"] for a in moved)
    rest = sum(a["bound_s"]["rest_to_rest"] for a in moved)
    return {"mean_moving_s": moving / len(moved) if moved else None,
            "mean_bound_through_s": through / len(moved) if moved else None,
            "moving_over_bound_through": moving / through if through > 0 else None,
            "moving_over_bound_rest_to_rest": moving / rest if rest > 0 else None}


def _stage_means(attempts: list[dict]) -> dict[str, float]:
    """Each stage's simulated time summed over the attempts, per attempt (an attempt without
    the stage counts as 0 s of it), in the order the arm runs them (STAGES; others after)."""
    totals: dict[str, float] = {}
    for a in attempts:
        for name, t in a.get("stage_s", {}).items():
            totals[name] = totals.get(name, 0.0) + t
    order = sorted(totals, key=lambda k: STAGES.index(k) if k in STAGES else len(STAGES))
    return {name: totals[name] / len(attempts) for name in order}


def floors(s: dict) -> dict:
    """Each floor of the issue that applies to the run: its value, its bound and whether it
    holds (None while there is nothing to judge)."""
    def check(value, bound, at_least=True):
        met = None if value is None else (value >= bound if at_least else value <= bound)
        return {"value": value, "bound": bound, "met": met}

    p = s["perception"]
    # timing judged on CPU time: the wall clock of a shared machine moves with its load
    out = {"picks_per_hour_cpu": check(s["picks_per_hour_cpu"], FLOOR_PICKS_PER_HOUR[p]),
           "mean_plan_cpu_ms": check(s.get("mean_plan_cpu_ms"), FLOOR_PLAN_MS, at_least=False)}
    oracle = p == "oracle"
    if s["task"] == "random":
        out["success_rate"] = check(s["success_rate"], FLOOR_SUCCESS_RATE[p])
        out["attempts"] = check(s["attempts"], FLOOR_MIN_ATTEMPTS)
        out["double_pick_rate"] = check(s["double_pick_rate"], FLOOR_DOUBLE_PICK_RATE[p],
                                        at_least=False)
        out["objects_cleared_rate"] = check(s["objects_cleared_rate"], FLOOR_OBJECTS_CLEARED[p])
        out["bins_cleared_rate"] = check(s["bins_cleared_rate"], FLOOR_BINS_CLEARED[p])
        return out
    out["target_success_rate"] = check(s["target_success_rate"],
                                       FLOOR_TARGET_SUCCESS_RATE[s["perception"]])
    if oracle:
        bound = (None if s["mean_min_obstacles"] is None
                 else FLOOR_PICKS_TO_TARGET_FACTOR * (s["mean_min_obstacles"] + 1))
        out["mean_picks_to_target"] = (check(s["mean_picks_to_target"], bound, at_least=False)
                                       if bound is not None else
                                       {"value": None, "bound": None, "met": None})
    return out
