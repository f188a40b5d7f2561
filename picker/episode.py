"""The task loop: observe → segment → filter → occlusion graph → decide → suction point → motion →
outcome, until the bin is clear (random picking) or the target is in the box (target picking).

The planner's side of the loop sees only the camera's frame and the segmenter's instances. The
simulator's truth enters in two places, both outside the decision: the outcome of each attempt
(`picker.outcomes`) and the minimal number of obstacles of the target at the start, the yardstick
of the target task.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from perception.depth import prepare
from perception.types import Segmenter
from picker.extrinsics import FixedSurfaces, correction_size
from picker.filters import filter_instances
from picker.look import Look
from picker.occlusion import OcclusionGraph
from picker.outcomes import (SOURCE_BIN, AttemptFacts, Outcome, Verdict, above_rim, classify,
                             container_of, containers, match_instance, truth_obstacles)
from picker.push import Push, PushParams, plan_drag, plan_topple
from picker.report import pack_frame
from picker.strategies import (CARDBOARD_BOX, DESTINATION_BIN, Decision, decide, last_resort,
                               relations)
from picker.suction_point import BinGeometry, SuctionParams, SuctionPoint, project_point

MAX_PLANS = 6  # motion plans asked for in one decision before the attempt is unreachable
MAX_FAILURES_IN_A_ROW = 5  # an episode that fails this often in a row is stuck
# Suction quality below which a point is tried only after the decision's other candidates: a
# rough or partly filled surface under the cup, where seals mostly fail (docs/picker.md).
LOW_SEAL_QUALITY = 0.35
MAX_TRIES_PER_OBJECT = 2  # failed attempts on one object after which it is left alone
MAX_PUSHES = 6  # pushes and drags in one episode, made when nothing seen can be sealed on
TOTE_FULL_ABOVE_RIM_M = 0.03  # m; an object in a destination rising higher over its rim fills the tote
# A frame taken while the arm carried the last pick away shows the bin as it is now unless more
# than STALE_SHARE of its pixels moved by more than STALE_DEPTH_M since (an object settling):
# then the loop looks again, and waits for the whole look.
STALE_DEPTH_M = 0.01
STALE_SHARE = 0.002


@dataclass(frozen=True)
class PushResult:
    """The simulator's account of one executed push."""

    stopped_by: str  # "travel", "descent" (the way down was not free: no stroke), or "arm"
    pushed_m: float  # length of the stroke run
    moved: tuple[int, ...]  # instance ids of the objects the push moved
    motion_s: float


@dataclass(frozen=True)
class PickResult:
    """The simulator's account of one executed pick (read for the outcome only)."""

    sealed: int | None  # instance id of the object on the cup after switching it on
    held_after_lift: bool  # still on the cup after the lift out of the bin
    motion_s: float  # simulated duration of the arm's motion
    detail: str = ""
    error: str | None = None  # the arm's software failed mid-motion (the attempt is an error)
    # the descent stopped because a part of the arm other than the cup struck something (its
    # joint torques tell a real arm as much): the way down to this object is blocked higher up
    # than the suction point's obstacle check looks
    arm_struck: bool = False
    stage_s: dict[str, float] = field(default_factory=dict)  # simulated time of each stage
    # lower bounds on the motion's time through the same configurations at the arm's limits
    # ("through" them, and "rest_to_rest" stopping at each), for the cycle's distance to them
    bound_s: dict[str, float] = field(default_factory=dict)
    # when the arm was asked to tell when it left the camera's view (`Manipulator.execute`):
    # the motion time after it did; None when it was not asked, or never left it
    after_clear_s: float | None = None


class Manipulator(Protocol):
    """What the loop needs of the arm: a plan (IK and trajectories, no simulation) for a suction
    point and a destination, None when there is none; and its execution in the world. The plan
    is told the detected object's label, so that it can carry a heavy object gently, and the
    height of the pile's highest point seen, so that it can pass low over the pile."""

    def plan(self, suction: SuctionPoint, destination: str, label: int | None = None,
             pile_top_z: float | None = None) -> Any | None:
        ...

    def execute(self, plan: Any) -> PickResult:
        ...

    # Optional: `execute(plan, when_clear)` calls `when_clear()` once, mid-motion, when the arm
    # and what it carries have left the camera's view of the bin, and gives the motion time
    # after that in the result's `after_clear_s`; the loop then looks at the bin while the arm
    # is still moving (`TaskSpec.pipelined`).
    # Optional: `push(stroke: Push) -> PushResult | None` plans and runs a push (None when it
    # cannot be planned). An arm without it never pushes.


