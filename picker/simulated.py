"""One episode of a trial run in the simulated cell: a fresh world, a seeded pile, the segmenter
and the arm the run asks for, and the task loop (`picker.episode.Episode`) on them. This is the
glue between the trial runner (`picker.trials`), the simulator and the planner; the loop itself
knows neither the runner nor the simulator's arm.
"""
from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from perception.oracle import OracleSegmenter
from perception.types import Segmenter
from picker.episode import run_task
from picker.plan import task_spec
from picker.trials import TrialConfig, UsageError, pile_pool, target_spec
from scenes.faults import Faults, FaultyView

ATTEMPTS_PER_OBJECT = 3  # an episode ends after this many attempts per object of its pile
FRAMES_OF_FIRST_EPISODES = 3  # decision frames kept: first attempt of these episodes, failures
FAULT_STREAM = 7  # the episode's faults draw from SeedSequence([episode seed, FAULT_STREAM])


@functools.lru_cache(maxsize=2)
def make_segmenter(name: str, checkpoint: str | None = None, complete: bool = False) -> Segmenter:
    """The segmenter of a perception name; one per process and checkpoint (a model loads once
    for all the episodes a worker runs); `complete`: the learned masks completed from the
    fitted object models. UsageError, in one line, when it cannot be made."""
    if name == "oracle":
        return OracleSegmenter()
    if name == "learned":
        try:
            from perception.segmenter import LearnedSegmenter
        except ImportError as err:
            raise UsageError(f"--perception learned needs perception.segmenter.LearnedSegmenter, "
                             f"which cannot be loaded ({err}); use --perception oracle") from None
        from perception.checkpoint import CheckpointError
        try:
            return LearnedSegmenter(checkpoint, complete=complete)
        except CheckpointError as err:
            raise UsageError(str(err)) from None
    raise UsageError(f"unknown perception {name!r}; valid: oracle, learned")


PILE_DRAWS = 3  # piles drawn for a target task before the target is reported missing


def run_episode(config: TrialConfig, index: int, seed: int, emit: Callable[[dict], None],
                gui: bool = False, redraw_missing_target: bool = True,
                max_attempts: int | None = None, video: Path | None = None,
                video_dir: Path | None = None, video_episodes: int = 0,
                gui_hold_s: float | None = None, dataset_dir: Path | None = None) -> dict:
    """One episode of a trial run: a fresh world, a pile from `seed`, the task loop. A target
    that fell out of the bin while the pile was dropped makes the pile be drawn again from the
    same generator (so the seed still fixes the episode), up to PILE_DRAWS piles; without
    `redraw_missing_target` (the demo, whose user chose the scene) it is reported at once.
    `max_attempts` cuts the episode short (the plan-time benchmark needs only the first).
    `video`: an .mp4 of the episode (`picker.video`); or, for the first `video_episodes`
    episodes of a run, `video_dir`/epNNNN.mp4. With the `gui`, each decision is drawn in the
    3D view, and the window stays open after the episode for `gui_hold_s` seconds (None: until
    it is closed). `dataset_dir`: every frame the loop acts on, with its exact masks, is saved
    there as pile `index` (`picker.dataset`)."""
    if video is None and video_dir is not None and index < video_episodes:
        video = Path(video_dir) / f"ep{index:04d}.mp4"
    from scenes.world import World  # the simulator loads only where an episode runs

    rng = np.random.default_rng(seed)
    target = target_spec(config.target) if config.target else None
    segmenter = make_segmenter(config.perception, config.checkpoint, config.complete)
    with World(gui=gui) as world:
        pile, draws = _draw_pile(world, rng, config, target, redraw_missing_target)
        record = {"objects": [o.spec.name for o in pile], "n_objects": len(pile),
                  "target": target.name if target else None, "pile_draws": draws}
        if target is not None and all(o.spec.id != target.id for o in pile):
            return {**record, "status": "target_not_in_scene", "completed": False,
                    "target_boxed": False, "attempts": 0,
                    "detail": f"{target.name} is not in the scene: it fell out of the source bin "
                              f"while the pile was dropped; try another --seed"}
        faults = Faults.parse(config.faults)
        arm, view = _faulty_cell(world, faults, seed)
        spec = task_spec(config.strategy, target.id if target else None, config.cups,
                         max_attempts=(ATTEMPTS_PER_OBJECT * len(pile) + 2
                                       if max_attempts is None else max_attempts),
                         keep_frames=index < FRAMES_OF_FIRST_EPISODES,
                         last_resort=config.last_resort, pipelined=config.pipelined)
        recording, frames, observers = _observers(world, video, gui, dataset_dir, index, seed)
        try:
            episode = run_task(view, segmenter, arm, spec, emit,
                               Observers(observers) if observers else None)
        finally:
            if recording is not None:
                recording.close()
        if frames is not None:
            frames.close()
        world.hold_gui(gui_hold_s)
        return {**record, **episode, **({"video": str(video)} if video is not None else {})}


