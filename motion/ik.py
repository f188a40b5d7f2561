"""Inverse kinematics of one frame of a Pinocchio model by damped least squares.

Each attempt runs Newton steps `dq = Jᵀ (J Jᵀ + λ I)⁻¹ e` with λ growing with the squared error
(Levenberg-Marquardt style damping: well-conditioned far from the goal, quadratic convergence near
it). Joint limits are an active set: a joint whose step would cross its limit is stopped at the
limit and the step is solved again with the remaining joints. When an attempt stalls, the solver
restarts from the next seed. With `free_yaw` the rotation about the frame's z axis is left free:
the task has five rows (position and the two tilt components of the rotation error).
"""
from __future__ import annotations

from dataclasses import dataclass

import eigenpy
import numpy as np
import pinocchio as pin

_LWA = pin.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class IkSettings:
    accept_position_m: float = 1e-3  # a solution is returned only within these
    accept_angle_rad: float = float(np.deg2rad(1.0))
    converge_position_m: float = 1e-6  # iterate until this close (far inside the acceptance)
    converge_angle_rad: float = 1e-5
    iterations_per_attempt: int = 20
    max_attempts: int = 20  # Newton restarts from fixed seeds, the last resort
    damping: float = 0.03  # λ = damping · |e|² + damping_floor
    damping_floor: float = 1e-9
    max_step_rad: float = 1.5  # the largest joint step (norm) of one Newton step
    stall_window: int = 4  # an attempt stops when its squared error fell less than
    stall_ratio: float = 0.5  # this factor over the last stall_window iterations
    restart_q7_step_rad: float = 0.4  # the closed-form restarts sweep q7 on this grid first,
    restart_q7_min_step_rad: float = 0.05  # then on finer ones down to this step
    max_closed_form_candidates: int = 200  # closed-form solutions tried (each checked)
    restart_q7_pool: int = 2  # values of q7 whose solutions are ranked together first
    untwist_q2_rad: float = 0.35  # closed-form solutions with |q2| below this are untwisted
    local_radius_m: float = 0.10  # a target this close to fk(q_init), and within this angle,
    local_angle_rad: float = 0.6  # is first tracked by Newton steps from q_init


def yaw_about_z(R_from: np.ndarray, R_to: np.ndarray) -> float:
    """The angle ψ for which R_from · Rz(ψ) is closest to R_to (the best rotation about R_from's
    own z axis)."""
    A = R_from.T @ R_to
    return float(np.arctan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1]))