@dataclass(frozen=True)
class TaskSpec:
    strategy: str = "support"
    target_label: int | None = None  # None: random picking (clear the bin)
    max_attempts: int = 30
    max_failures_in_a_row: int = MAX_FAILURES_IN_A_ROW
    keep_frames: bool = False  # keep the first decision frame (failures are always kept)
    # Exchange a destination's tote once objects heap above its rim: its objects leave the cell
    # (as on a conveyor), counted as delivered. The cell's destination bin holds fewer objects
    # than a pile has; without this, later objects would spill over its walls.
    swap_full_totes: bool = True
    # Look at the bin while the arm carries the last pick away, from a frame taken once the arm
    # has left the camera's view, so that the arm waits only for the compute that outlasts the
    # rest of its motion (with an arm whose `execute` takes `when_clear`; `Manipulator`).
    pipelined: bool = False
    # When no fully visible object can be picked or pushed over, random picking lifts an object
    # from under them (`last_resort_picking`) rather than give the bin up: fewer objects left
    # behind, more double picks: off by default, as with the oracle they go over its floor of 1%.
    last_resort: bool = False
    suction: SuctionParams = field(default_factory=SuctionParams)
    # When nothing can be sealed on with `suction`, the decision is tried again with this
    # (a wider cone of approaches for steep surfaces); None: not tried.
    steep_suction: SuctionParams | None = None
    max_pushes: int = MAX_PUSHES
    push: PushParams = field(default_factory=PushParams)
    # The cup's inner lip, tried on an object where the outer one cannot seal (a face narrower
    # than the cup); None: the outer lip only.
    inner_suction: SuctionParams | None = None
    # Check the camera's pose against the cell's fixed surfaces on every frame, and correct it
    # when they show it off (`picker.extrinsics`); a calibrated camera is used as it is.
    check_extrinsics: bool = True

    def inner_of(self, params: SuctionParams) -> SuctionParams | None:
        """The inner lip's search for the cone of `params` (the usual one only)."""
        return self.inner_suction if params is self.suction else None

    def lip_params(self, params: SuctionParams, cup: str) -> SuctionParams:
        """`params`, or the inner lip's search when the suction point is the inner lip's."""
        inner = self.inner_of(params)
        return inner if inner is not None and cup == inner.cup else params


@dataclass
class _Choice:
    index: int | None = None  # instance picked (None: nothing planned)
    suction: SuctionPoint | None = None
    plan: Any = None
    tried: int = 0  # motion plans asked for
    considered: int = 0  # candidates worth a plan
    motion_plan_s: float = 0.0  # wall time spent in the arm's planner
    decision: Decision | None = None  # the decision acted on (a fallback, maybe)
    unplannable: list[int] = field(default_factory=list)  # candidates the arm could not plan


def choose(decision: Decision, suction_of: Callable[[int], SuctionPoint | None], arm: Manipulator,
           max_plans: int = MAX_PLANS,
           variants: Callable[[int, SuctionPoint], list[np.ndarray]] = (
               lambda i, sp: [sp.approach]),
           elsewhere: Callable[[int, SuctionPoint], SuctionPoint | None] | None = None,
           label_of: Callable[[int], int | None] = lambda i: None,
           pile_top_z: float | None = None) -> _Choice:
    """The first candidate, in the decision's order, whose suction point can seal and that the
    arm can plan along one of its `variants(i, point)` of approach (at most `max_plans` plans).
    A candidate whose suction point the planner expects not to seal (quality 0: too oblique,
    something in the cup's way, the lip over an edge) is never tried. When the arm can plan no
    approach at a candidate's point, `elsewhere(i, point)` may offer one more point on the same
    object, away from it (a wall or the arm's own reach may be what is in the way there). A
    candidate whose point is unlikely to seal (quality below LOW_SEAL_QUALITY) waits until the
    decision's other candidates have been tried. `considered` of the result is 0 when no
    candidate was worth a plan: the loop then gives up rather than make an attempt it expects
    to fail. When nothing here can be planned, the decision's fallback is tried; `unplannable`
    lists the candidates asked for a plan in vain. `label_of(i)` and `pile_top_z` are told
    the arm with each plan."""
    chooser = _Chooser(decision, arm, max_plans, variants, elsewhere, label_of, pile_top_z)
    choice = chooser.run(suction_of)
    if choice.plan is not None:
        return choice
    fallback = decision.next()
    if fallback is not None:
        other = choose(fallback, suction_of, arm, max_plans, variants, elsewhere, label_of,
                       pile_top_z)
        other.tried += choice.tried
        other.considered += choice.considered
        other.motion_plan_s += choice.motion_plan_s
        other.unplannable[:0] = choice.unplannable
        if other.plan is not None or choice.considered == 0:
            return other
    choice.decision = decision
    return choice


