"""The Panda with its suction tool: kinematics (Pinocchio) and the body it becomes in pybullet, both
from the one description of `motion.description`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from motion import description
from motion.chain import SerialChain
from motion.closed_form import PandaClosedForm, PandaGeometry
from motion.collision import CollisionChecker, Obstacle
from motion.ik import DlsSolver, IkSettings, rot_z, yaw_about_z

# Franka Emika, "Panda: robot and interface specifications" (limits of joint space). Position and
# velocity limits are read from the URDF, which carries the same numbers.
PANDA_ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])  # rad/s²
PANDA_JERK_LIMITS = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])  # rad/s³

# Home and observation pose: the tool points down with its tip at (0.27, 0, 0.34), the wrist at
# x ≤ 0.33, z ≈ 0.62, behind the camera's view of the source bin (from (0.5, 0, 0.95) its field
# reaches back to x = 0.31 at the tip's height and to x = 0.40 at the wrist's).
HOME_Q = np.array([0.0, -0.95, 0.0, -2.65, 0.0, 1.70, math.pi / 4])


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_I3 = np.eye(3)


def check_pose(T, name: str = "target") -> np.ndarray:
    """T as a 4×4 float array; ValueError naming the problem when it is not a rigid transform."""
    try:
        T = np.asarray(T, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a 4×4 homogeneous transform: {err}") from None
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4×4 homogeneous transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} has NaN or infinite entries")
    if np.abs(T[3] - _LAST_ROW).max() > 1e-9:
        raise ValueError(f"{name}'s last row must be (0, 0, 0, 1), got {T[3].tolist()}")
    R = T[:3, :3]
    if np.abs(R.T @ R - _I3).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError(f"{name}'s upper-left 3×3 block is not a rotation matrix")
    return T


@dataclass
class RobotBody:
    """The arm as a pybullet body: ids of the joints and links that motion uses."""

    client: int
    body_id: int
    joint_indices: list[int]  # pybullet indices of panda_joint1..7
    tip_link: int
    cup_link: int
    tube_link: int


class Robot:
    """Kinematics of the Panda with the suction tool, in the world frame.

    `obstacles` (static shapes, world frame) make `ik` reject solutions whose arm touches them.
    """

    def __init__(self, base_pose: np.ndarray | None = None,
                 obstacles: list[Obstacle] | None = None,
                 ik_settings: IkSettings | None = None):
        self.urdf_text = description.compose_urdf()
        self.urdf_path = description.urdf_file(self.urdf_text)
        model, geometry = pin.buildModelsFromUrdf(
            str(self.urdf_path), geometry_types=[pin.GeometryType.COLLISION])
        self.model = model
        self.data = model.createData()
        self.nq = model.nq
        self.tip_frame = model.getFrameId(description.TIP_LINK)
        self.q_min = model.lowerPositionLimit.copy()
        self.q_max = model.upperPositionLimit.copy()
        self.v_max = model.velocityLimit.copy()  # rad/s
        self.a_max = PANDA_ACCELERATION_LIMITS.copy()
        self.j_max = PANDA_JERK_LIMITS.copy()
        self.effort_max = model.effortLimit.copy()  # N·m
        self.home = HOME_Q.copy()
        self.base_pose = np.eye(4) if base_pose is None else check_pose(base_pose, "base_pose")
        self._base_inv = np.linalg.inv(self.base_pose)
        self.dls = DlsSolver(model, self.tip_frame, ik_settings)
        self.closed_form = PandaClosedForm(PandaGeometry.from_model(model, self.tip_frame),
                                           self.q_min, self.q_max)
        self.collision = CollisionChecker(model, geometry, obstacles or [], self.base_pose)
        self.chain = SerialChain.from_model(model)
        self._q7_offsets = {False: q7_offsets(float(self.q_max[6] - self.q_min[6]),
                                              self.dls.settings),
                            True: q7_offsets(2.0 * math.pi, self.dls.settings)}
        # fixed pseudo-random restart seeds: the same target always gives the same answer
        rng = np.random.default_rng(0)
        self._restart_seeds = [self.q_min + (self.q_max - self.q_min) * rng.random(self.nq)
                               for _ in range(self.dls.settings.max_attempts)]

    # Kinematics -------------------------------------------------------------------------------
    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise ValueError(f"a joint vector has {self.nq} entries, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("joint vector has NaN or infinite entries")
        return q

    def fk(self, q) -> np.ndarray:
        """4×4 world pose of the tool tip (on the cup's axis at its face, z = approach)."""
        q = self._check_q(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.base_pose @ self.data.oMf[self.tip_frame].homogeneous

    def fk_many(self, qs) -> tuple[np.ndarray, np.ndarray]:
        """World positions (N×3) and rotations (N×3×3) of the tool tip at each row of `qs`
        (N×nq): `fk` for many configurations at once."""
        p, R = self.chain.frame(qs, self.model.frames[self.tip_frame].parentJoint,
                                self.model.frames[self.tip_frame].placement)
        B = self.base_pose
        return p @ B[:3, :3].T + B[:3, 3], B[:3, :3] @ R

    def within_limits(self, q) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.q_min) and np.all(q <= self.q_max))

    def in_collision(self, q) -> bool:
        """Does the arm at q touch the table or a container (the obstacles given)?"""
        return self.collision.in_collision(self._check_q(q))

    def first_collision(self, qs) -> int | None:
        """Index of the first row of `qs` (N×nq) at which the arm touches an obstacle (as
        `in_collision` says), None when none does; many configurations are checked at once."""
        qs = np.asarray(qs, dtype=float)
        if qs.ndim != 2 or qs.shape[1] != self.nq or not np.all(np.isfinite(qs)):
            raise ValueError(f"joint vectors must be a finite N×{self.nq} array")
        return self.collision.first_collision(qs)

    def clearance(self, q) -> float:
        """Distance (m) from the arm to the nearest obstacle (negative: penetration)."""
        return self.collision.min_distance(self._check_q(q))

    # Inverse kinematics -------------------------------------------------------------------------
    def ik(self, target, q_init=None, free_yaw: bool = False,
           check_collision: bool = True) -> np.ndarray | None:
        """Joint vector putting the tool tip at `target` (4×4, world), or None.

        A solution is returned only when it is within 1 mm and 1° of the target (with free_yaw the
        angle is that between the tool axes: the rotation about the suction axis is free), inside
        the joint limits and, with check_collision, clear of the obstacles.

        Two solvers share the work. Damped-least-squares Newton steps on Pinocchio's kinematics
        from q_init (home when None) find the solution the arm reaches continuously from there;
        they go first for a target near fk(q_init) (the next point of a path) and for a free-yaw
        target (a goal of the planner, where the closed form's sampling of q7 can miss the
        untwisted solution next to the shoulder's singularity q2 = 0). The Panda's closed-form
        solutions over a sweep of q7 from q_init's (with free_yaw, from the tool's yaw at q_init),
        nearest to q_init first, each polished by Newton steps and checked, solve any other target
        and restart the Newton steps when they fail (a joint limit, a local minimum); Newton
        attempts from q_init and from fixed seeds cover the poses where the closed form
        degenerates.
        """
        T = self._base_inv @ check_pose(target)
        q0 = self.home if q_init is None else self._check_q(q_init)
        q0 = np.minimum(np.maximum(q0, self.q_min), self.q_max)
        p_t, R_t = T[:3, 3].copy(), T[:3, :3].copy()
        collide = check_collision and self.collision.n_obstacles > 0
        s = self.dls.settings

        def accept(q):
            return self.dls.acceptable(q, p_t, R_t, free_yaw) and not (
                collide and self.collision.in_collision(q))

        newton_first = free_yaw or self._near(q0, p_t, R_t)
        if newton_first:
            q, converged, _ = self.dls.attempt(q0.copy(), p_t, R_t, free_yaw,
                                               s.iterations_per_attempt)
            if converged and accept(q):
                return q
        if free_yaw:
            # the target's yaw is arbitrary: take the one the tool has at q0, so that the sweep
            # starts where the wrist need not turn
            R0 = self.fk(q0)[:3, :3]
            T = T.copy()
            T[:3, :3] = R_t @ rot_z(yaw_about_z(R_t, R0))
        for k, q in enumerate(self._closed_form_candidates(T, q0, free_yaw)):
            if k >= s.max_closed_form_candidates:
                break
            # the closed form is exact up to rounding; Newton steps on Pinocchio's kinematics
            # polish it and the acceptance test confirms it
            q, _, _ = self.dls.attempt(q, p_t, R_t, free_yaw, 3)
            if not accept(q):
                continue
            untwisted = self._untwist(q, q0, p_t, R_t, free_yaw)
            return untwisted if untwisted is not None and accept(untwisted) else q
        # poses the closed form cannot handle (singular): Newton steps from q0, then fixed seeds
        seeds = self._restart_seeds[: s.max_attempts]
        for seed in seeds if newton_first else [q0, *seeds]:
            q, converged, _ = self.dls.attempt(seed.copy(), p_t, R_t, free_yaw,
                                               s.iterations_per_attempt)
            if converged and accept(q):
                return q
        return None

    def track(self, targets, q_start: np.ndarray) -> list[np.ndarray]:
        """Newton steps from q_start to the first of `targets` (4×4 each, world), from that
        solution to the next, and so on, while they converge: the solutions of the first targets,
        as `ik` finds them for a target near its q_init when they are clear of the obstacles
        (which is not checked here). A converged attempt is inside the joint limits (each step is
        clipped to them) and a thousand times inside ik's acceptance."""
        q = np.asarray(q_start, dtype=float)
        out = []
        for target in targets:
            T = self._base_inv @ target
            q, converged, _ = self.dls.attempt(q.copy(), T[:3, 3], T[:3, :3], False,
                                               self.dls.settings.iterations_per_attempt)
            if not converged:
                break
            out.append(q)
        return out

    def _untwist(self, q: np.ndarray, q0: np.ndarray, p_t: np.ndarray, R_t: np.ndarray,
                 free_yaw: bool) -> np.ndarray | None:
        """Near the shoulder's singularity (q2 ≈ 0, joints 1 and 3 aligned) only q1 + q3 matters
        much, and the sampling of q7 can land on a split of it far from q0's, the arm twisted
        for nothing. Re-split the sum as q0 splits it and let Newton steps restore the pose:
        the solution if it is nearer q0, else None."""
        s = self.dls.settings
        if abs(q[1]) > s.untwist_q2_rad:
            return None
        total = q[0] + q[2]
        half = (total - (q0[0] + q0[2])) / 2.0
        seed = q.copy()
        seed[0], seed[2] = q0[0] + half, q0[2] + half
        if np.abs(seed[[0, 2]] - q[[0, 2]]).max() < 0.2:
            return None  # already split like q0
        seed = np.minimum(np.maximum(seed, self.q_min), self.q_max)
        sol, converged, _ = self.dls.attempt(seed, p_t, R_t, free_yaw, s.iterations_per_attempt)
        if not converged:
            return None
        w = 1.0 / (self.q_max - self.q_min)
        if np.sum(((sol - q0) * w) ** 2) >= np.sum(((q - q0) * w) ** 2):
            return None
        return sol

    def _near(self, q0: np.ndarray, p_t: np.ndarray, R_t: np.ndarray) -> bool:
        dp, da = self.dls.errors(q0, p_t, R_t, False)
        return dp <= self.dls.settings.local_radius_m and da <= self.dls.settings.local_angle_rad

    def _closed_form_candidates(self, T: np.ndarray, q0: np.ndarray, free_yaw: bool):
        """Closed-form solutions, q7 swept on a coarse grid from the value that turns the tool
        from its yaw at q0 to the target's: those of the first few values of q7 that have any,
        nearest to q0 first; then the rest of the grid and ever finer grids (for poses reachable
        only in a narrow range of q7). With free_yaw a rotation of the target about the tool axis
        is a shift of q7: the sweep covers the full turn, and q7 is then set to q0's."""
        T7 = self.closed_form.split(self.closed_form.frame7(T))
        lo7, hi7 = float(self.q_min[6]), float(self.q_max[6])
        weights = 1.0 / (self.q_max - self.q_min)

        def solutions(q7s):
            found = []
            for q7 in q7s:
                for sol in self.closed_form.solve(T7, q7, check_q7=not free_yaw):
                    if free_yaw:
                        sol[6] = float(q0[6])
                    found.append(np.asarray(sol))
            found.sort(key=lambda sol: float(np.sum(((sol - q0) * weights) ** 2)))
            return found

        # start where joint 7 alone would turn the tool to the target's yaw (for a free yaw the
        # target already has the tool's yaw)
        pin.framesForwardKinematics(self.model, self.data, q0)
        R0 = self.data.oMf[self.tip_frame].rotation
        start = float(q0[6]) + yaw_about_z(R0, T[:3, :3])
        if not free_yaw:
            start = min(max(start, lo7), hi7)
        passes = [q7_pass(start, offsets, lo7, hi7, free_yaw)
                  for offsets in self._q7_offsets[free_yaw]]
        # the first few values of q7 with solutions, nearest first; then one q7 at a time
        first, fruitful = [], 0
        for q7 in passes[0]:
            found = solutions([q7])
            fruitful += bool(found)
            first.extend(found)
            if fruitful >= self.dls.settings.restart_q7_pool:
                break
        first.sort(key=lambda sol: float(np.sum(((sol - q0) * weights) ** 2)))
        yield from first
        for q7s in passes:  # the rest of the coarse grid, then the finer ones
            for q7 in q7s:
                yield from solutions([q7])

    # Simulation ---------------------------------------------------------------------------------
    def load_into(self, client: int, q=None) -> RobotBody:
        """Load the arm into a pybullet client at its base pose, joints at q (home when None)."""
        import pybullet as pb  # the kinematics above run without the simulator

        q = self.home if q is None else self._check_q(q)
        pos = self.base_pose[:3, 3].tolist()
        orn = quaternion_xyzw(self.base_pose[:3, :3])
        body = pb.loadURDF(str(self.urdf_path), pos, orn, useFixedBase=True,
                           flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        names = {pb.getJointInfo(body, j, physicsClientId=client)[1].decode(): j
                 for j in range(pb.getNumJoints(body, physicsClientId=client))}
        links = {pb.getJointInfo(body, j, physicsClientId=client)[12].decode(): j
                 for j in range(pb.getNumJoints(body, physicsClientId=client))}
        joints = [names[n] for n in description.ARM_JOINTS]
        for j, qj in zip(joints, q):
            pb.resetJointState(body, j, float(qj), 0.0, physicsClientId=client)
        return RobotBody(client, body, joints, links[description.TIP_LINK],
                         links[description.CUP_LINK], links[description.TUBE_LINK])


def q7_offsets(span: float, settings: IkSettings) -> list[list[float]]:
    """Offsets of q7 to try, pass by pass: a coarse grid, then the midpoints of the grid so far,
    halving the step down to settings.restart_q7_min_step_rad; each pass ordered by size."""
    step = settings.restart_q7_step_rad
    grids = [(step, 0.0)]
    while step / 2.0 >= settings.restart_q7_min_step_rad - 1e-12:
        grids.append((step, 0.5))
        step /= 2.0
    passes = []
    for step, shift in grids:
        n = int(span / step) + 1
        passes.append(sorted(((k + shift) * step for k in range(-n - 1, n + 1)), key=abs))
    return passes


def q7_pass(start: float, offsets: list[float], lo: float, hi: float, full_turn: bool):
    """The values start + offset within [lo, hi], or over the whole turn (wrapped to [-π, π))
    when full_turn."""
    for off in offsets:
        q7 = start + off
        if full_turn:
            if abs(off) <= math.pi:
                yield (q7 + math.pi) % (2.0 * math.pi) - math.pi
        elif lo <= q7 <= hi:
            yield q7


def quaternion_xyzw(R: np.ndarray) -> list[float]:
    """pybullet's (x, y, z, w) quaternion of a rotation matrix."""
    q = pin.Quaternion(np.asarray(R, dtype=float))
    return [q.x, q.y, q.z, q.w]
