"""Collision checks of the arm against the static cell, with Pinocchio's geometry model and coal.

The arm's shapes come from the same URDF as the kinematics; each mesh is replaced by its convex
hull, which is also what pybullet collides with. The obstacles are copied from the static bodies of
a pybullet client (the table and the containers), so the planner checks exactly what the simulator
will collide with.
"""
from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from motion.chain import SerialChain

# Links that never move relative to the table: their contact with it is not a collision.
_FIXED_LINKS = ("panda_link0",)
BROAD_MARGIN_M = 1e-3  # boxes closer than this leave the check to coal


@dataclass(frozen=True)
class Obstacle:
    """A static primitive in the world frame. `size` is the box's full extents (m), the sphere's
    (radius,), or the cylinder's / capsule's (radius, length)."""

    kind: str  # "box", "sphere", "cylinder" or "capsule"
    size: tuple[float, ...]
    pose: np.ndarray  # 4×4 world from shape

    def half_extents(self) -> np.ndarray:
        """Half extents of a box, in the shape's frame, that holds the whole shape."""
        if self.kind == "box":
            return np.asarray(self.size, float) / 2.0
        r = float(self.size[0])
        if self.kind == "sphere":
            return np.array([r, r, r])
        half = float(self.size[1]) / 2.0 + (r if self.kind == "capsule" else 0.0)
        return np.array([r, r, half])

    def geometry(self) -> coal.CollisionGeometry:
        if self.kind == "box":
            return coal.Box(*self.size)
        if self.kind == "sphere":
            return coal.Sphere(self.size[0])
        if self.kind == "cylinder":
            return coal.Cylinder(self.size[0], self.size[1])
        if self.kind == "capsule":
            return coal.Capsule(self.size[0], self.size[1])
        raise ValueError(f"obstacle kind {self.kind!r} is not one of box, sphere, cylinder, "
                         "capsule")


def _pose(position, quaternion_xyzw) -> np.ndarray:
    x, y, z, w = quaternion_xyzw
    T = np.eye(4)
    T[:3, :3] = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
    T[:3, 3] = position
    return T


def obstacles_from_pybullet(client: int, body_ids: list[int]) -> list[Obstacle]:
    """The collision shapes of the bases of `body_ids` (static bodies), in the world frame."""
    import pybullet as pb  # only here: the checker itself runs without the simulator

    shapes: list[Obstacle] = []
    for body in body_ids:
        if pb.getNumJoints(body, physicsClientId=client) != 0:
            raise ValueError(f"body {body} has links; only single-link static bodies are copied")
        base = _pose(*pb.getBasePositionAndOrientation(body, physicsClientId=client))
        for shape in pb.getCollisionShapeData(body, -1, physicsClientId=client):
            geom_type, dims, local_pos, local_orn = shape[2], shape[3], shape[5], shape[6]
            pose = base @ _pose(local_pos, local_orn)  # shape frames are relative to the base's
            if geom_type == pb.GEOM_BOX:
                shapes.append(Obstacle("box", tuple(float(d) for d in dims[:3]), pose))
            elif geom_type == pb.GEOM_SPHERE:
                shapes.append(Obstacle("sphere", (float(dims[0]),), pose))
            elif geom_type == pb.GEOM_CYLINDER:
                shapes.append(Obstacle("cylinder", (float(dims[1]), float(dims[0])), pose))
            elif geom_type == pb.GEOM_CAPSULE:
                shapes.append(Obstacle("capsule", (float(dims[1]), float(dims[0])), pose))
            else:
                raise ValueError(f"body {body}: collision shape type {geom_type} is not supported "
                                 "(box, sphere, cylinder, capsule are)")
    return shapes


