"""The picking cell: a table, a source bin (tote), a destination bin, a cardboard box and the arm's
base. The world frame has its origin on the table top at the arm's base, x pointing away from the
arm towards the source bin, z up. All lengths are in metres.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb


@dataclass(frozen=True)
class Container:
    """An open box: inner size (x, y) and wall height, centred at `center` on the table top."""

    name: str
    center_xy: tuple[float, float]  # m, world frame
    inner_size_xy: tuple[float, float]  # m
    wall_height: float  # m, from the table top to the rim
    wall_thickness: float = 0.01  # m, also the floor's thickness
    rgba: tuple[float, float, float, float] = (0.3, 0.4, 0.6, 1.0)
    # Walls leaning outward by this angle from vertical, as a stackable tote's do; their inner
    # faces meet the floor at `inner_size_xy`, the opening at the rim is wider.
    draft_deg: float = 0.0

    @property
    def floor_z(self) -> float:
        """Height of the inner floor surface (m)."""
        return self.wall_thickness

    @property
    def rim_z(self) -> float:
        return self.wall_height

    def inner_bounds(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the inner volume in world x, y, shrunk by `margin` (m) on every side."""
        c = np.asarray(self.center_xy)
        half = np.asarray(self.inner_size_xy) / 2 - margin
        return c - half, c + half

    def contains_xy(self, xy: np.ndarray, margin: float = 0.0) -> bool:
        lo, hi = self.inner_bounds(margin)
        return bool(np.all(xy >= lo) and np.all(xy <= hi))


@dataclass(frozen=True)
class CellLayout:
    """Where everything stands. The defaults put all three containers in reach of a Panda mounted
    at the origin with a top-down suction approach."""

    table_size_xy: tuple[float, float] = (1.4, 1.6)  # m
    table_center_xy: tuple[float, float] = (0.3, 0.0)  # m
    table_thickness: float = 0.05  # m, its top is at z = 0
    # The source bin's walls lean out 3°: between vertical walls, a book turned across the bin
    # (its diagonal longer than the bin is wide) could settle pressed into both, held by the
    # solver with hundreds of newtons; drafted walls hold it with a few, as a tote would.
    source_bin: Container = Container(
        "source_bin", (0.50, 0.0), (0.42, 0.32), 0.14, rgba=(0.25, 0.35, 0.55, 1.0),
        draft_deg=3.0)
    destination_bin: Container = Container(
        "destination_bin", (0.05, 0.50), (0.36, 0.28), 0.12, rgba=(0.55, 0.25, 0.25, 1.0))
    cardboard_box: Container = Container(
        "cardboard_box", (0.05, -0.50), (0.30, 0.24), 0.16, wall_thickness=0.006,
        rgba=(0.62, 0.47, 0.30, 1.0))
    arm_base_xy: tuple[float, float] = (0.0, 0.0)  # m: the Panda's link0 origin, on the table top
    arm_base_pedestal_size: tuple[float, float, float] = (0.2, 0.2, 0.0)  # m; zero height: on the table

    @property
    def containers(self) -> tuple[Container, Container, Container]:
        return (self.source_bin, self.destination_bin, self.cardboard_box)

    @property
    def arm_base_pose(self) -> np.ndarray:
        """4×4 world-from-arm-base transform."""
        pose = np.eye(4)
        pose[:2, 3] = self.arm_base_xy
        return pose


def _container_parts(box: Container) -> tuple[list[list[float]], list[list[float]],
                                              list[tuple[float, ...]]]:
    """Half extents, centre offsets (relative to the container's floor centre on the table) and
    orientations (quaternions) of the floor and the four walls. A drafted wall is turned
    outward about its bottom inner edge, and long enough to close the corners it opens."""
    ix, iy = box.inner_size_xy
    t, h = box.wall_thickness, box.wall_height
    a = math.radians(box.draft_deg)
    lean = h * math.tan(a)  # how far the top of an inner face stands out
    length = h / math.cos(a)  # along the wall, from the table to the rim
    # the wall's middle: half its length up its inner face, half its thickness outward
    out = (length / 2) * math.sin(a) + (t / 2) * math.cos(a)
    up = (length / 2) * math.cos(a) - (t / 2) * math.sin(a)
    half = [
        [ix / 2 + t, iy / 2 + t, t / 2],  # floor
        [t / 2, iy / 2 + t + lean, length / 2], [t / 2, iy / 2 + t + lean, length / 2],  # -x, +x
        [ix / 2 + lean, t / 2, length / 2], [ix / 2 + lean, t / 2, length / 2],  # -y, +y
    ]
    pos = [[0, 0, t / 2], [-(ix / 2 + out), 0, up], [ix / 2 + out, 0, up],
           [0, -(iy / 2 + out), up], [0, iy / 2 + out, up]]
    orn = [(0.0, 0.0, 0.0)] + [(0.0, -a, 0.0), (0.0, a, 0.0), (a, 0.0, 0.0), (-a, 0.0, 0.0)]
    return half, pos, [tuple(pb.getQuaternionFromEuler(e)) for e in orn]


@dataclass
class Cell:
    """The static bodies of the cell in one pybullet client. Body ids are those of that client."""

    client: int
    layout: CellLayout = field(default_factory=CellLayout)
    table_id: int = -1
    container_ids: dict[str, int] = field(default_factory=dict)

    @classmethod
    def build(cls, client: int, layout: CellLayout | None = None) -> "Cell":
        cell = cls(client, layout or CellLayout())
        cell._build()
        return cell

    def _build(self) -> None:
        lay = self.layout
        half = [lay.table_size_xy[0] / 2, lay.table_size_xy[1] / 2, lay.table_thickness / 2]
        pos = [lay.table_center_xy[0], lay.table_center_xy[1], -lay.table_thickness / 2]
        self.table_id = self._static_body([half], [[0, 0, 0]], pos, (0.78, 0.76, 0.72, 1.0))
        for box in lay.containers:
            halves, offsets, turns = _container_parts(box)
            self.container_ids[box.name] = self._static_body(
                halves, offsets, [*box.center_xy, 0.0], box.rgba, turns)

    def _static_body(self, halves, offsets, position, rgba, turns=None) -> int:
        n = len(halves)
        turns = turns or [(0.0, 0.0, 0.0, 1.0)] * n
        col = pb.createCollisionShapeArray(
            [pb.GEOM_BOX] * n, halfExtents=halves, collisionFramePositions=offsets,
            collisionFrameOrientations=turns, physicsClientId=self.client)
        vis = pb.createVisualShapeArray(
            [pb.GEOM_BOX] * n, halfExtents=halves, visualFramePositions=offsets,
            visualFrameOrientations=turns, rgbaColors=[list(rgba)] * n,
            physicsClientId=self.client)
        body = pb.createMultiBody(0.0, col, vis, basePosition=position,
                                  physicsClientId=self.client)
        pb.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=self.client)
        return body

    @property
    def static_ids(self) -> list[int]:
        """The table and the containers: what the arm must not hit."""
        return [self.table_id, *self.container_ids.values()]
