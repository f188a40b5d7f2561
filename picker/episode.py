"""The task loop: observe → segment → filter → occlusion graph → decide → suction point → motion →
outcome, until the bin is clear (random picking) or the target is in the box (target picking).

The planner's side of the loop sees only the camera's frame and the segmenter's instances. The
simulator's truth enters in two places, both outside the decision: the outcome of each attempt
(`picker.outcomes`) and the minimal number of obstacles of the target at the start, the yardstick
of the target task.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Protocol

import numpy as np

from perception.oracle import OracleSegmenter
from perception.types import Segmenter
from picker.contacts import rises_above
from picker.filters import filter_instances
from picker.occlusion import OcclusionGraph
from picker.outcomes import (SOURCE_BIN, AttemptFacts, Outcome, Verdict, above_rim, classify,
                             container_of, containers, match_instance, truth_obstacles)
from picker.push import Push, PushParams, plan_drag, plan_topple
from picker.report import pack_frame
from picker.strategies import (CARDBOARD_BOX, DESTINATION_BIN, Decision, decide, last_resort,
                               relations)
from picker.suction_point import (BinGeometry, SuctionParams, SuctionPoint, approach_variants,
                                  find_suction_point, first_touch_seals, project_point,
                                  surface_mask)
from picker.trials import TrialConfig, UsageError, pile_pool, target_spec
from scenes.catalog import by_id

MAX_PLANS = 6  # motion plans asked for in one decision before the attempt is unreachable
ELSEWHERE_RADIUS_M = 0.04  # a second suction point on an object lies at least this far from a
# first one the arm could not plan at, or from where the cup last failed to seal on it
MAX_FAILURES_IN_A_ROW = 5  # an episode that fails this often in a row is stuck
# Suction quality below which a point is tried only after the decision's other candidates: a
# rough or partly filled surface under the cup. In learned random picking (8 runs of 30 piles,
# before this rule) the cup failed to seal at 7 of 14 such points, and at 8 of 1,492 others.
LOW_SEAL_QUALITY = 0.35
MAX_TRIES_PER_OBJECT = 2  # failed attempts on one object after which it is left alone
MAX_PUSHES = 6  # pushes and drags in one episode, made when nothing seen can be sealed on
ATTEMPTS_PER_OBJECT = 3  # an episode ends after this many attempts per object of its pile
FRAMES_OF_FIRST_EPISODES = 3  # decision frames kept: first attempt of these episodes, failures
TOTE_FULL_ABOVE_RIM_M = 0.03  # m; an object in a destination rising higher over its rim fills the tote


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


class Arm(Protocol):
    """What the loop needs of the arm: a plan (IK and trajectories, no simulation) for a suction
    point and a destination, None when there is none; and its execution in the world. The plan
    is told the detected object's label, so that it can carry a heavy object gently."""

    def plan(self, suction: SuctionPoint, destination: str, label: int | None = None
             ) -> Any | None:
        ...

    def execute(self, plan: Any) -> PickResult:
        ...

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