@dataclass
class _Chooser:
    """One decision's candidates tried in turn (`choose`), the plans asked for counted in
    `choice`."""

    decision: Decision
    arm: Manipulator
    max_plans: int
    variants: Callable[[int, SuctionPoint], list[np.ndarray]]
    elsewhere: Callable[[int, SuctionPoint], SuctionPoint | None] | None
    label_of: Callable[[int], int | None]
    pile_top_z: float | None
    choice: _Choice = field(default_factory=_Choice)

    def run(self, suction_of: Callable[[int], SuctionPoint | None]) -> _Choice:
        """The choice, planned (`plan` set) or not: the candidates likely to seal first, in the
        decision's order, then those unlikely to."""
        unlikely: list[tuple[int, SuctionPoint]] = []
        for i in self.decision.ranked():
            if self.choice.index is None:
                self.choice.index = i  # named in the record when nothing can be planned
            sp = suction_of(i)
            if sp is None or sp.quality <= 0.0:
                continue
            if sp.quality < LOW_SEAL_QUALITY:
                unlikely.append((i, sp))
                continue
            if self.plan_candidate(i, sp):
                return self.choice
        for i, sp in unlikely:
            if self.plan_candidate(i, sp):
                break
        return self.choice

    def plan_candidate(self, i: int, sp: SuctionPoint) -> bool:
        """Whether candidate i was planned, at its point or at one elsewhere on it."""
        choice = self.choice
        choice.considered += 1
        asked = choice.tried
        if self.plan_at(i, sp):
            return True
        if self.elsewhere is not None and choice.tried < self.max_plans:
            other = self.elsewhere(i, sp)
            if other is not None and other.quality > 0.0 and self.plan_at(i, other):
                return True
        if choice.tried > asked:  # not merely past MAX_PLANS
            choice.unplannable.append(i)
        return False

    def plan_at(self, i: int, sp: SuctionPoint) -> bool:
        """Whether the arm planned a pick at `sp` along one of its variants of approach."""
        choice = self.choice
        for approach in self.variants(i, sp):
            if choice.tried >= self.max_plans:
                return False
            option = sp if approach is sp.approach else replace(sp, approach=approach)
            choice.tried += 1
            t0 = time.perf_counter()
            plan = self.arm.plan(option, self.decision.destination, label=self.label_of(i),
                                 pile_top_z=self.pile_top_z)
            choice.motion_plan_s += time.perf_counter() - t0
            if plan is not None:
                choice.index, choice.suction, choice.plan = i, option, plan
                choice.decision = self.decision
                return True
        return False


def same_bin(early: np.ndarray, now: np.ndarray, tolerance_m: float = STALE_DEPTH_M,
             share: float = STALE_SHARE) -> bool:
    """Whether two depth images of the bin show it the same: at most `share` of the pixels
    valid in both differ by more than `tolerance_m`."""
    valid = (early > 0) & (now > 0) & np.isfinite(early) & np.isfinite(now)
    moved = np.abs(np.where(valid, early - now, 0.0)) > tolerance_m
    return bool(moved.sum() <= share * max(int(valid.sum()), 1))


def look_at(obs, detected: list, spec: TaskSpec, bin_geometry: BinGeometry,
            unsealed_at: Mapping[int, np.ndarray] | None = None) -> Look | None:
    """The planner's look at a frame (`Look`) from what the segmenter detected in it: the
    instances the filters keep (and the target, always) and the strategy's relations among
    them; None when none is kept."""
    keep = filter_instances(detected, obs.depth, obs.K, obs.cam_pose, bin_geometry,
                            keep_label=spec.target_label)
    instances = [detected[i] for i in keep]
    if not instances:
        return None
    graph = relations(spec.strategy, instances, obs.depth, obs.K, obs.cam_pose)
    return Look(obs, detected, instances, graph, spec, bin_geometry,
                {} if unsealed_at is None else unsealed_at)


def choose_on(look: Look, decision: Decision, arm: Manipulator) -> tuple[_Choice, bool]:
    """The decision's first candidate `arm` can plan, on the usual cone of approaches or, when
    nothing can be sealed on there, on the wider one; and whether it is on the wider one."""
    spec = look.spec
    choice = choose(decision, look.suction_of, arm, variants=look.variants(spec.suction),
                    elsewhere=look.elsewhere, label_of=look.label_of, pile_top_z=look.pile_top_z)
    if choice.considered == 0 and look.steep_suction_of is not None:
        # Nothing can be sealed on within the usual cone of approaches: the objects left lean
        # steeply. The same decision, with the tool tilted further, is taken when the arm can
        # plan it; if not, this stays a frame with nothing to pick.
        steep = spec.steep_suction
        tilted = choose(decision, look.steep_suction_of, arm, variants=look.variants(steep),
                        elsewhere=lambda i, sp: look.elsewhere(i, sp, steep),
                        label_of=look.label_of, pile_top_z=look.pile_top_z)
        if tilted.plan is not None:
            return tilted, True
    return choice, False


