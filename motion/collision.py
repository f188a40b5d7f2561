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
import pybullet as pb

# Links that never move relative to the table: their contact with it is not a collision.
_FIXED_LINKS = ("panda_link0",)


@dataclass(frozen=True)
class Obstacle:
    """A static primitive in the world frame. `size` is the box's full extents (m), the sphere's
    (radius,), or the cylinder's / capsule's (radius, length)."""

    kind: str  # "box", "sphere", "cylinder" or "capsule"
    size: tuple[float, ...]
    pose: np.ndarray  # 4×4 world from shape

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
    T = np.eye(4)
    T[:3, :3] = np.asarray(pb.getMatrixFromQuaternion(quaternion_xyzw)).reshape(3, 3)
    T[:3, 3] = position
    return T


def obstacles_from_pybullet(client: int, body_ids: list[int]) -> list[Obstacle]:
    """The collision shapes of the bases of `body_ids` (static bodies), in the world frame."""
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

    def in_collision(self, q: np.ndarray) -> bool:
        if self.n_obstacles == 0:
            return False
        return bool(pin.computeCollisions(self.model, self.data, self.geometry,
                                          self.geometry_data, q, True))

    def min_distance(self, q: np.ndarray) -> float:
        """Smallest distance (m) between the arm and an obstacle; negative when penetrating."""
        if self.n_obstacles == 0:
            return float("inf")
        pin.computeDistances(self.model, self.data, self.geometry, self.geometry_data, q)
        return min(r.min_distance for r in self.geometry_data.distanceResults)