def choose(decision: Decision, suction_of: Callable[[int], SuctionPoint | None], arm: Arm,
           max_plans: int = MAX_PLANS,
           variants: Callable[[int, SuctionPoint], list[np.ndarray]] = (
               lambda i, sp: [sp.approach]),
           elsewhere: Callable[[int, SuctionPoint], SuctionPoint | None] | None = None,
           label_of: Callable[[int], int | None] = lambda i: None) -> _Choice:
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
    lists the candidates asked for a plan in vain. `label_of(i)` is told the arm with each
    plan."""
    choice = _Choice()

    def plan_at(i: int, sp: SuctionPoint) -> bool:
        for approach in variants(i, sp):
            if choice.tried >= max_plans:
                return False
            option = sp if approach is sp.approach else replace(sp, approach=approach)
            choice.tried += 1
            t0 = time.perf_counter()
            plan = arm.plan(option, decision.destination, label=label_of(i))
            choice.motion_plan_s += time.perf_counter() - t0
            if plan is not None:
                choice.index, choice.suction, choice.plan = i, option, plan
                choice.decision = decision
                return True
        return False

    def plan_candidate(i: int, sp: SuctionPoint) -> bool:
        choice.considered += 1
        asked = choice.tried
        if plan_at(i, sp):
            return True
        if elsewhere is not None and choice.tried < max_plans:
            other = elsewhere(i, sp)
            if other is not None and other.quality > 0.0 and plan_at(i, other):
                return True
        if choice.tried > asked:  # not merely past MAX_PLANS
            choice.unplannable.append(i)
        return False

    unlikely: list[tuple[int, SuctionPoint]] = []
    for i in decision.ranked():
        if choice.index is None:
            choice.index = i  # named in the record when nothing can be planned
        sp = suction_of(i)
        if sp is None or sp.quality <= 0.0:
            continue
        if sp.quality < LOW_SEAL_QUALITY:
            unlikely.append((i, sp))
            continue
        if plan_candidate(i, sp):
            return choice
    for i, sp in unlikely:
        if plan_candidate(i, sp):
            return choice
    fallback = decision.next()
    if fallback is not None:
        other = choose(fallback, suction_of, arm, max_plans, variants, elsewhere, label_of)
        other.tried += choice.tried
        other.considered += choice.considered
        other.motion_plan_s += choice.motion_plan_s
        other.unplannable[:0] = choice.unplannable
        if other.plan is not None or choice.considered == 0:
            return other
    choice.decision = decision
    return choice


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


def _vec(v) -> list[float] | None:
    return None if v is None else [round(float(x), 5) for x in v]


def run_task(world, segmenter: Segmenter, arm: Arm, spec: TaskSpec,
             emit: Callable[[dict], None]) -> dict:
    """Runs one episode on the world's current pile; streams one record per attempt to `emit` and
    returns the episode's record."""
    bin_geo = BinGeometry.from_container(world.layout.source_bin)
    target = spec.target_label
    pile_ids = [o.instance_id for o in world.objects]
    target_id = next((o.instance_id for o in world.objects if o.spec.id == target), None)
    record: dict = {"n_objects": len(pile_ids), "objects": [o.spec.name for o in world.objects],
                    "target_instance": target_id}
    successes, failures_in_a_row, picks_to_target, n_attempts = 0, 0, None, 0
    failed: dict[int, int] = {}  # label -> failed attempts on it in this episode
    retried: set[int] = set()  # labels given one more try after being left alone
    # label -> successes and pushes made when it was left alone for being out of the arm's
    # way (the arm struck something on the way down, or could not plan it)
    blocked_at: dict[int, int] = {}
    # label -> where the cup last touched it without sealing (world, m): the lip met an edge or
    # a gap there, and would again; a retry goes elsewhere on the object when it can
    unsealed_at: dict[int, np.ndarray] = {}
    delivered: dict[int, str] = {}  # objects taken away with a full tote -> their container
    swaps = 0

    def where() -> dict[int, str | None]:
        return {**delivered, **containers(world)}

    pushes: list[dict] = []  # the pushes made, in order
    pushed: dict[int, list[tuple[str, bool]]] = {}  # label -> (kind, moved it) made at it
    push = getattr(arm, "push", None) if spec.max_pushes > 0 else None
    status = "max_attempts"
    looks = 0
    while n_attempts < spec.max_attempts:
        attempt = n_attempts
        obs = world.observe()
        looks += 1
        if looks == 1 and target is not None:
            record["min_obstacles"] = len(truth_obstacles(obs.truth, target_id))
            t = next((t for t in obs.truth if t.instance_id == target_id), None)
            record["target_start_occluded_ratio"] = None if t is None else t.occluded_ratio
        # Wall time, and the process's CPU time beside it: on a shared machine the wall clock
        # also counts the other programs' turns on the cores.
        t0, c0 = time.perf_counter(), time.process_time()
        detected = segmenter.segment(obs)
        t1, c1 = time.perf_counter(), time.process_time()
        keep = filter_instances(detected, obs.depth, obs.K, obs.cam_pose, bin_geo, keep_label=target)
        instances = [detected[i] for i in keep]
        if not instances:
            status = "bin_empty" if target is None else "target_not_found"
            break
        graph = relations(spec.strategy, instances, obs.depth, obs.K, obs.cam_pose)

        def mass_kg(i: int) -> float:
            """The catalog's mass of instance i's class: how far off its centroid it may hang."""
            return by_id(instances[i].label).mass_kg

        def point_away(i: int, pixel: tuple[int, int], depth_m: float,
                       params: SuctionParams = spec.suction) -> SuctionPoint | None:
            """A suction point on instance i at least ELSEWHERE_RADIUS_M from `pixel`."""
            radius_px = ELSEWHERE_RADIUS_M * obs.K[0, 0] / depth_m
            return find_suction_point(obs.depth, obs.K, obs.cam_pose, instances[i].visible,
                                      bin_geo, params, avoid=(pixel, radius_px),
                                      mass_kg=mass_kg(i))

        def lip_point(i: int, params: SuctionParams) -> SuctionPoint | None:
            """Instance i's suction point for one lip, away from where the cup last failed to
            seal on it when the object offers a place there that can seal."""
            failed_place = unsealed_at.get(instances[i].label)
            seen = (None if failed_place is None
                    else project_point(failed_place, obs.K, obs.cam_pose))
            sp = None if seen is None else point_away(i, *seen, params)
            return (sp if sp is not None and sp.quality > 0.0 else
                    find_suction_point(obs.depth, obs.K, obs.cam_pose, instances[i].visible,
                                       bin_geo, params, mass_kg=mass_kg(i)))

        def suction_points(params: SuctionParams) -> Callable[[int], SuctionPoint | None]:
            """Instance index -> its suction point (searched once): for the cup's outer lip,
            or, where that cannot seal (a face narrower than the cup), for its inner lip."""
            cache: dict[int, SuctionPoint | None] = {}

            def suction_of(i: int) -> SuctionPoint | None:
                if i not in cache:
                    sp = lip_point(i, params)
                    inner = spec.inner_of(params)
                    if (sp is None or sp.quality <= 0.0) and inner is not None:
                        small = lip_point(i, inner)
                        sp = small if small is not None and small.quality > 0.0 else sp
                    cache[i] = sp
                return cache[i]
            return suction_of

        suction_of = suction_points(spec.suction)

        def quality(i: int) -> float:
            sp = suction_of(i)
            return -1.0 if sp is None else sp.quality

        @functools.cache
        def raised(i: int) -> bool:
            return rises_above(i, instances, obs.depth, obs.K, obs.cam_pose)

        decision = decide(spec.strategy, instances, graph, target, quality, raised)
        if failed:
            # An object that failed before goes after the others of the same decision, so that
            # the loop tries something else instead of repeating itself; one that failed
            # MAX_TRIES_PER_OBJECT times is not tried again.
            decision = _demote(decision, lambda i: failed.get(instances[i].label, 0))

        def elsewhere(i: int, sp: SuctionPoint,
                      params: SuctionParams = spec.suction) -> SuctionPoint | None:
            return point_away(i, sp.pixel, float(obs.depth[sp.pixel]),
                              spec.lip_params(params, sp.cup))

        def label_of(i: int) -> int:
            return instances[i].label

        def variants(params: SuctionParams) -> Callable[[int, SuctionPoint], list[np.ndarray]]:
            """The approaches to try at instance i's suction point: its own, then the less
            tilted one when the cup, coming that way, would also seal where it first touches."""
            def of(i: int, sp: SuctionPoint) -> list[np.ndarray]:
                lip = spec.lip_params(params, sp.cup)
                first, *others = approach_variants(sp, lip.seal_max_tilt_deg)
                if not others:
                    return [first]
                member = surface_mask(instances[i].visible, obs.depth, lip)
                return [first, *(a for a in others if first_touch_seals(
                    obs.depth, obs.K, obs.cam_pose, member, sp.position, a, sp.pixel, lip))]
            return of

        steep_suction_of = (suction_points(spec.steep_suction)
                            if spec.steep_suction is not None else None)

        def plan(decision: Decision) -> tuple[_Choice, bool]:
            """The decision's first candidate the arm can plan, and whether on the wider cone."""
            choice = choose(decision, suction_of, arm, variants=variants(spec.suction),
                            elsewhere=elsewhere, label_of=label_of)
            if choice.considered == 0 and steep_suction_of is not None:
                # Nothing can be sealed on within the usual cone of approaches: the objects left
                # lean steeply. The same decision, with the tool tilted further, is taken when
                # the arm can plan it; if not, this stays a frame with nothing to pick.
                steep = spec.steep_suction
                tilted = choose(decision, steep_suction_of, arm,
                                variants=variants(steep),
                                elsewhere=lambda i, sp: elsewhere(i, sp, steep),
                                label_of=label_of)
                if tilted.plan is not None:
                    return tilted, True
            return choice, False

        random_task = target is None or decision.reason == "target_not_detected"
        choice, steep_cone = plan(decision)
        decision = choice.decision or decision
        t2, c2 = time.perf_counter(), time.process_time()
        if choice.considered == 0:
            # Nothing seen can be sealed on: no attempt is worth making. An object stood on edge
            # or leaning may be pushed over onto a face the cup can seal on, and the loop looks
            # again.
            made, before = None, where()
            if push is not None and len(pushes) < spec.max_pushes:
                made = _push_over(push, decision, instances, graph, obs, bin_geo, spec, pushed)
            if made is not None:
                world.settle()
                after = where()  # the truth, for the record only: what the push put out of the bin
                made["left_source"] = sorted(i for i in pile_ids if before.get(i) == SOURCE_BIN
                                             and after.get(i) != SOURCE_BIN)
                pushes.append(made)
                continue
            # Nothing to push either. Random picking may still lift an object from under what
            # cannot be picked: support picking always (the least loaded), occlusion picking
            # when the task allows it (`last_resort`); otherwise the episode ends.
            last = (last_resort(spec.strategy, instances, graph, spec.last_resort)
                    if random_task else None)
            if last is not None:
                last = _demote(last, lambda i: failed.get(instances[i].label, 0))
                choice, steep_cone = plan(last)
                decision = choice.decision or last
                t2, c2 = time.perf_counter(), time.process_time()
            if choice.considered == 0:
                # Before the bin is given up, what was left alone earlier (the arm struck
                # something on the way down, or could not plan it) gets one more try: the bin has
                # changed since, and what was in the way may have gone.
                changes = successes + len(pushes)
                again = [inst.label for inst in instances if inst.label not in retried
                         and changes > blocked_at.get(inst.label, changes)]
                if again:
                    for label in again:
                        failed[label] = MAX_TRIES_PER_OBJECT - 1
                    retried.update(again)
                    continue
                status = "nothing_pickable"
                break

        before = where()
        chosen = instances[choice.index] if choice.index is not None else None
        intended = match_instance(chosen.visible, obs.truth) if chosen is not None else None
        if choice.plan is None:
            result = None
            facts = AttemptFacts(destination=decision.destination, before=before, after=before,
                                 intended=intended, planned=False, target=target_id)
        else:
            result = arm.execute(choice.plan)
            world.settle()
            facts = AttemptFacts(destination=decision.destination, before=before,
                                 after=where(), intended=intended,
                                 sealed=result.sealed, held_after_lift=result.held_after_lift,
                                 target=target_id)
        verdict = classify(facts)
        if result is not None and result.error:
            verdict = Verdict(Outcome.ERROR, result.error, verdict.left_source)
        ok = verdict.outcome is Outcome.SUCCESS
        successes += ok
        failures_in_a_row = 0 if ok else failures_in_a_row + 1
        if not ok and chosen is not None:
            failed[chosen.label] = failed.get(chosen.label, 0) + 1
            if result is not None and result.arm_struck:
                # Tried again, the arm mostly strikes again (3 of 4 retries, elsewhere on the
                # object too): leave it alone rather than hit the same thing twice.
                failed[chosen.label] = MAX_TRIES_PER_OBJECT
                blocked_at[chosen.label] = successes + len(pushes)
            if result is not None and result.sealed is None and choice.suction is not None:
                unsealed_at[chosen.label] = choice.suction.position
        truth_of = {t.instance_id: t for t in obs.truth}
        rec = {
            "attempt": attempt,
            "object": chosen.name if chosen is not None else None,
            "label": chosen.label if chosen is not None else None,
            "instance_id": intended,
            "is_target": intended is not None and intended == target_id,
            "occluded_ratio": (round(graph.occluded_ratio(choice.index), 4)
                               if choice.index is not None else None),
            "true_occluded_ratio": (round(truth_of[intended].occluded_ratio, 4)
                                    if intended in truth_of else None),
            "reason": decision.reason, "destination": decision.destination,
            "n_instances": len(instances), "n_detected": len(detected),
            "n_fully_visible": len(graph.fully_visible()),
            "broken_edges": len(graph.broken_edges),
            "candidates_tried": choice.tried,
            "steep_cone": steep_cone,  # planned on the wider cone, as nothing else could be
            "suction": None if choice.suction is None else {
                "position": _vec(choice.suction.position), "normal": _vec(choice.suction.normal),
                "approach": _vec(choice.suction.approach),
                "quality": round(choice.suction.quality, 4), "pixel": list(choice.suction.pixel),
                "cup": choice.suction.cup},
            "outcome": verdict.outcome.value, "detail": verdict.detail,
            "left_source": list(verdict.left_source),
            "perception_ms": round(1e3 * (t1 - t0), 3),
            "plan_ms": round(1e3 * (t2 - t1), 3),
            "motion_plan_ms": round(1e3 * choice.motion_plan_s, 3),
            "decide_ms": round(1e3 * (t2 - t1 - choice.motion_plan_s), 3),
            "motion_s": round(result.motion_s, 4) if result is not None else 0.0,
            "stage_s": ({k: round(v, 4) for k, v in result.stage_s.items()}
                        if result is not None else {}),
            "compute_s": round(t2 - t0, 5),
            "plan_cpu_ms": round(1e3 * (c2 - c1), 3),
            "compute_cpu_s": round(c2 - c0, 5),
            "motion_detail": (result.detail if result is not None
                              else getattr(arm, "last_plan_error", "")),
            "placed_at": (_vec(world.object_pose(intended)[:3, 3])
                          if intended is not None and result is not None else None),
            "above_rim": bool(ok and above_rim(world, intended)),
        }
        if (spec.keep_frames and attempt == 0) or not ok:
            rec["frame"] = pack_frame(obs.rgb, instances, graph, choice.index,
                                      f"attempt {attempt}: {rec['object']} -> {rec['outcome']}")
        emit(rec)
        n_attempts += 1
        if spec.swap_full_totes:
            swaps += _swap_full_totes(world, delivered)

        after = facts.after
        if target_id is not None:
            if after.get(target_id) == CARDBOARD_BOX:
                picks_to_target = attempt + 1
                status = "completed"
                break
            if after.get(target_id) != SOURCE_BIN:
                status = "target_lost"
                break
        if verdict.outcome is Outcome.UNREACHABLE:
            # Nothing moved: the next look sees the same. The objects the arm could not plan
            # are left alone, so that it plans the others, which the decision's MAX_PLANS may
            # not have reached; with none left to plan, give up.
            if not choice.unplannable:
                status = "unreachable"
                break
            for i in choice.unplannable:
                failed[instances[i].label] = MAX_TRIES_PER_OBJECT
                blocked_at[instances[i].label] = successes + len(pushes)
        if failures_in_a_row >= spec.max_failures_in_a_row:
            status = "stuck"
            break
    final = where()
    if target is None:
        completed = all(final.get(i) == DESTINATION_BIN for i in pile_ids)
    else:
        completed = final.get(target_id) == CARDBOARD_BOX
    if status == "bin_empty":
        status = "completed" if completed else "incomplete"
    record.update(status=status, completed=completed, attempts=n_attempts, successes=successes,
                  target_boxed=target is not None and completed,
                  picks_to_target=picks_to_target,
                  left_in_source=sum(1 for i in pile_ids if final.get(i) == SOURCE_BIN),
                  # objects that ended in a destination (the box included)
                  cleared=sum(1 for i in pile_ids
                              if final.get(i) in (DESTINATION_BIN, CARDBOARD_BOX)),
                  left_objects=[name for i, name in zip(pile_ids, record["objects"])
                                if final.get(i) == SOURCE_BIN],
                  plan_errors=getattr(arm, "plan_errors", 0), tote_swaps=swaps,
                  pushes=pushes)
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