def _demote(decision: Decision, failures: Callable[[int], int]) -> Decision:
    """The decision (and its fallbacks) with candidates that failed before put after all its
    other candidates (the further ones included), fewest failures first, and those that failed
    MAX_TRIES_PER_OBJECT times left out; what was deferred stays deferred."""
    def failed(indices) -> list[int]:
        return [i for i in indices if 0 < failures(i) < MAX_TRIES_PER_OBJECT]

    def rest() -> tuple[int, ...]:
        further = decision.more() if decision.more is not None else ()
        return tuple([i for i in further if failures(i) == 0]
                     + sorted(failed((*decision.candidates, *further)), key=failures))

    fresh = tuple(i for i in decision.candidates if failures(i) == 0)
    deferred = decision.more is not None or failed(decision.candidates)
    fallback = None if decision.fallback is None else (
        lambda: _demote(decision.next(), failures))
    return replace(decision, candidates=fresh, more=rest if deferred else None, fallback=fallback)


APPROACH_DRAWN_M = 0.06  # how far back along the approach a decision frame draws the cup's way


def seen_approach(sp: SuctionPoint | None, obs) -> tuple | None:
    """The suction point's pixel and that of a point back along its approach, for the frame."""
    if sp is None:
        return None
    back = project_point(sp.position - APPROACH_DRAWN_M * np.asarray(sp.approach), obs.K,
                         obs.cam_pose)
    return None if back is None else (tuple(sp.pixel), back[0])


def _vec(v) -> list[float] | None:
    return None if v is None else [round(float(x), 5) for x in v]


class Observer(Protocol):
    """Told of each attempt as it is made (a video's captions, say): `planned` before the arm
    moves, `attempted` with its record after."""

    def planned(self, attempt: int, look: "Look", chosen, suction: SuctionPoint | None,
                reason: str) -> None:
        ...

    def attempted(self, record: dict) -> None:
        ...


def run_task(world, segmenter: Segmenter, arm: Manipulator, spec: TaskSpec,
             emit: Callable[[dict], None], observer: Observer | None = None) -> dict:
    """Runs one episode on the world's current pile; streams one record per attempt to `emit` and
    returns the episode's record."""
    return Episode(world, segmenter, arm, spec, emit, observer).run()


@dataclass
class _Plan:
    """What an attempt acts on: the decision, the candidate chosen and planned, and the clock
    readings of the look (wall, CPU: before and after the segmenter, after the planning)."""

    decision: Decision
    choice: _Choice
    steep_cone: bool  # planned on the wider cone, as nothing else could be
    clock: tuple[float, ...]  # t0, c0, t1, c1, t2, c2


