"""Faults of the cell: what a real camera and real objects do that the simulator's defaults do
not. A fault changes what the planner sees or how the world behaves, never what the planner is
told: the depth image it reads has noise and holes, the camera pose it is given is off by a
calibration error, and masses, friction and the vacuum differ from the catalog's and the cup's
settings, which the planner still uses.

    Faults.parse("depth_noise=0.002,extrinsics_mm=5")   # ValueError naming what is valid

Every random draw comes from a generator seeded by the episode's seed.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from scenes.observation import rotation_about

# name -> (what it is, its neutral value, its valid range)
FAULTS: dict[str, tuple[str, float, tuple[float, float]]] = {
    "depth_noise": ("m, standard deviation of Gaussian noise on every depth pixel", 0.0,
                    (0.0, 0.05)),
    "depth_holes": ("share of the depth pixels lost, mostly at edges and on dark surfaces", 0.0,
                    (0.0, 0.5)),
    "extrinsics_mm": ("mm, how far the camera is from where the planner is told", 0.0,
                      (0.0, 50.0)),
    "extrinsics_deg": ("degrees, how far it is turned from where the planner is told", 0.0,
                       (0.0, 10.0)),
    "mass_scale": ("the objects' masses, relative to the catalog's", 1.0, (0.1, 10.0)),
    "friction_scale": ("the objects' friction, relative to the catalog's", 1.0, (0.1, 10.0)),
    "vacuum_scale": ("the cup's holding force and peel moment, relative to its settings", 1.0,
                     (0.1, 10.0)),
}
EDGE_M = 0.01  # a depth step this large between neighbours is an edge
DARK = 60  # mean RGB below which a surface is dark
EDGE_WEIGHT, DARK_WEIGHT = 10.0, 5.0  # how much likelier a hole is there than elsewhere


@dataclass(frozen=True)
class Faults:
    depth_noise: float = 0.0
    depth_holes: float = 0.0
    extrinsics_mm: float = 0.0
    extrinsics_deg: float = 0.0
    mass_scale: float = 1.0
    friction_scale: float = 1.0
    vacuum_scale: float = 1.0

    @classmethod
    def parse(cls, text: str | None) -> "Faults":
        """`name=value` pairs joined by commas ("" or "none": no fault); ValueError, in one
        line naming the valid names or range, for anything else."""
        if text is None or text.strip() in ("", "none"):
            return cls()
        values = {}
        for item in text.split(","):
            name, sep, value = item.partition("=")
            name = name.strip()
            if name not in FAULTS:
                raise ValueError(f"unknown fault {name!r}; valid: {', '.join(FAULTS)}")
            if not sep:
                raise ValueError(f"fault {name} needs a value: {name}=VALUE")
            try:
                v = float(value)
            except ValueError:
                raise ValueError(f"fault {name} takes a number, got {value.strip()!r}") from None
            lo, hi = FAULTS[name][2]
            if not lo <= v <= hi:
                raise ValueError(f"fault {name} must lie in {lo:g}..{hi:g} "
                                 f"({FAULTS[name][0]}), got {v:g}")
            if name in values:
                raise ValueError(f"fault {name} is given twice")
            values[name] = v
        return replace(cls(), **values)

    def text(self) -> str:
        """The faults that differ from none, as `parse` reads them ("none" when there are none)."""
        items = [f"{f.name}={getattr(self, f.name):g}" for f in fields(self)
                 if getattr(self, f.name) != FAULTS[f.name][1]]
        return ",".join(items) or "none"

    @property
    def camera(self) -> bool:
        return bool(self.depth_noise or self.depth_holes or self.extrinsics_mm
                    or self.extrinsics_deg)


def faulty_depth(depth: np.ndarray, rgb: np.ndarray, faults: Faults,
                 rng: np.random.Generator) -> np.ndarray:
    """The depth image as a structured-light camera gives it: Gaussian noise on every pixel,
    and holes (0, no reading) on `depth_holes` of them, drawn EDGE_WEIGHT times likelier at
    depth edges and DARK_WEIGHT times on dark surfaces than elsewhere."""
    out = np.array(depth, dtype=np.float32, copy=True)
    if faults.depth_noise > 0:
        out += rng.normal(0.0, faults.depth_noise, out.shape).astype(np.float32)
    if faults.depth_holes > 0:
        weight = 1.0 + EDGE_WEIGHT * depth_edges(depth) + DARK_WEIGHT * (rgb.mean(axis=2) < DARK)
        p = (weight / weight.sum()).ravel()
        n = int(round(faults.depth_holes * out.size))
        lost = rng.choice(out.size, size=n, replace=False, p=p)
        out.ravel()[lost] = 0.0
    return out


def depth_edges(depth: np.ndarray) -> np.ndarray:
    """Pixels with a neighbour more than EDGE_M nearer or farther."""
    d = np.asarray(depth, dtype=np.float64)
    edge = np.zeros(d.shape, bool)
    dy = np.abs(np.diff(d, axis=0)) > EDGE_M
    dx = np.abs(np.diff(d, axis=1)) > EDGE_M
    edge[1:] |= dy
    edge[:-1] |= dy
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    return edge


def calibration_error(faults: Faults, rng: np.random.Generator) -> np.ndarray:
    """A 4×4 rigid offset, `extrinsics_mm` along a random direction and `extrinsics_deg` about
    a random axis: the camera's true pose is the believed one times this."""
    T = np.eye(4)
    if faults.extrinsics_deg > 0:
        T[:3, :3] = rotation_about(_unit(rng.normal(size=3)), np.radians(faults.extrinsics_deg))
    if faults.extrinsics_mm > 0:
        T[:3, 3] = _unit(rng.normal(size=3)) * faults.extrinsics_mm / 1000.0
    return T


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class FaultyView:
    """A world whose camera has the camera faults: `observe()` gives the depth image with noise
    and holes, and the pose the planner believes the camera has (off by the calibration error,
    drawn once: a calibration is wrong the same way every frame). The truth beside it is the
    world's, for the oracle and the outcomes. Everything else is the world's own."""

    def __init__(self, world, faults: Faults, rng: np.random.Generator):
        self.world, self.faults, self.rng = world, faults, rng
        self.believed_from_true = np.linalg.inv(calibration_error(faults, rng))

    def observe(self, *args, **kwargs):
        obs = self.world.observe(*args, **kwargs)
        obs.depth = faulty_depth(obs.depth, obs.rgb, self.faults, self.rng)
        obs.cam_pose = obs.cam_pose @ self.believed_from_true
        return obs

    def __getattr__(self, name):
        return getattr(self.world, name)
