"""The simulated world: one pybullet client with the cell, a pile of objects and the camera.

This is the only place that owns the physics. Planners get observations from it; motion code
loads the arm into `world.client`; outcome classification asks it where objects ended up.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pybullet as pb

from scenes.assets import AssetDir
from scenes.bodies import create_object_body
from scenes.camera import Camera
from scenes.observation import ObjectTruth, Observation
from scenes.catalog import DEFAULT_PILE_SIZE, GRAVITY_M_S2, OBJECTS, ObjectSpec, by_id
from scenes.cell import Cell, CellLayout
from scenes.truth import AmodalRenderer, WholeView, split_masks

TIME_STEP_S = 1.0 / 240.0
REST_LINEAR_SPEED_M_S = 0.01  # below this, and the angular speed below the next, a body rests
REST_ANGULAR_SPEED_RAD_S = 0.1
SETTLE_MAX_S = 4.0
DROP_CLEARANCE_M = 0.03  # gap between a dropped object's lowest point and the pile's top
DROP_SETTLE_S = 0.35  # time left to each object before the next one falls
DROP_ATTEMPTS = 3  # an object that lands outside the bin this many times is left out
# The GUI's view: distance (m), yaw and pitch (degrees) about a point between the bins
GUI_VIEW = (1.15, 50.0, -38.0, (0.28, 0.0, 0.12))
APPROACH_SHOWN_M = 0.12  # how far back along the approach the GUI draws the cup's way
# Deeper than this into a wall, an object is jammed: the solver holds it between two walls with
# hundreds of newtons, a state that no rigid object reaches (resting contacts sink < 1 mm).
JAM_DEPTH_M = 0.003


@dataclass(frozen=True)
class PileObject:
    instance_id: int  # index in the pile, in drop order
    body_id: int  # body of the world's pybullet client
    spec: ObjectSpec


def _random_quaternion(rng: np.random.Generator) -> tuple[float, float, float, float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return tuple(float(v) for v in q)


def choose_pile_objects(rng: np.random.Generator, n_objects: int,
                        object_ids: list[int] | None = None,
                        must_include: int | None = None) -> list[int]:
    """The catalog ids of a pile, in drop order (the last dropped lies on top). `must_include` is
    put at a random place of the order, so that it is often buried."""
    pool = list(object_ids) if object_ids is not None else [o.id for o in OBJECTS]
    if must_include is not None:
        pool = [i for i in pool if i != must_include]
    n_rest = n_objects - (must_include is not None)
    if not 1 <= n_objects or n_rest > len(pool):
        raise ValueError(f"a pile of {n_objects} objects needs 1..{len(pool)} distinct objects")
    ids = [int(i) for i in rng.choice(pool, size=n_rest, replace=False)]
    if must_include is not None:
        ids.insert(int(rng.integers(0, len(ids) + 1)), must_include)
    return ids


class World:
    """The cell, the camera and the pile, in one pybullet client (DIRECT, or GUI on request)."""

    def __init__(self, gui: bool = False, layout: CellLayout | None = None,
                 camera: Camera | None = None):
        self.layout = layout or CellLayout()
        self.camera = camera or Camera()
        self.gui = gui
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        self._marks: list[int] = []  # the GUI's debug items of the last decision
        if gui:
            distance, yaw, pitch, target = GUI_VIEW
            pb.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0, physicsClientId=self.client)
            pb.resetDebugVisualizerCamera(distance, yaw, pitch, target,
                                          physicsClientId=self.client)
        pb.setGravity(0, 0, -GRAVITY_M_S2, physicsClientId=self.client)
        pb.setTimeStep(TIME_STEP_S, physicsClientId=self.client)
        self.cell = Cell.build(self.client, self.layout)
        self._assets = AssetDir()
        self._amodal = AmodalRenderer(self.camera, self._assets)
        self.objects: list[PileObject] = []
        self.sim_time_s = 0.0
        # called with the simulated time after every step (a video recorder's, say)
        self.step_hooks: list[Callable[[float], None]] = []

    # -- simulation -----------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        if not self.step_hooks:
            for _ in range(n):
                pb.stepSimulation(physicsClientId=self.client)
            self.sim_time_s += n * TIME_STEP_S
            return
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)
            self.sim_time_s += TIME_STEP_S
            for hook in list(self.step_hooks):
                hook(self.sim_time_s)

    def at_rest(self, bodies: list[int] | None = None) -> bool:
        for body in bodies if bodies is not None else [o.body_id for o in self.objects]:
            lin, ang = pb.getBaseVelocity(body, physicsClientId=self.client)
            if np.linalg.norm(lin) > REST_LINEAR_SPEED_M_S or np.linalg.norm(ang) > REST_ANGULAR_SPEED_RAD_S:
                return False
        return True

    def settle(self, max_s: float = SETTLE_MAX_S) -> bool:
        """Steps until every object rests (True) or `max_s` of simulated time passed (False)."""
        check_every = 12  # steps (50 ms)
        for _ in range(int(max_s / TIME_STEP_S) // check_every):
            self.step(check_every)
            if self.at_rest():
                return True
        return False

    # -- the pile -------------------------------------------------------------------------------
    def clear_pile(self) -> None:
        for obj in self.objects:
            pb.removeBody(obj.body_id, physicsClientId=self.client)
        self._amodal.clear()
        self.objects = []

    def spawn_pile(self, seed: int | np.random.Generator, n_objects: int | None = None,
                   object_ids: list[int] | None = None,
                   must_include: int | None = None) -> list[PileObject]:
        """Drops a seeded pile into the source bin and lets it settle. An object that lands
        outside the bin, or jammed into its walls, is dropped again, up to DROP_ATTEMPTS times;
        one still outside then is left out."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        if n_objects is None:
            n_objects = int(rng.integers(DEFAULT_PILE_SIZE[0], DEFAULT_PILE_SIZE[1] + 1))
        ids = choose_pile_objects(rng, n_objects, object_ids, must_include)
        self.clear_pile()
        for object_id in ids:
            spec = by_id(object_id)
            body = create_object_body(self.client, spec, self._assets)
            self._drop(body, rng)
            self.step(int(DROP_SETTLE_S / TIME_STEP_S))
            self.objects.append(PileObject(len(self.objects), body, spec))
        self.settle()
        for _ in range(DROP_ATTEMPTS):
            again = [o for o in self.objects if self.container_of(o.instance_id) != "source_bin"
                     or self.jammed(o.instance_id)]
            if not again:
                break
            for obj in again:
                self._drop(obj.body_id, rng)
                self.step(int(DROP_SETTLE_S / TIME_STEP_S))
            self.settle()
        kept = [o for o in self.objects if self.container_of(o.instance_id) == "source_bin"]
        for obj in self.objects:
            if obj not in kept:
                pb.removeBody(obj.body_id, physicsClientId=self.client)
        # Renumber so that instance ids stay 0..n-1 in drop order.
        self.objects = [PileObject(i, o.body_id, o.spec) for i, o in enumerate(kept)]
        for obj in self.objects:
            self._amodal.add(obj.instance_id, obj.spec)
        return list(self.objects)

    def scale_dynamics(self, mass_scale: float = 1.0, friction_scale: float = 1.0) -> None:
        """Makes the pile's objects heavier or lighter, and more or less slippery, than the
        catalog says (`scenes.faults`)."""
        for obj in self.objects:
            mass, friction = pb.getDynamicsInfo(obj.body_id, -1, physicsClientId=self.client)[:2]
            pb.changeDynamics(obj.body_id, -1, mass=mass * mass_scale,
                              lateralFriction=friction * friction_scale,
                              physicsClientId=self.client)

    def _drop(self, body: int, rng: np.random.Generator) -> None:
        """Puts `body` in a random pose just above the pile, over the source bin."""
        bin_ = self.layout.source_bin
        pb.resetBasePositionAndOrientation(body, (0, 0, 5.0), _random_quaternion(rng),
                                           physicsClientId=self.client)
        lo, hi = pb.getAABB(body, physicsClientId=self.client)
        half = (np.asarray(hi) - np.asarray(lo)) / 2
        centre_offset = (np.asarray(hi) + np.asarray(lo)) / 2 - np.array([0, 0, 5.0])
        margin = np.minimum(half[:2], np.asarray(bin_.inner_size_xy) / 2 - 0.01)
        xy_lo, xy_hi = bin_.inner_bounds()
        xy = rng.uniform(xy_lo + margin, xy_hi - margin)
        top = max([bin_.floor_z] + [pb.getAABB(o.body_id, physicsClientId=self.client)[1][2]
                                    for o in self.objects if o.body_id != body
                                    and self._inside_xy(o.body_id)])
        z = top + DROP_CLEARANCE_M + half[2]
        position = (xy[0] - centre_offset[0], xy[1] - centre_offset[1], z - centre_offset[2])
        orientation = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)[1]
        pb.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=self.client)
        pb.resetBaseVelocity(body, (0, 0, 0), (0, 0, 0), physicsClientId=self.client)

    def _inside_xy(self, body: int) -> bool:
        pos = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)[0]
        return self.layout.source_bin.contains_xy(np.asarray(pos[:2]))

    def add_object(self, spec: ObjectSpec, position, orientation=(0.0, 0.0, 0.0, 1.0)
                   ) -> PileObject:
        """Puts one object at an exact pose, without simulating (for staged scenes)."""
        body = create_object_body(self.client, spec, self._assets, position, orientation)
        instance_id = max((o.instance_id for o in self.objects), default=-1) + 1
        obj = PileObject(instance_id, body, spec)
        self.objects.append(obj)
        self._amodal.add(instance_id, spec)
        return obj

    def remove(self, instance_id: int) -> None:
        """Takes an object out of the world without disturbing the others (no simulation step)."""
        obj = self.object(instance_id)
        pb.removeBody(obj.body_id, physicsClientId=self.client)
        self._amodal.remove(instance_id)
        self.objects = [o for o in self.objects if o.instance_id != instance_id]

    def object(self, instance_id: int) -> PileObject:
        for obj in self.objects:
            if obj.instance_id == instance_id:
                return obj
        raise KeyError(f"no object with instance id {instance_id} in the world")

    def object_pose(self, instance_id: int) -> np.ndarray:
        """4×4 world pose of the object's frame (its centre of mass)."""
        pos, quat = pb.getBasePositionAndOrientation(self.object(instance_id).body_id,
                                                     physicsClientId=self.client)
        pose = np.eye(4)
        pose[:3, :3] = np.reshape(pb.getMatrixFromQuaternion(quat), (3, 3))
        pose[:3, 3] = pos
        return pose

    def top_z(self, instance_id: int) -> float:
        """Height of the object's highest point (m): the top of its bounding box in the world."""
        lo_hi = pb.getAABB(self.object(instance_id).body_id, physicsClientId=self.client)
        return float(lo_hi[1][2])

    def jammed(self, instance_id: int) -> bool:
        """Whether the object sinks deeper than JAM_DEPTH_M into a container's wall or floor."""
        body = self.object(instance_id).body_id
        return any(c[8] < -JAM_DEPTH_M
                   for container in self.cell.container_ids.values()
                   for c in pb.getContactPoints(bodyA=body, bodyB=container,
                                                physicsClientId=self.client))

    def container_of(self, instance_id: int) -> str | None:
        """The container whose inner volume holds the object's centre, or None (on the table,
        the floor, in the air, on a rim)."""
        pos = self.object_pose(instance_id)[:3, 3]
        for box in self.layout.containers:
            if box.contains_xy(pos[:2]) and box.floor_z - 0.01 <= pos[2] <= box.rim_z + 0.02:
                return box.name
        return None

    # -- the camera -----------------------------------------------------------------------------
    def whole_views(self) -> dict[int, WholeView]:
        """Each object's whole (amodal) mask and surface: its render with nothing else in the
        world."""
        views = {}
        for obj in self.objects:
            pos, quat = pb.getBasePositionAndOrientation(obj.body_id, physicsClientId=self.client)
            views[obj.instance_id] = self._amodal.whole_view(obj.instance_id, pos, quat)
        return views

    def observe(self, rng: np.random.Generator | None = None,
                whole_views: dict[int, WholeView] | None = None) -> Observation:
        """A camera frame with ground truth for every object in view. `whole_views` may be
        passed when the objects have not moved since they were computed."""
        rgb, depth, seg = self.camera.render_exact(self.client)
        whole_views = whole_views if whole_views is not None else self.whole_views()
        truth = []
        for obj in self.objects:
            whole = whole_views[obj.instance_id]
            if not whole.mask.any():
                continue
            visible, occluded = split_masks(seg, depth, obj.body_id, whole)
            truth.append(ObjectTruth(obj.instance_id, obj.spec.id, obj.spec.name, visible, occluded))
        return Observation(rgb, self.camera.with_noise(depth, rng), self.camera.K,
                           self.camera.pose, truth)

    # -- the GUI --------------------------------------------------------------------------------
    def show_decision(self, position, approach, label: str) -> None:
        """In the GUI (else nothing): the suction point with the cup's way in to it, and what
        is picked there, in place of the last decision's."""
        if not self.gui:
            return
        for item in self._marks:
            pb.removeUserDebugItem(item, physicsClientId=self.client)
        p = np.asarray(position, float)
        back = p - APPROACH_SHOWN_M * np.asarray(approach, float)
        self._marks = [
            pb.addUserDebugLine(back.tolist(), p.tolist(), [0.0, 0.9, 1.0], 4.0,
                                physicsClientId=self.client),
            pb.addUserDebugText(label, (back + [0.0, 0.0, 0.02]).tolist(), [1.0, 1.0, 1.0],
                                1.3, physicsClientId=self.client)]

    def hold_gui(self, seconds: float | None = None) -> None:
        """Keeps the GUI window open `seconds` (None: until it is closed, or Ctrl-C)."""
        if not self.gui:
            return
        end = None if seconds is None else time.monotonic() + seconds
        try:
            while pb.isConnected(self.client) and (end is None or time.monotonic() < end):
                time.sleep(0.05)
        except KeyboardInterrupt:
            pass

    def close(self) -> None:
        self._amodal.close()
        if pb.isConnected(self.client):
            pb.disconnect(self.client)
        self._assets.cleanup()

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