class Episode:
    """One episode of the task loop on the world's current pile, until the bin is clear (random
    picking), the target is in the box (target picking), or the loop stops. Each pass looks,
    decides, and then acts (an attempt, streamed to `emit`) or pushes; what it keeps between
    passes is the episode's state below. The simulator's truth is read only to judge an
    attempt's outcome and for the records, never by the decision."""

    def __init__(self, world, segmenter: Segmenter, arm: Manipulator, spec: TaskSpec,
                 emit: Callable[[dict], None], observer: Observer | None = None):
        self.world, self.segmenter, self.arm, self.spec, self.emit = (world, segmenter, arm,
                                                                      spec, emit)
        self.observer = observer
        self.bin_geo = BinGeometry.from_container(world.layout.source_bin)
        self.fixed = FixedSurfaces.of(world.layout) if spec.check_extrinsics else None
        self.target = spec.target_label
        self.pile_ids = [o.instance_id for o in world.objects]
        self.target_id = next((o.instance_id for o in world.objects
                               if o.spec.id == self.target), None)
        self.record: dict = {"n_objects": len(self.pile_ids),
                             "objects": [o.spec.name for o in world.objects],
                             "target_instance": self.target_id}
        self.successes = self.failures_in_a_row = self.n_attempts = self.looks = self.swaps = 0
        self.picks_to_target: int | None = None
        self.status = "max_attempts"
        self.failed: dict[int, int] = {}  # label -> failed attempts on it in this episode
        self.retried: set[int] = set()  # labels given one more try after being left alone
        # label -> successes and pushes made when it was left alone for being out of the arm's
        # way (the arm struck something on the way down, or could not plan it)
        self.blocked_at: dict[int, int] = {}
        # label -> where the cup last touched it without sealing (world, m): the lip met an
        # edge or a gap there, and would again; a retry goes elsewhere on the object when it can
        self.unsealed_at: dict[int, np.ndarray] = {}
        self.delivered: dict[int, str] = {}  # objects taken away with a full tote -> container
        self.pushes: list[dict] = []  # the pushes made, in order
        self.pushed: dict[int, list[tuple[str, bool]]] = {}  # label -> (kind, moved it) made
        self.push = getattr(arm, "push", None) if spec.max_pushes > 0 else None
        # pipelined: the frame taken as the arm left the view, and the motion time after it
        self.early: tuple[Any, float] | None = None
        self.overlap: tuple[float, bool] = (0.0, False)  # the look's (overlap_s, stale)

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> dict:
        while self.n_attempts < self.spec.max_attempts:
            look = self.look()
            if look is None:
                break
            planned = self.plan(look)
            if planned.choice.considered == 0:
                planned = self.nothing_to_seal(look, planned)
                if planned is None:
                    continue  # pushed, or one more try for what was left alone: look again
                if planned.choice.considered == 0:
                    self.status = "nothing_pickable"
                    break
            if self.act(look, planned):
                break
        return self.finish()

    def where(self) -> dict[int, str | None]:
        """The container of every object of the pile (the truth, for outcomes and records)."""
        return {**self.delivered, **containers(self.world)}

    # -- look ----------------------------------------------------------------------------------
    def look(self) -> Look | None:
        """A frame, segmented and filtered; None (and the status said) when nothing is left."""
        obs = self.fresh_frame()
        self.looks += 1
        if self.looks == 1:
            # how buried each object of the pile was when the episode began (the truth; None:
            # out of the camera's view), for the report's objects cleared by burial
            start = {t.instance_id: round(t.occluded_ratio, 4) for t in obs.truth}
            self.record["start_occluded"] = [start.get(i) for i in self.pile_ids]
        if self.looks == 1 and self.target is not None:
            self.record["min_obstacles"] = len(truth_obstacles(obs.truth, self.target_id))
            t = next((t for t in obs.truth if t.instance_id == self.target_id), None)
            self.record["target_start_occluded_ratio"] = None if t is None else t.occluded_ratio
        # Wall time, and the process's CPU time beside it: on a shared machine the wall clock
        # also counts the other programs' turns on the cores.
        self._clock = (time.perf_counter(), time.process_time())
        obs.depth = prepare(obs.depth)  # a camera's holes and noise: none in the simulator's
        if self.fixed is not None:
            believed = obs.cam_pose
            obs.cam_pose = self.fixed.corrected(obs.depth, obs.K, believed)
            if obs.cam_pose is not believed and "camera_correction" not in self.record:
                # the first correction made: how far the pose was off (mm at the bin's
                # corners, degrees)
                self.record["camera_correction"] = correction_size(
                    obs.cam_pose @ np.linalg.inv(believed), self.fixed.corners)
        detected = self.segmenter.segment(obs)
        self._clock += (time.perf_counter(), time.process_time())
        look = look_at(obs, detected, self.spec, self.bin_geo, self.unsealed_at)
        if look is None:
            self.status = "bin_empty" if self.target is None else "target_not_found"
        return look

    def fresh_frame(self):
        """The frame to look at: the one taken while the arm carried the last pick away, when
        the bin has not changed since (its look's compute then overlaps the motion after it:
        `overlap`), or else one taken now."""
        now = self.world.observe()
        early, self.early = self.early, None
        if early is None:
            self.overlap = (0.0, False)
            return now
        fresh = same_bin(early[0].depth, now.depth)
        self.overlap = (early[1], not fresh)
        return early[0] if fresh else now

    # -- decide --------------------------------------------------------------------------------
    def failures_of(self, look: Look) -> Callable[[int], int]:
        return lambda i: self.failed.get(look.instances[i].label, 0)

    def plan(self, look: Look) -> _Plan:
        """The strategy's decision on the look, what failed before put after the rest, and its
        first candidate the arm can plan."""
        decision = decide(self.spec.strategy, look.instances, look.graph, self.target,
                          look.quality, look.raised)
        if self.failed:
            # An object that failed before goes after the others of the same decision, so that
            # the loop tries something else instead of repeating itself; one that failed
            # MAX_TRIES_PER_OBJECT times is not tried again.
            decision = _demote(decision, self.failures_of(look))
        self._random_task = self.target is None or decision.reason == "target_not_detected"
        return self.planned(look, decision)

    def planned(self, look: Look, decision: Decision) -> _Plan:
        """The decision's first candidate the arm can plan (`choose_on`)."""
        choice, steep_cone = choose_on(look, decision, self.arm)
        return _Plan(choice.decision or decision, choice, steep_cone,
                     self._clock + (time.perf_counter(), time.process_time()))

    def nothing_to_seal(self, look: Look, planned: _Plan) -> _Plan | None:
        """Nothing seen can be sealed on: no attempt is worth making. An object stood on edge
        or leaning may be pushed over onto a face the cup can seal on (None: look again).
        Random picking may then still lift an object from under what cannot be picked:
        support picking always (the least loaded), occlusion picking when the task allows it
        (`last_resort`). Before the bin is given up, what was left alone earlier gets one more
        try (None). Otherwise, the plan with nothing considered: the episode ends."""
        if self.push_over(look, planned.decision):
            return None
        last = (last_resort(self.spec.strategy, look.instances, look.graph,
                            self.spec.last_resort) if self._random_task else None)
        if last is not None:
            planned = self.planned(look, _demote(last, self.failures_of(look)))
        if planned.choice.considered == 0 and self.one_more_try(look):
            return None
        return planned

    def push_over(self, look: Look, decision: Decision) -> bool:
        """Push or drag an object over (`_push_over`); whether a stroke was made."""
        if self.push is None or len(self.pushes) >= self.spec.max_pushes:
            return False
        before = self.where()
        made = _push_over(self.push, decision, look.instances, look.graph, look.obs,
                          self.bin_geo, self.spec, self.pushed)
        if made is None:
            return False
        self.world.settle()
        after = self.where()  # the truth, for the record only: what the push put out of the bin
        made["left_source"] = sorted(i for i in self.pile_ids if before.get(i) == SOURCE_BIN
                                     and after.get(i) != SOURCE_BIN)
        self.pushes.append(made)
        return True

    def one_more_try(self, look: Look) -> bool:
        """What was left alone earlier (the arm struck something on the way down, or could not
        plan it) gets one more try when the bin has changed since, and what was in the way may
        have gone; whether anything does."""
        changes = self.successes + len(self.pushes)
        again = [inst.label for inst in look.instances if inst.label not in self.retried
                 and changes > self.blocked_at.get(inst.label, changes)]
        for label in again:
            self.failed[label] = MAX_TRIES_PER_OBJECT - 1
        self.retried.update(again)
        return bool(again)

    # -- act -----------------------------------------------------------------------------------
    def act(self, look: Look, planned: _Plan) -> bool:
        """One attempt: the plan executed (or recorded as unreachable), its outcome judged,
        remembered and streamed; whether the episode stops after it."""
        choice, decision = planned.choice, planned.decision
        before = self.where()
        chosen = look.instances[choice.index] if choice.index is not None else None
        intended = match_instance(chosen.visible, look.obs.truth) if chosen is not None else None
        if self.observer is not None:
            self.observer.planned(self.n_attempts, look, chosen, choice.suction, decision.reason)
        if choice.plan is None:
            result = None
            facts = AttemptFacts(destination=decision.destination, before=before, after=before,
                                 intended=intended, planned=False, target=self.target_id)
        else:
            result = self.execute(choice.plan)
            self.world.settle()
            facts = AttemptFacts(destination=decision.destination, before=before,
                                 after=self.where(), intended=intended,
                                 sealed=result.sealed, held_after_lift=result.held_after_lift,
                                 target=self.target_id)
        verdict = classify(facts)
        if result is not None and result.error:
            verdict = Verdict(Outcome.ERROR, result.error, verdict.left_source)
        self.remember(chosen, choice, result, verdict)
        record = self.attempt_record(look, planned, chosen, intended, result, verdict)
        self.emit(record)
        if self.observer is not None:
            self.observer.attempted(record)
        self.n_attempts += 1
        if self.spec.swap_full_totes:
            self.swaps += _swap_full_totes(self.world, self.delivered)
        return self.stops_after(look, choice, facts, verdict)

    def execute(self, plan) -> PickResult:
        """The arm runs the plan; pipelined, with a frame of the bin taken for the next look as
        soon as the arm has left the camera's view."""
        if not self.spec.pipelined:
            return self.arm.execute(plan)
        taken = []
        result = self.arm.execute(plan, when_clear=lambda: taken.append(self.world.observe()))
        if taken and result.after_clear_s is not None:
            self.early = (taken[0], result.after_clear_s)
        return result

    def remember(self, chosen, choice: _Choice, result: PickResult | None,
                 verdict: Verdict) -> None:
        """The counts, and what a failure teaches the next decisions about the object."""
        ok = verdict.outcome is Outcome.SUCCESS
        self.successes += ok
        self.failures_in_a_row = 0 if ok else self.failures_in_a_row + 1
        if ok or chosen is None:
            return
        self.failed[chosen.label] = self.failed.get(chosen.label, 0) + 1
        if result is not None and result.arm_struck:
            # Tried again, the arm mostly strikes again, elsewhere on the object too
            # (docs/picker.md): leave it alone rather than hit the same thing twice.
            self.failed[chosen.label] = MAX_TRIES_PER_OBJECT
            self.blocked_at[chosen.label] = self.successes + len(self.pushes)
        if result is not None and result.sealed is None and choice.suction is not None:
            self.unsealed_at[chosen.label] = choice.suction.position

    def attempt_record(self, look: Look, planned: _Plan, chosen, intended: int | None,
                       result: PickResult | None, verdict: Verdict) -> dict:
        """The attempt's record, as streamed to attempts.jsonl."""
        choice, decision, graph = planned.choice, planned.decision, look.graph
        t0, c0, t1, c1, t2, c2 = planned.clock
        attempt, world = self.n_attempts, self.world
        ok = verdict.outcome is Outcome.SUCCESS
        truth_of = {t.instance_id: t for t in look.obs.truth}
        sp = choice.suction
        rec = {
            "attempt": attempt,
            "object": chosen.name if chosen is not None else None,
            "label": chosen.label if chosen is not None else None,
            "instance_id": intended,
            "is_target": intended is not None and intended == self.target_id,
            "occluded_ratio": (round(graph.occluded_ratio(choice.index), 4)
                               if choice.index is not None else None),
            "true_occluded_ratio": (round(truth_of[intended].occluded_ratio, 4)
                                    if intended in truth_of else None),
            "reason": decision.reason, "destination": decision.destination,
            "n_instances": len(look.instances), "n_detected": len(look.detected),
            "n_fully_visible": len(graph.fully_visible()),
            "broken_edges": len(graph.broken_edges),
            "candidates_tried": choice.tried,
            "steep_cone": planned.steep_cone,
            "suction": None if sp is None else {
                "position": _vec(sp.position), "normal": _vec(sp.normal),
                "approach": _vec(sp.approach), "quality": round(sp.quality, 4),
                "pixel": list(sp.pixel), "cup": sp.cup},
            # the truth, for the record only: was the point on the aimed-at object's seen part?
            "suction_on_object": (bool(truth_of[intended].visible[tuple(sp.pixel)])
                                  if sp is not None and intended in truth_of else None),
            "outcome": verdict.outcome.value, "detail": verdict.detail,
            "left_source": list(verdict.left_source),
            "perception_ms": round(1e3 * (t1 - t0), 3),
            "plan_ms": round(1e3 * (t2 - t1), 3),
            "motion_plan_ms": round(1e3 * choice.motion_plan_s, 3),
            "decide_ms": round(1e3 * (t2 - t1 - choice.motion_plan_s), 3),
            "motion_s": round(result.motion_s, 4) if result is not None else 0.0,
            "stage_s": ({k: round(v, 4) for k, v in result.stage_s.items()}
                        if result is not None else {}),
            "bound_s": dict(result.bound_s) if result is not None else {},
            "compute_s": round(t2 - t0, 5),
            "plan_cpu_ms": round(1e3 * (c2 - c1), 3),
            "compute_cpu_s": round(c2 - c0, 5),
            # pipelined: the motion time the look could run beside, and whether its frame was
            # stale, so that the look was made again (`picker.trials.waited_s`)
            **({"look_overlap_s": round(self.overlap[0], 4), "look_stale": self.overlap[1]}
               if self.spec.pipelined else {}),
            "motion_detail": (result.detail if result is not None
                              else getattr(self.arm, "last_plan_error", "")),
            "placed_at": (_vec(world.object_pose(intended)[:3, 3])
                          if intended is not None and result is not None else None),
            "above_rim": bool(ok and above_rim(world, intended)),
        }
        if (self.spec.keep_frames and attempt == 0) or not ok:
            rec["frame"] = pack_frame(look.obs.rgb, look.instances, graph, choice.index,
                                      f"attempt {attempt}: {rec['object']} -> {rec['outcome']}",
                                      seen_approach(sp, look.obs))
        return rec

    def stops_after(self, look: Look, choice: _Choice, facts: AttemptFacts,
                    verdict: Verdict) -> bool:
        """Whether the episode ends after this attempt (the status said)."""
        after = facts.after
        if self.target_id is not None:
            if after.get(self.target_id) == CARDBOARD_BOX:
                self.picks_to_target = self.n_attempts
                self.status = "completed"
                return True
            if after.get(self.target_id) != SOURCE_BIN:
                self.status = "target_lost"
                return True
        if verdict.outcome is Outcome.UNREACHABLE:
            # Nothing moved: the next look sees the same. The objects the arm could not plan
            # are left alone, so that it plans the others, which the decision's MAX_PLANS may
            # not have reached; with none left to plan, give up.
            if not choice.unplannable:
                self.status = "unreachable"
                return True
            for i in choice.unplannable:
                self.failed[look.instances[i].label] = MAX_TRIES_PER_OBJECT
                self.blocked_at[look.instances[i].label] = self.successes + len(self.pushes)
        if self.failures_in_a_row >= self.spec.max_failures_in_a_row:
            self.status = "stuck"
            return True
        return False

    # -- stop ----------------------------------------------------------------------------------
    def finish(self) -> dict:
        """The episode's record: how it ended, and where the pile's objects are."""
        final, pile_ids = self.where(), self.pile_ids
        if self.target is None:
            completed = all(final.get(i) == DESTINATION_BIN for i in pile_ids)
        else:
            completed = final.get(self.target_id) == CARDBOARD_BOX
        status = self.status
        if status == "bin_empty":
            status = "completed" if completed else "incomplete"
        record = self.record
        record.update(status=status, completed=completed, attempts=self.n_attempts,
                      successes=self.successes,
                      target_boxed=self.target is not None and completed,
                      picks_to_target=self.picks_to_target,
                      left_in_source=sum(1 for i in pile_ids if final.get(i) == SOURCE_BIN),
                      # objects that ended in a destination (the box included)
                      cleared=sum(1 for i in pile_ids
                                  if final.get(i) in (DESTINATION_BIN, CARDBOARD_BOX)),
                      left_objects=[name for i, name in zip(pile_ids, record["objects"])
                                    if final.get(i) == SOURCE_BIN],
                      ended_in=[final.get(i) for i in pile_ids],  # container, or None: out
                      plan_errors=getattr(self.arm, "plan_errors", 0), tote_swaps=self.swaps,
                      pushes=self.pushes)
        return record


