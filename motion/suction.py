"""A simulated suction cup at the tip of the arm.

The cup seals on a dynamic body when it touches it with the cup's axis within `max_tilt_deg` of
the surface normal, its lip lies on the body all round (not over an edge, not on a body smaller
than the cup or too tightly curved), and the body can be sealed on (porous or mesh objects
cannot). A seal is a fixed
pybullet constraint from the cup to the body at the contact point, whose force is limited to the
vacuum's capacity: a body heavier than that, or one held back by others, slides off the cup. When
the grasp point has drifted more than `drop_drift_m` from the cup, or the moment about it exceeded
what the cup's rim can resist (it peels) for `peel_time_s`, the seal breaks and the constraint is
removed. Nothing is scripted: what the body does while held, and what it drags along, is physics.

The cup has two concentric lips, each with its own valve, chosen per pick: the outer lip ("large",
the whole cup) and an inner one ("small") flush with it, which seals on a face narrower than the
cup (a box on its side, a pencil box on edge) where the outer lip leaks over the edges. The same
pressure acts over the smaller area, so the inner lip holds less and peels sooner.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from motion.robot import RobotBody, quaternion_xyzw


from motion.cups import CUPS, LARGE, SMALL, SuctionSettings  # noqa: F401  (its lips)


SEAL_STANDOFF_M = 0.0005  # where a sealed body is held: this far off the cup's face


@dataclass(frozen=True)
class SuctionEvent:
    """What changed in one step: a seal made, or a seal lost (and why)."""

    kind: str  # "sealed", "dropped", "peeled", "released"
    body: int


class SuctionGripper:
    """The suction cup of one arm in one pybullet client."""

    def __init__(self, client: int, arm: RobotBody,
                 can_seal: Callable[[int], bool] | None = None,
                 settings: SuctionSettings | None = None, time_step: float | None = None):
        self.client = client
        self.arm = arm
        self.can_seal = can_seal or (lambda body: True)
        self.settings = settings or SuctionSettings()
        self.time_step = time_step if time_step is not None else float(
            pb.getPhysicsEngineParameters(physicsClientId=client)["fixedTimeStep"])
        self.active = False  # vacuum on
        self.cup = LARGE  # the lip whose valve is open
        self._zone = self.settings
        self._constraint: int | None = None
        self._body: int | None = None
        self._cup_point = np.zeros(3)  # the grasp point in the cup link's inertial frame
        self._body_point = np.zeros(3)  # and in the body's base inertial frame
        self._over_moment_s = 0.0
        self._lost: int | None = None  # a body whose seal broke, until the cup leaves it
        # a point-like shape to measure the lip's distance to a surface
        self._probe = pb.createCollisionShape(pb.GEOM_SPHERE, radius=1e-4,
                                              physicsClientId=client)

    # State -----------------------------------------------------------------------------------
    @property
    def grasped(self) -> int | None:
        """The body held by the seal, or None."""
        return self._body

    def activate(self, cup: str = LARGE) -> SuctionEvent | None:
        """Turn the vacuum on through one lip (`CUPS`); seal at once if the cup touches a
        suitable surface."""
        self._zone = self.settings.zone(cup)
        self.cup, self.active = cup, True
        return self._try_seal()

    def release(self) -> SuctionEvent | None:
        """Turn the vacuum off and let go."""
        self.active = False
        if self._body is None:
            return None
        return self._drop("released")

    def step(self) -> SuctionEvent | None:
        """Call after every simulation step: seals on contact while the vacuum is on, and breaks
        a seal that has drifted or peeled."""
        if not self.active:
            return None
        if self._body is None:
            return self._try_seal()
        if self.drift() > self.settings.drop_drift_m:
            return self._drop("dropped")
        limit = self._zone.max_moment_nm
        if limit is not None and self._hangs_free():
            # only a freely hanging body: while it also rests on something, the solver shares the
            # load between the seal and the contacts arbitrarily
            moment = np.asarray(pb.getConstraintState(self._constraint,
                                                      physicsClientId=self.client)[3:6])
            if np.linalg.norm(moment) > limit:
                self._over_moment_s += self.time_step
                if self._over_moment_s >= self.settings.peel_time_s - 1e-12:
                    return self._drop("peeled")
            else:
                self._over_moment_s = 0.0
        return None

    def _hangs_free(self) -> bool:
        """Does the held body touch nothing but the arm?"""
        for c in pb.getContactPoints(bodyA=self._body, physicsClientId=self.client):
            if c[2] != self.arm.body_id and c[8] <= self.settings.touch_distance_m:
                return False
        return True

    def drift(self) -> float:
        """Distance (m) between the grasp point on the cup and on the body."""
        if self._body is None:
            return 0.0
        cup = self._link_frame(self.arm.body_id, self.arm.cup_link)
        body = self._link_frame(self._body, -1)
        return float(np.linalg.norm(_apply(cup, self._cup_point) - _apply(body, self._body_point)))

    # Geometry of the cup ---------------------------------------------------------------------
    def tip_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, axis) of the cup's face centre in the world; the axis points outwards."""
        state = pb.getLinkState(self.arm.body_id, self.arm.tip_link,
                                computeForwardKinematics=True, physicsClientId=self.client)
        R = np.asarray(pb.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        return np.asarray(state[4]), R[:, 2]

    def contacts(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(body, point on the body, normal out of the body) of every contact of the cup.
        pybullet also reports points within its contact margin; only those closer than
        touch_distance_m count as touching."""
        points = pb.getContactPoints(bodyA=self.arm.body_id, linkIndexA=self.arm.cup_link,
                                     physicsClientId=self.client)
        d = self.settings.touch_distance_m
        return [(c[2], np.asarray(c[6]), np.asarray(c[7])) for c in points if c[8] <= d]

    def sealable_contact(self) -> tuple[int, np.ndarray] | None:
        """The contact a seal would form on: on the cup's face, on a dynamic body that can be
        sealed, with the surface normal within max_tilt_deg of the cup's axis."""
        s = self.settings
        tip, axis = self.tip_frame()
        cos_max = math.cos(math.radians(s.max_tilt_deg))
        best = None
        for body, point, normal in self.contacts():
            if body == self.arm.body_id or not self._dynamic(body) or not self.can_seal(body):
                continue
            offset = point - tip
            along = float(offset @ axis)
            radial = float(np.linalg.norm(offset - along * axis))
            if abs(along) > s.face_depth_m or radial > s.cup_radius_m + 1e-3:
                continue  # on the side of the cup or the tube, not its face
            if float(-normal @ axis) < cos_max:
                continue  # too tilted for the lip to seal
            if best is None or radial < best[0]:
                best = (radial, body, point, normal)
        if best is None:
            return None
        _, body, point, normal = best
        # The lip is a circle about the cup's axis, wherever on the face the first contact is:
        # centre it where the axis meets the surface's tangent plane.
        t = float((point - tip) @ normal) / float(axis @ normal)
        if not self.lip_on(body, tip + t * axis, normal):
            return None
        return body, point

    def lip_on(self, body: int, point: np.ndarray, normal: np.ndarray) -> bool:
        """Would the lip lie on `body` all round? Points on a circle about `point` (where the cup's
        axis meets the surface), in the surface's tangent plane there (a compliant lip follows the tilt, which max_tilt_deg
        bounds), must each be within lip_gap_m of the body: not over an edge, not beyond a body
        smaller than the cup, not off a tightly curved surface."""
        s = self._zone
        n = normal / np.linalg.norm(normal)
        ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(n, ref)
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        rho = s.lip_circle_m
        for k in range(s.lip_points):
            angle = 2.0 * math.pi * k / s.lip_points
            probe = point + rho * (math.cos(angle) * u + math.sin(angle) * v)
            near = pb.getClosestPoints(bodyA=body, bodyB=-1, distance=s.lip_gap_m,
                                       collisionShapeB=self._probe,
                                       collisionShapePositionB=probe.tolist(),
                                       physicsClientId=self.client)
            if not near:
                return False
        return True

    # Internals ---------------------------------------------------------------------------------
    def _dynamic(self, body: int) -> bool:
        return pb.getDynamicsInfo(body, -1, physicsClientId=self.client)[0] > 0.0

    def _link_frame(self, body: int, link: int) -> tuple[np.ndarray, np.ndarray]:
        """Pose (position, rotation) of a link's inertial frame, which pybullet's constraint
        frames are relative to (the base's too)."""
        if link < 0:
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
        else:
            pos, orn = pb.getLinkState(body, link, computeForwardKinematics=True,
                                       physicsClientId=self.client)[:2]
        return np.asarray(pos), np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)

    def _try_seal(self) -> SuctionEvent | None:
        if self._body is not None:
            return None
        if self._lost is not None and all(c[0] != self._lost for c in self.contacts()):
            self._lost = None  # the cup has left the body it lost: it may seal on it again
        found = self.sealable_contact()
        if found is None or found[0] == self._lost:
            return None
        body, point = found
        _, axis = self.tip_frame()
        cup_p, cup_R = self._link_frame(self.arm.body_id, self.arm.cup_link)
        body_p, body_R = self._link_frame(body, -1)
        # The seal holds the body SEAL_STANDOFF_M off the cup's face, along its axis, not where
        # the first touch found it: that pose lies a step's travel into the cup, and the
        # solver, pushing the two apart while the constraint holds them there, loaded the seal
        # with several times the body's weight, and with moments that peeled it.
        self._cup_point = cup_R.T @ (point + SEAL_STANDOFF_M * axis - cup_p)
        self._body_point = body_R.T @ (point - body_p)
        # keep the present relative orientation: parent frame rotation = cup_Rᵀ·body_R
        rel = quaternion_xyzw(cup_R.T @ body_R)
        cid = pb.createConstraint(
            self.arm.body_id, self.arm.cup_link, body, -1, pb.JOINT_FIXED, [0, 0, 0],
            parentFramePosition=self._cup_point.tolist(),
            childFramePosition=self._body_point.tolist(),
            parentFrameOrientation=rel, childFrameOrientation=[0, 0, 0, 1],
            physicsClientId=self.client)
        pb.changeConstraint(cid, maxForce=self._zone.max_force_n, physicsClientId=self.client)
        self._constraint, self._body = cid, body
        self._over_moment_s = 0.0
        return SuctionEvent("sealed", body)

    def _drop(self, kind: str) -> SuctionEvent:
        body = self._body
        pb.removeConstraint(self._constraint, physicsClientId=self.client)
        self._constraint, self._body = None, None
        self._lost = body if kind in ("dropped", "peeled") else None
        return SuctionEvent(kind, body)


def _apply(frame: tuple[np.ndarray, np.ndarray], point: np.ndarray) -> np.ndarray:
    return frame[0] + frame[1] @ point