def rot_z(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class DlsSolver:
    """Damped-least-squares IK of `frame_id` (poses in the model's base frame)."""

    def __init__(self, model: pin.Model, frame_id: int, settings: IkSettings | None = None):
        self.model = model
        self.data = model.createData()
        self.frame_id = frame_id
        self.settings = settings or IkSettings()
        self.q_min = model.lowerPositionLimit.copy()
        self.q_max = model.upperPositionLimit.copy()
        self._eye5, self._eye6 = np.eye(5), np.eye(6)

    # One attempt ----------------------------------------------------------------------------
    def attempt(self, q: np.ndarray, p_t: np.ndarray, R_t: np.ndarray, free_yaw: bool,
                iterations: int) -> tuple[np.ndarray, bool, int]:
        """Newton steps from q. Returns (q, converged, iterations used)."""
        s = self.settings
        lo, hi = self.q_min, self.q_max
        tol_p2, tol_r2 = s.converge_position_m ** 2, s.converge_angle_rad ** 2
        tol2 = tol_p2 + tol_r2
        max_step2 = s.max_step_rad ** 2
        e = np.empty(5 if free_yaw else 6)
        history: list[float] = []
        for it in range(iterations):
            J = self._error(q, p_t, R_t, free_yaw, e)
            e2 = e.dot(e)
            if e2 < tol2:
                ep2 = e[:3].dot(e[:3])
                if ep2 < tol_p2 and e2 - ep2 < tol_r2:
                    return q, True, it
            # a stalled attempt (a joint limit, a singularity, a local minimum): give up early
            history.append(e2)
            if it >= s.stall_window and e2 > s.stall_ratio * history[it - s.stall_window]:
                return q, False, it
            dq = self._step(q, J, e, e2)
            n2 = dq.dot(dq)
            if n2 > max_step2:
                dq *= np.sqrt(max_step2 / n2)
            q = np.minimum(np.maximum(q + dq, lo), hi)
        return q, False, iterations

    def _error(self, q: np.ndarray, p_t: np.ndarray, R_t: np.ndarray, free_yaw: bool,
               e: np.ndarray) -> np.ndarray:
        """The tip's error at q written into `e` (position, then rotation: its tilt alone with
        a free yaw), and the Jacobian of its rows."""
        model, data, fid = self.model, self.data, self.frame_id
        J6 = pin.computeFrameJacobian(model, data, q, fid, _LWA)
        M = data.oMf[fid]
        R = M.rotation
        e[:3] = p_t - M.translation
        if not free_yaw:
            e[3:] = R @ pin.log3(R.T @ R_t)
            return J6
        # tilt error: the rotation taking the current z axis onto the target's, expressed in
        # the current x and y axes (the yaw row is dropped).
        z, z_t = R[:, 2], R_t[:, 2]
        axis = np.array([z[1] * z_t[2] - z[2] * z_t[1], z[2] * z_t[0] - z[0] * z_t[2],
                         z[0] * z_t[1] - z[1] * z_t[0]])  # z × z_t; np.cross is slow
        sin_a = np.sqrt(axis @ axis)
        angle = np.arctan2(sin_a, z @ z_t)
        w = axis * (angle / sin_a) if sin_a > 1e-12 else (
            np.zeros(3) if angle < 1.0 else R[:, 0] * angle)
        B = R[:, :2]
        e[3:] = B.T @ w
        return np.vstack((J6[:3], B.T @ J6[3:]))

    def _step(self, q: np.ndarray, J: np.ndarray, e: np.ndarray, e2: float) -> np.ndarray:
        """The damped least-squares step towards e; where it would cross a joint's limit, that
        joint goes to the limit and the others are solved for again (an active set)."""
        s = self.settings
        eye = self._eye5 if len(e) == 5 else self._eye6
        A = J.dot(J.T)
        A += (s.damping * e2 + s.damping_floor) * eye
        dq = J.T.dot(eigenpy.LLT(A).solve(e))
        q_new = q + dq
        q_lim = np.minimum(np.maximum(q_new, self.q_min), self.q_max)
        clipped = q_lim - q_new
        if clipped.dot(clipped) > 0.0:
            out = clipped != 0.0
            step_out = q_lim[out] - q[out]
            Jf = J.copy()
            Jf[:, out] = 0.0
            A = Jf.dot(Jf.T)
            A += (s.damping * e2 + s.damping_floor) * eye
            dq = Jf.T.dot(eigenpy.LLT(A).solve(e - J[:, out].dot(step_out)))
            dq[out] = step_out
        return dq

    # Errors of a candidate --------------------------------------------------------------------
    def errors(self, q: np.ndarray, p_t: np.ndarray, R_t: np.ndarray, free_yaw: bool
               ) -> tuple[float, float]:
        """(position error m, angle error rad) of q; with free_yaw the angle between z axes."""
        pin.framesForwardKinematics(self.model, self.data, q)
        M = self.data.oMf[self.frame_id]
        dp = float(np.linalg.norm(p_t - M.translation))
        if free_yaw:
            c = float(np.clip(M.rotation[:, 2] @ R_t[:, 2], -1.0, 1.0))
            return dp, float(np.arccos(c))
        return dp, float(np.linalg.norm(pin.log3(M.rotation.T @ R_t)))

    def acceptable(self, q: np.ndarray, p_t: np.ndarray, R_t: np.ndarray, free_yaw: bool) -> bool:
        if np.any(q < self.q_min) or np.any(q > self.q_max):
            return False
        dp, da = self.errors(q, p_t, R_t, free_yaw)
        return dp <= self.settings.accept_position_m and da <= self.settings.accept_angle_rad