def _push_over(push: Callable[[Push], "PushResult | None"], decision: Decision,
               instances: list, graph: OcclusionGraph, obs, bin_geo: BinGeometry,
               spec: TaskSpec, pushed: dict[int, list[tuple[str, bool]]]) -> dict | None:
    """Push over the first object that may topple: the decision's candidates in its order,
    then the other objects nothing seen lies on, by score. An object gets pushes while they
    can be planned and made (`_may_make`: one, and one more if that one moved it), then drags
    the same way, for where a wall leaves a push no room or pushes left it standing. The
    record of what was made, or None when no stroke could be planned."""
    ranked = list(dict.fromkeys(decision.ranked()))
    rest = sorted((i for i in range(len(instances)) if i not in ranked and not graph.occluders(i)),
                  key=lambda i: (-instances[i].score, i))
    for i in ranked + rest:
        inst = instances[i]
        made = pushed.setdefault(inst.label, [])
        strokes = [s for plan in (plan_topple, plan_drag)
                   for s in plan(inst.visible, obs.depth, obs.K, obs.cam_pose, bin_geo, spec.push)
                   if _may_make(s.kind, made)]
        for stroke in strokes:
            result = push(stroke)
            if result is None:
                continue
            instance_id = match_instance(inst.visible, obs.truth)
            made.append((stroke.kind, instance_id in result.moved))
            return {"object": inst.name, "label": inst.label, "kind": stroke.kind,
                    "instance_id": instance_id,
                    "start": _vec(stroke.start), "direction": _vec(stroke.direction),
                    "height_m": round(stroke.height_m, 4), "stopped_by": result.stopped_by,
                    "pushed_m": round(result.pushed_m, 4), "moved": list(result.moved),
                    "motion_s": round(result.motion_s, 4)}
    return None


def _may_make(kind: str, made: list[tuple[str, bool]]) -> bool:
    """Whether a stroke of `kind` may be made at an object, given the (kind, moved it) of those
    made at it this episode: the first of its kind, or a second after one that moved it."""
    mine = [moved for k, moved in made if k == kind]
    return not mine or (len(mine) == 1 and mine[0])


def _swap_full_totes(world, delivered: dict[int, str]) -> int:
    """Takes away the contents of every destination that is full (they are recorded in
    `delivered`); returns how many totes were exchanged. A tote is full when an object rests on
    a heap above its rim, or rises more than TOTE_FULL_ABOVE_RIM_M over it: an object dropped
    from the transfer height onto such a heap bounces out of the tote."""
    swapped = 0
    for box in world.layout.containers:
        if box.name == SOURCE_BIN:
            continue
        inside = [o.instance_id for o in world.objects
                  if container_of(world, o.instance_id) == box.name]
        if any(above_rim(world, i) or world.top_z(i) > box.rim_z + TOTE_FULL_ABOVE_RIM_M
               for i in inside):
            for i in inside:
                delivered[i] = box.name
                world.remove(i)
            swapped += 1
    return swapped