def _draw_pile(world, rng: np.random.Generator, config: TrialConfig, target, redraw: bool
               ) -> tuple[list, int]:
    """The pile dropped into the source bin, drawn again (up to PILE_DRAWS times, with
    `redraw`) while the target is not in it; and the number of piles drawn."""
    draws = PILE_DRAWS if target is not None and redraw else 1
    for draw in range(draws):
        pile = world.spawn_pile(rng, config.n_objects,
                                object_ids=pile_pool(target, config.pool),
                                must_include=target.id if target else None)
        if target is None or any(o.spec.id == target.id for o in pile):
            break
    return pile, draw + 1


def _faulty_cell(world, faults: Faults, seed: int):
    """The arm, and what the planner sees through (the world's camera, or a faulty one),
    under `faults`: the objects' masses and friction scaled in the world, the vacuum's force
    in the arm's cup."""
    from picker.arm import PandaManipulator  # the simulator loads only where an episode runs
    if (faults.mass_scale, faults.friction_scale) != (1.0, 1.0):
        world.scale_dynamics(faults.mass_scale, faults.friction_scale)
    arm = PandaManipulator(world, suction=vacuum(faults))
    view = (FaultyView(world, faults, np.random.default_rng([seed, FAULT_STREAM]))
            if faults.camera else world)
    return arm, view


def _observers(world, video: Path | None, gui: bool, dataset_dir: Path | None, index: int,
               seed: int) -> tuple:
    """What watches the episode: its video, the decisions drawn in the GUI, the frames saved
    as a dataset; the video and the frames (to close), and all of them."""
    recording = None
    if video is not None:
        from picker.video import EpisodeVideo
        recording = EpisodeVideo(world, video)
    frames = None
    if dataset_dir is not None:
        from picker.dataset import FrameRecorder
        frames = FrameRecorder(dataset_dir, index, seed)
    observers = [o for o in (recording, ShowDecisions(world) if gui else None, frames) if o]
    return recording, frames, observers


class ShowDecisions:
    """Draws each decision into the world's GUI: the suction point, the approach, the object."""

    def __init__(self, world):
        self.world = world

    def planned(self, attempt: int, look, chosen, suction, reason: str) -> None:
        if suction is not None:
            name = chosen.name if chosen is not None else "?"
            self.world.show_decision(suction.position, suction.approach, f"{attempt}: {name}")

    def attempted(self, record: dict) -> None:
        pass


class Observers:
    """Several observers of the task loop, told in turn."""

    def __init__(self, observers: list):
        self.observers = observers

    def planned(self, *args) -> None:
        for o in self.observers:
            o.planned(*args)

    def attempted(self, record: dict) -> None:
        for o in self.observers:
            o.attempted(record)


def vacuum(faults: Faults):
    """The cup's settings in the world (`motion.suction.SuctionSettings`): its force and peel
    moment scaled by the fault, the planner keeping the settings it knows; None: the arm's own."""
    from motion.suction import SuctionSettings
    if faults.vacuum_scale == 1.0:
        return None  # the arm's own
    s = SuctionSettings()
    return replace(s, max_force_n=s.max_force_n * faults.vacuum_scale,
                   max_moment_nm=(None if s.max_moment_nm is None
                                  else s.max_moment_nm * faults.vacuum_scale))
