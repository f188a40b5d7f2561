"""Closed-form inverse kinematics of the Panda's arm for a given q7, used to seed the numerical
solver's restarts.

The Panda's structure makes this possible (the geometric argument of He and Liu, "Analytical
Inverse Kinematics for Franka Emika Panda", 2021): joints 1, 2 and 3 meet at the shoulder S; joints
5 and 6 meet at the wrist W; joint 7 is offset from W by a fixed length. Fixing q7 fixes W and the
axis of joint 6. |SW| then fixes q4 (the elbow is a planar two-link chain with offsets); the axis of
joint 5 must be perpendicular to joint 6's and make a known angle with WS (two choices); that fixes
the elbow's plane and so the frames 3 and 4, from which q5, q6 and the shoulder's Z-Y-Z angles
(q1, q2, q3, two choices) follow. Up to four solutions per q7 (eight if two elbow angles fit the
limits). All lengths are read from the Pinocchio model; the frame conventions are checked there.

Plain Python floats are used on purpose: for 3-vectors they are several times faster than numpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin

_EPS = 1e-9


@dataclass(frozen=True)
class PandaGeometry:
    d1: float  # base to shoulder along z0
    d3: float  # shoulder to joint 3's origin along the upper arm (z3)
    a3: float  # joint 4's offset along x3
    a4: float  # joint 5's offset along x4 (negative on the Panda)
    d5: float  # joint 5's offset along y4 (the forearm, z5)
    a6: float  # joint 7's offset from the wrist along x6
    tip_in_7: np.ndarray  # 4×4 placement of the tool tip in frame 7

    @classmethod
    def from_model(cls, model: pin.Model, tip_frame_id: int) -> "PandaGeometry":
        P = [model.jointPlacements[i] for i in range(model.njoints)]
        expected_rpy = [0, 0, -1, 1, 1, -1, 1, 1]  # multiples of π/2 about x, joints 1..7
        for i in range(1, 8):
            R = pin.rpy.rpyToMatrix(expected_rpy[i] * math.pi / 2, 0.0, 0.0)
            if not np.allclose(P[i].rotation, R, atol=1e-9):
                raise ValueError(f"joint {i} of the model is not the Panda's: the closed form "
                                 "does not apply")
        frame = model.frames[tip_frame_id]
        if frame.parentJoint != 7:
            raise ValueError("the tip frame must be attached to joint 7")
        return cls(d1=float(P[1].translation[2]), d3=float(-P[3].translation[1]),
                   a3=float(P[4].translation[0]), a4=float(P[5].translation[0]),
                   d5=float(P[5].translation[1]), a6=float(P[7].translation[0]),
                   tip_in_7=frame.placement.homogeneous.copy())


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PandaClosedForm:
    """All arm configurations reaching one tip pose for one value of q7."""

    def __init__(self, geometry: PandaGeometry, q_min: np.ndarray, q_max: np.ndarray):
        g = self.g = geometry
        self.q_min = [float(v) for v in q_min]
        self.q_max = [float(v) for v in q_max]
        self.seven_in_tip = np.linalg.inv(g.tip_in_7)
        # The elbow as a planar chain in frame 3's (x, z) plane, origin at the shoulder:
        # S→O4 = u, O4→W = Rot(q4)·v0, so |SW|² = |u|² + |v0|² + 2·ρ·cos(q4 − γ).
        ux, uz, vx, vz = g.a3, g.d3, g.a4, g.d5
        A = ux * vx + uz * vz
        B = -ux * vz + uz * vx
        self._rho = math.hypot(A, B)
        self._gamma = math.atan2(B, A)
        self._uv2 = ux * ux + uz * uz + vx * vx + vz * vz

    @staticmethod
    def split(T7: np.ndarray) -> tuple[list[list[float]], list[float]]:
        """(rotation rows, translation) as Python floats, for repeated solves."""
        return T7[:3, :3].tolist(), T7[:3, 3].tolist()

    def frame7(self, target: np.ndarray) -> np.ndarray:
        """Pose of frame 7 (base frame) that puts the tip at `target`."""
        return target @ self.seven_in_tip

    def solve(self, T7, q7: float, check_q7: bool = True) -> list[list[float]]:
        """Joint vectors inside the limits with frame 7 at T7 (base frame; a 4×4 array or the
        lists of `split`) and joint 7 at q7 (which may lie outside its limits when not
        check_q7)."""
        lo, hi = self.q_min, self.q_max
        if check_q7 and not lo[6] <= q7 <= hi[6]:
            return []
        wrist = self._wrist(*(self.split(T7) if isinstance(T7, np.ndarray) else T7), q7)
        if wrist is None:
            return []
        solutions: list[list[float]] = []
        for q4 in (_wrap(self._gamma + wrist.acos_k), _wrap(self._gamma - wrist.acos_k)):
            if lo[3] <= q4 <= hi[3]:
                c4, s4 = math.cos(q4), math.sin(q4)
                for q5, q6, x4, y4, z4 in self._forearm(wrist, c4, s4):
                    solutions += [[q1, q2, q3, q4, q5, q6, q7]
                                  for q1, q2, q3 in self._shoulder(x4, y4, z4, c4, s4)]
        return solutions

    def _wrist(self, R7, O7, q7: float) -> "_Wrist | None":
        """Where the wrist W is, for frame 7 at (R7, O7) and joint 7 at q7: the axes x6 and z6,
        the unit vector d from W to the shoulder, the plane ⟂ z6 (e_a, e_b: z5 lies in it) and
        the elbow's arccos; None when W is out of the elbow's reach."""
        g = self.g
        c7, s7 = math.cos(q7), math.sin(q7)
        # x6 = R7·(c7, −s7, 0), z6 = R7·(s7, c7, 0); W = O7 − a6·x6
        r0, r1, r2 = R7
        x6 = (r0[0] * c7 - r0[1] * s7, r1[0] * c7 - r1[1] * s7, r2[0] * c7 - r2[1] * s7)
        z6 = (r0[0] * s7 + r0[1] * c7, r1[0] * s7 + r1[1] * c7, r2[0] * s7 + r2[1] * c7)
        SW = (O7[0] - g.a6 * x6[0], O7[1] - g.a6 * x6[1], O7[2] - g.a6 * x6[2] - g.d1)
        L2 = _dot(SW, SW)
        L = math.sqrt(L2)
        if L < _EPS:
            return None
        k = (L2 - self._uv2) / (2.0 * self._rho)
        if abs(k) > 1.0:
            return None
        d = (-SW[0] / L, -SW[1] / L, -SW[2] / L)  # unit W→S
        dz = _dot(d, z6)
        p = (d[0] - dz * z6[0], d[1] - dz * z6[1], d[2] - dz * z6[2])
        pn = math.sqrt(max(1.0 - dz * dz, 0.0))
        if pn < 1e-7:
            return None
        e_a = (p[0] / pn, p[1] / pn, p[2] / pn)
        return _Wrist(x6, z6, d, e_a, _cross(z6, e_a), pn, math.acos(k))

    def _forearm(self, w: "_Wrist", c4: float, s4: float):
        """(q5, q6, x4, y4, z4) inside the limits for the elbow angle q4 (its cosine and sine):
        z5 = y4 makes the elbow's known angle with d, in the plane ⟂ z6 (two choices)."""
        g, lo, hi = self.g, self.q_min, self.q_max
        # in frame 3's (x, z) plane: W = u + Rot(q4)·v0, z5 = y4 = (−s4, c4)
        wx = g.a3 + g.a4 * c4 - g.d5 * s4
        wz = g.d3 + g.a4 * s4 + g.d5 * c4
        wn = math.hypot(wx, wz)
        d2x, d2z = -wx / wn, -wz / wn
        cos_b = d2x * -s4 + d2z * c4
        cross_b = d2x * c4 - d2z * -s4  # d2 × z5 in the plane: the sign of z4 = d × z5
        cos_phi = cos_b / w.pn
        if abs(cos_phi) > 1.0 or abs(cross_b) < 1e-9:
            return
        e_a, e_b, d, x6, z6 = w.e_a, w.e_b, w.d, w.x6, w.z6
        sin_abs = math.sqrt(1.0 - cos_phi * cos_phi)
        for sin_phi in ((sin_abs, -sin_abs) if sin_abs > 1e-12 else (0.0,)):
            z5 = (cos_phi * e_a[0] + sin_phi * e_b[0], cos_phi * e_a[1] + sin_phi * e_b[1],
                  cos_phi * e_a[2] + sin_phi * e_b[2])
            dxz = _cross(d, z5)
            z4 = (dxz[0] / cross_b, dxz[1] / cross_b, dxz[2] / cross_b)
            y4 = z5
            x4 = _cross(y4, z4)
            # q5: z6 in frame 4 is (sin q5, 0, cos q5)
            q5 = math.atan2(_dot(x4, z6), _dot(z4, z6))
            if not lo[4] <= q5 <= hi[4]:
                continue
            # frame 5 = frame 4·Rx(−π/2)·Rz(q5): x5 = c5·x4 − s5·z4, z5 = y4
            c5, s5 = math.cos(q5), math.sin(q5)
            x5 = (c5 * x4[0] - s5 * z4[0], c5 * x4[1] - s5 * z4[1], c5 * x4[2] - s5 * z4[2])
            # q6: x6 in frame 5 is (cos q6, 0, sin q6)
            q6 = math.atan2(_dot(z5, x6), _dot(x5, x6))
            if q6 < lo[5]:  # joint 6's range reaches past π
                q6 += 2.0 * math.pi
            if lo[5] <= q6 <= hi[5]:
                yield q5, q6, x4, y4, z4

    def _shoulder(self, x4, y4, z4, c4: float, s4: float) -> list[tuple[float, float, float]]:
        """(q1, q2, q3) inside the limits that put frame 4 at (x4, y4, z4), for the elbow angle
        q4 (its cosine and sine): the shoulder's Z-Y-Z angles of frame 3 (two choices)."""
        lo, hi = self.q_min, self.q_max
        # frame 3 = frame 4·Rz(−q4)·Rx(−π/2): x3 = c4·x4 − s4·y4, z3 = s4·x4 + c4·y4,
        # y3 = −z4
        x3_z = c4 * x4[2] - s4 * y4[2]
        z3 = (s4 * x4[0] + c4 * y4[0], s4 * x4[1] + c4 * y4[1], s4 * x4[2] + c4 * y4[2])
        # R3 = Rz(q1)·Ry(q2)·Rz(q3): R3[:, 2] = z3, R3[2, :] = (x3_z, y3_z, z3_z)
        sb = math.hypot(z3[0], z3[1])
        angles = []
        for sign in (1.0, -1.0):
            q2 = math.atan2(sign * sb, z3[2])
            if not lo[1] <= q2 <= hi[1]:
                continue
            q1 = math.atan2(sign * z3[1], sign * z3[0])
            q3 = math.atan2(sign * -z4[2], sign * -x3_z)
            if lo[0] <= q1 <= hi[0] and lo[2] <= q3 <= hi[2]:
                angles.append((q1, q2, q3))
        return angles


class _Wrist(NamedTuple):
    x6: tuple
    z6: tuple
    d: tuple  # unit W→S
    e_a: tuple  # the plane ⟂ z6 that holds z5, e_a along d's part in it
    e_b: tuple
    pn: float  # the length of d's part in that plane
    acos_k: float  # the elbow's angle about γ