class CollisionChecker:
    """Does the arm at q touch an obstacle? (all arm links except the base against all obstacles)"""

    def __init__(self, model: pin.Model, arm_geometry: pin.GeometryModel,
                 obstacles: list[Obstacle], base_pose: np.ndarray):
        self.model = model
        self.data = model.createData()
        geom = pin.GeometryModel()
        arm_ids = []
        for obj in arm_geometry.geometryObjects:
            obj = obj.copy()
            if isinstance(obj.geometry, coal.BVHModelBase):
                obj.geometry.buildConvexRepresentation(False)
                obj.geometry = obj.geometry.convex
            gid = geom.addGeometryObject(obj)
            if model.frames[obj.parentFrame].name not in _FIXED_LINKS:
                arm_ids.append(gid)
        base_inv = np.linalg.inv(base_pose)  # the model's universe is the arm's base frame
        obstacle_ids = []
        for i, ob in enumerate(obstacles):
            placement = pin.SE3(base_inv @ ob.pose)
            obstacle_ids.append(geom.addGeometryObject(
                pin.GeometryObject(f"obstacle_{i}", 0, 0, placement, ob.geometry())))
        for a in arm_ids:
            for b in obstacle_ids:
                geom.addCollisionPair(pin.CollisionPair(a, b))
        self.geometry = geom
        self.geometry_data = pin.GeometryData(geom)
        self.n_obstacles = len(obstacle_ids)
        # The broad phase of `first_collision`: a box about each shape of the arm (centre,
        # rotation and half extents in its joint's frame), and the world-aligned box about each
        # obstacle (in the base frame), widened by a margin.
        self.chain = SerialChain.from_model(model)
        boxes = [(obj.parentJoint, *_local_box(obj))
                 for obj in (geom.geometryObjects[a] for a in arm_ids)]
        self._box_joint = [joint - 1 for joint, *_ in boxes]  # index into joint_frames
        self._box_centre = np.array([b[1] for b in boxes]).reshape(-1, 3)  # boxes × 3
        self._box_rotation = np.array([b[2] for b in boxes]).reshape(-1, 3, 3)
        self._box_half = np.array([b[3] for b in boxes]).reshape(-1, 3)
        lo, hi = [], []
        for ob in obstacles:
            T = base_inv @ ob.pose
            extent = np.abs(T[:3, :3]) @ ob.half_extents()
            lo.append(T[:3, 3] - extent - BROAD_MARGIN_M)
            hi.append(T[:3, 3] + extent + BROAD_MARGIN_M)
        self._obstacle_lo = np.array(lo).reshape(-1, 3)
        self._obstacle_hi = np.array(hi).reshape(-1, 3)

    def in_collision(self, q: np.ndarray) -> bool:
        if self.n_obstacles == 0:
            return False
        return bool(pin.computeCollisions(self.model, self.data, self.geometry,
                                          self.geometry_data, q, True))

    def first_collision(self, qs: np.ndarray) -> int | None:
        """Index of the first configuration of `qs` (N×nq) at which the arm touches an
        obstacle, None when none does: what `in_collision` says of each, in order. Coal tests
        only the configurations at which the world-aligned box about some shape's box meets an
        obstacle's."""
        qs = np.asarray(qs, dtype=float).reshape(-1, self.model.nq)
        if self.n_obstacles == 0 or len(qs) == 0:
            return None
        n = len(qs)
        frames = self.chain.joint_frames(qs)
        # Every shape's box at every configuration at once (N × boxes × 3), written out as
        # sums of products: numpy's stacked 3 × 3 products and its reductions over an axis of
        # three cost more than the arithmetic here.
        R = np.stack([frames[j][0] for j in self._box_joint], axis=1)  # N × boxes × 3 × 3
        p = np.stack([frames[j][1] for j in self._box_joint], axis=1)
        C, L, H = self._box_centre, self._box_rotation, self._box_half
        c = R[..., 0] * C[:, 0, None] + R[..., 1] * C[:, 1, None] + R[..., 2] * C[:, 2, None] + p
        # a rotated box's world-aligned extent: |R L| times its half extents, column by column
        e = 0.0
        for k in range(3):
            column = (R[..., 0] * L[:, None, 0, k] + R[..., 1] * L[:, None, 1, k]
                      + R[..., 2] * L[:, None, 2, k])
            e = e + np.abs(column) * H[:, None, k]
        lo, hi = c - e, c + e
        meets = None  # N × boxes × obstacles
        for k in range(3):
            axis_meets = ((lo[:, :, k, None] <= self._obstacle_hi[:, k])
                          & (hi[:, :, k, None] >= self._obstacle_lo[:, k]))
            meets = axis_meets if meets is None else meets & axis_meets
        near = meets.reshape(n, -1).any(axis=1)
        for i in np.flatnonzero(near):
            if self.in_collision(qs[i]):
                return int(i)
        return None

    def min_distance(self, q: np.ndarray) -> float:
        """Smallest distance (m) between the arm and an obstacle; negative when penetrating."""
        if self.n_obstacles == 0:
            return float("inf")
        pin.computeDistances(self.model, self.data, self.geometry, self.geometry_data, q)
        return min(r.min_distance for r in self.geometry_data.distanceResults)


def _local_box(obj: pin.GeometryObject) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A box about a shape, in its parent joint's frame: centre, rotation and half extents (a
    mesh's box is about its vertices, which hold their convex hull, the shape collided)."""
    geo, M = obj.geometry, obj.placement
    if isinstance(geo, coal.ConvexBase):
        pts = np.asarray(geo.points(), float)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
    elif isinstance(geo, coal.Cylinder):
        hi = np.array([geo.radius, geo.radius, geo.halfLength])
        lo = -hi
    elif isinstance(geo, coal.Sphere):
        hi = np.full(3, geo.radius)
        lo = -hi
    else:
        raise ValueError(f"{obj.name}: no bounding box for a {type(geo).__name__}")
    return M.rotation @ ((lo + hi) / 2.0) + M.translation, M.rotation.copy(), (hi - lo) / 2.0