# -- one episode of a trial run ---------------------------------------------------------------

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
                max_attempts: int | None = None) -> dict:
    """One episode of a trial run: a fresh world, a pile from `seed`, the task loop. A target
    that fell out of the bin while the pile was dropped makes the pile be drawn again from the
    same generator (so the seed still fixes the episode), up to PILE_DRAWS piles; without
    `redraw_missing_target` (the demo, whose user chose the scene) it is reported at once.
    `max_attempts` cuts the episode short (the plan-time benchmark needs only the first)."""
    from scenes.world import World  # the simulator loads only where an episode runs

    rng = np.random.default_rng(seed)
    target = target_spec(config.target) if config.target else None
    segmenter = make_segmenter(config.perception, config.checkpoint, config.complete)
    with World(gui=gui) as world:
        draws = PILE_DRAWS if target is not None and redraw_missing_target else 1
        for draw in range(draws):
            pile = world.spawn_pile(rng, config.n_objects,
                                    object_ids=pile_pool(target, config.pool),
                                    must_include=target.id if target else None)
            if target is None or any(o.spec.id == target.id for o in pile):
                break
        record = {"objects": [o.spec.name for o in pile], "n_objects": len(pile),
                  "target": target.name if target else None, "pile_draws": draw + 1}
        if target is not None and all(o.spec.id != target.id for o in pile):
            return {**record, "status": "target_not_in_scene", "completed": False,
                    "target_boxed": False, "attempts": 0,
                    "detail": f"{target.name} is not in the scene: it fell out of the source bin "
                              f"while the pile was dropped; try another --seed"}
        from motion.suction import SMALL  # the simulator loads only where an episode runs
        from picker.arm import MotionArm, push_params, suction_params
        arm = MotionArm(world)
        spec = TaskSpec(strategy=config.strategy, target_label=target.id if target else None,
                        max_attempts=(ATTEMPTS_PER_OBJECT * len(pile) + 2
                                      if max_attempts is None else max_attempts),
                        keep_frames=index < FRAMES_OF_FIRST_EPISODES,
                        # digging out a target, a steep approach is worth its risk: the
                        # alternative is to give the target up; clearing a bin, it is tried
                        # only when nothing else can be sealed on
                        suction=suction_params(steep=target is not None),
                        steep_suction=None if target is not None else suction_params(steep=True),
                        push=push_params(), last_resort=config.last_resort,
                        inner_suction=(suction_params(steep=target is not None, cup=SMALL)
                                       if SMALL in config.cups else None))
        return {**record, **run_task(world, segmenter, arm, spec, emit)}
