"""The suction cup's two lips, by name: the outer one (the whole cup) and the inner one; and the
cup's settings, which the planner sizes its searches by and the simulated cup acts on."""
from __future__ import annotations

from dataclasses import dataclass, replace

LARGE, SMALL = "large", "small"
CUPS = (LARGE, SMALL)


@dataclass(frozen=True)
class SuctionSettings:
    # Holding force of the vacuum (N): a pressure difference of about 26 kPa over the cup's 1.9 cm
    # radius, the order of the high-flow blowers of bin-picking cells.
    max_force_n: float = 30.0
    cup_radius_m: float = 0.019  # as in assets/suction_tool.urdf
    max_tilt_deg: float = 20.0  # largest angle between the cup's axis and the surface normal
    drop_drift_m: float = 0.01  # the seal breaks when the grasp point drifts this far
    # Moment (N·m) about the grasp point beyond which the cup peels: the force acting at the rim.
    # None: no peeling.
    max_moment_nm: float | None = 30.0 * 0.019
    peel_time_s: float = 0.05  # the moment must exceed the limit this long (not one solver spike)
    face_depth_m: float = 0.006  # a contact within this distance of the cup's face is on the face
    # The lip must lie on the surface all round: points on a circle of lip_radius_fraction × the
    # cup's radius about the contact, in the surface's tangent plane, must all be within lip_gap_m
    # of the body (the lip's compliance), or the cup leaks (over an edge, on a body smaller than
    # the cup, on a tightly curved surface).
    lip_points: int = 8
    lip_radius_fraction: float = 0.9
    lip_gap_m: float = 0.005
    touch_distance_m: float = 2e-4  # a contact point this close (or penetrating) is a touch
    # The inner lip's radius (m); the physical face stays the outer cup's.
    inner_radius_m: float = 0.011
    # the lip that seals: the outer one (None: the cup's radius) or, in zone("small"), the inner
    lip_radius_m: float | None = None

    def zone(self, cup: str) -> "SuctionSettings":
        """The settings of one lip: the inner one seals over its own radius, with the force and
        peel moment of the same pressure over its smaller area. ValueError naming the valid
        cups for another name."""
        if cup == LARGE:
            return self
        if cup != SMALL:
            raise ValueError(f"unknown cup {cup!r}; valid: {', '.join(CUPS)}")
        share = (self.inner_radius_m / self.cup_radius_m) ** 2
        force = self.max_force_n * share
        return replace(self, max_force_n=force, lip_radius_m=self.inner_radius_m,
                       max_moment_nm=None if self.max_moment_nm is None
                       else force * self.inner_radius_m)

    @property
    def lip_circle_m(self) -> float:
        """Radius of the circle of lip points checked about the cup's axis."""
        return self.lip_radius_fraction * (self.lip_radius_m or self.cup_radius_m)
