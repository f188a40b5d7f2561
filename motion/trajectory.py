"""Time-optimal, jerk-limited trajectories with ruckig: joint-space segments between two states and
Cartesian straight lines of the tool tip.

A joint segment is one ruckig state-to-state trajectory of the seven joints. A Cartesian line is
first a geometric path: the line is sampled every centimetre, each sample is solved by IK from
the previous one (so the arm stays on one branch), and each joint is fitted by a Chebyshev
polynomial in the arc length s, checked against the line to a few hundredths of a millimetre
(every 1.25 mm) and against the cell for collisions (every 5 mm). Near a singularity, where no
single polynomial follows the line, the path is pieced from several, blended smoothly.
The line is then timed by a one-dimensional ruckig profile s(t) whose limits are derived from the
joint limits through the chain rule:

    q̇ = q'(s) ṡ,   q̈ = q''(s) ṡ² + q'(s) s̈,   q⃛ = q'''(s) ṡ³ + 3 q''(s) ṡ s̈ + q'(s) s⃛,

with the maxima of |q'|, |q''| and |q'''| along the line, so every joint stays within its velocity,
acceleration and jerk limits.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev as cheb
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory

from motion.robot import Robot


BRANCH_JUMP_RAD_PER_M = 40.0  # a joint turning faster than this along the line (0.2 rad over
# 5 mm) has jumped to another IK branch


# A fit is checked first at every this many of its check points: a polynomial off the line
# there is off it at all of them, and is rejected without evaluating the rest.
PRECHECK_STRIDE = 8
S_LIMIT_STEPS_BEYOND = 3  # speeds tried below the first that leaves acceleration along a line


class PlanningError(RuntimeError):
    """A segment could not be planned (unreachable, colliding or a ruckig failure)."""


@dataclass(frozen=True)
class JointLimits:
    velocity: np.ndarray  # rad/s
    acceleration: np.ndarray  # rad/s²
    jerk: np.ndarray  # rad/s³

    @classmethod
    def of(cls, robot: Robot, speed: float = 1.0) -> "JointLimits":
        """The Panda's published limits times `speed` (velocity), speed² (acceleration) and
        speed³ (jerk): the same paths, slowed down uniformly in time."""
        if not 0.0 < speed <= 1.0:
            raise ValueError(f"speed factor must be in (0, 1], got {speed}")
        return cls(robot.v_max * speed, robot.a_max * speed ** 2, robot.j_max * speed ** 3)


@dataclass(frozen=True)
class CartesianLimits:
    """Limits of the tool tip's speed along a straight line."""

    velocity: float = 0.4  # m/s
    acceleration: float = 2.0  # m/s²
    jerk: float = 40.0  # m/s³

    def scaled(self, speed: float) -> "CartesianLimits":
        return CartesianLimits(self.velocity * speed, self.acceleration * speed ** 2,
                               self.jerk * speed ** 3)


class Segment:
    """A timed motion: `state(t)` gives (q, q̇, q̈) for 0 ≤ t ≤ duration (clamped outside)."""

    name: str
    duration: float

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError

    def positions(self, ts) -> np.ndarray:
        """q at each of the times ts (len(ts) × nq)."""
        return np.array([self.state(t)[0] for t in ts])

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, q, q̇, q̈) every dt, both ends included."""
        n = max(int(np.ceil(self.duration / dt)), 1)
        ts = np.linspace(0.0, self.duration, n + 1)
        states = [self.state(t) for t in ts]
        return (ts, np.array([s[0] for s in states]), np.array([s[1] for s in states]),
                np.array([s[2] for s in states]))

    @property
    def end(self) -> np.ndarray:
        return self.state(self.duration)[0]


class JointSegment(Segment):
    """A ruckig trajectory of all joints from one state to another."""

    def __init__(self, name: str, trajectory: Trajectory):
        self.name = name
        self.trajectory = trajectory
        self.duration = float(trajectory.duration)

    @classmethod
    def plan(cls, name: str, q_from, q_to, limits: JointLimits, robot: Robot,
             v_from=None, v_to=None, a_from=None, a_to=None) -> "JointSegment":
        n = len(q_from)
        inp = InputParameter(n)
        inp.current_position = np.asarray(q_from, dtype=float).tolist()
        inp.current_velocity = (np.zeros(n) if v_from is None else np.asarray(v_from)).tolist()
        inp.current_acceleration = (np.zeros(n) if a_from is None else np.asarray(a_from)).tolist()
        inp.target_position = np.asarray(q_to, dtype=float).tolist()
        inp.target_velocity = (np.zeros(n) if v_to is None else np.asarray(v_to)).tolist()
        inp.target_acceleration = (np.zeros(n) if a_to is None else np.asarray(a_to)).tolist()
        inp.max_velocity = limits.velocity.tolist()
        inp.max_acceleration = limits.acceleration.tolist()
        inp.max_jerk = limits.jerk.tolist()
        inp.min_position = robot.q_min.tolist()
        inp.max_position = robot.q_max.tolist()
        traj = Trajectory(n)
        result = Ruckig(n).calculate(inp, traj)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"{name}: ruckig could not plan the joint segment ({result})")
        return cls(name, traj)

    def state(self, t: float):
        p, v, a = self.trajectory.at_time(min(max(t, 0.0), self.duration))
        return np.asarray(p), np.asarray(v), np.asarray(a)

    def positions(self, ts) -> np.ndarray:
        at, end = self.trajectory.at_time, self.duration
        return np.array([at(min(max(float(t), 0.0), end))[0] for t in ts])


def smootherstep(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The blend w(t) = 35t⁴ − 84t⁵ + 70t⁶ − 20t⁷ on [0, 1] and its first three derivatives in t:
    0 at t = 0 and 1 at t = 1, the derivatives zero at both, so that a blend of two paths keeps
    three continuous derivatives."""
    t = np.clip(t, 0.0, 1.0)
    t2 = t * t
    w = t2 * t2 * (35.0 - 84.0 * t + 70.0 * t2 - 20.0 * t2 * t)
    w1 = 140.0 * t2 * t * (1.0 - t) ** 3
    w2 = 420.0 * t2 * (1.0 - t) ** 2 * (1.0 - 2.0 * t)
    w3 = 840.0 * t * (1.0 - t) * (1.0 - 5.0 * t + 5.0 * t2)
    return w, w1, w2, w3


class _Piece:
    """One Chebyshev polynomial of the joint path, fitted over lo ≤ s ≤ hi."""

    def __init__(self, lo: float, hi: float, coef: np.ndarray):
        self.lo, self.hi = lo, hi
        self.coef = coef  # (degree + 1) × nq, in x = 2 (s − lo) / (hi − lo) − 1
        self._scale = 2.0 / (hi - lo)  # dx/ds
        self._terms = [coef]  # the coefficients of q and of its derivatives in s, when asked for

    def _term(self, order: int) -> np.ndarray:
        while len(self._terms) <= order:  # most fits are tried and dropped: derive on demand
            prev = self._terms[-1]
            self._terms.append(cheb.chebder(prev, 1) * self._scale if len(prev) > 1
                               else np.zeros((1, self.coef.shape[1])))
        return self._terms[order]

    def derivatives(self, s: np.ndarray, order: int = 3) -> list[np.ndarray]:
        """[q, q', ...] in s, up to the `order`-th derivative, at the arc lengths s (each
        len(s) × nq)."""
        x = self._scale * (np.asarray(s) - self.lo) - 1.0
        return [cheb.chebval(x, self._term(d)).T for d in range(order + 1)]


def _blend(pieces: list[_Piece], length: float, s: np.ndarray,
           order: int = 3) -> list[np.ndarray]:
    """[q, q', ...] up to the `order`-th derivative (at most the third) of the path of `pieces`
    (equal shares of [0, length]) at the arc lengths s: each piece over its share, and across
    the overlap about each knot the blend q = A + w (B − A) from the piece before (A) to the one
    after (B), differentiated by the product rule."""
    if len(pieces) == 1:
        return pieces[0].derivatives(s, order)
    share = length / len(pieces)
    overlap = 0.25 * share  # less than half a share: the blends never meet
    owner = np.clip((s // share).astype(int), 0, len(pieces) - 1)
    out = [np.empty((len(s), pieces[0].coef.shape[1])) for _ in range(order + 1)]
    for k, piece in enumerate(pieces):
        idx = np.flatnonzero(owner == k)
        if idx.size:
            for d, value in enumerate(piece.derivatives(s[idx], order)):
                out[d][idx] = value
    for k in range(1, len(pieces)):
        knot = k * share
        idx = np.flatnonzero(np.abs(s - knot) < overlap)
        if idx.size == 0:
            continue
        sb = s[idx]
        A, B = pieces[k - 1].derivatives(sb, order), pieces[k].derivatives(sb, order)
        D = [b - a for a, b in zip(A, B)]
        c = 1.0 / (2.0 * overlap)  # dt/ds
        w = [wd[:, None] * c ** d for d, wd in enumerate(smootherstep((sb - knot + overlap) * c))]
        # Leibniz: the d-th derivative of w·D is Σ_k C(d, k) w^(d−k) D^(k)
        binomial = ((1,), (1, 1), (1, 2, 1), (1, 3, 3, 1))
        for d in range(order + 1):
            value = A[d]
            for j, b in enumerate(binomial[d]):
                value = value + b * w[d - j] * D[j]
            out[d][idx] = value
    return out


class Line:
    """The joint path of a straight line of the tool tip at constant orientation, as Chebyshev
    polynomials of the arc length s ∈ [0, length] (m).

    One polynomial where one of degree ≤ `max_degree` follows the line. Where none does (a path
    near a singularity, where some joints turn fast and unevenly), the line is solved again four
    times as densely and split into 2, 4 ... `max_pieces` polynomials that overlap by a quarter
    of their share each side; across each overlap the path blends from one to the next by
    `smootherstep`, so that q(s) keeps three continuous derivatives."""

    def __init__(self, robot: Robot, q_start: np.ndarray, p_end: np.ndarray,
                 spacing: float = 0.01, tolerance: float = 5e-5, angle_tolerance: float = 5e-5,
                 max_degree: int = 15, check_spacing: float = 0.00125,
                 collision_spacing: float = 0.005, min_samples: int = 6,
                 collision_free_length: float | None = None, max_pieces: int = 8):
        """The line is solved by IK every `spacing` (at least `min_samples` times); the fitted
        path is checked against the line every `check_spacing` and, over its first
        `collision_free_length` metres (all of it when None; beyond, the cup is meant to touch
        something), for collisions every `collision_spacing`."""
        T0 = robot.fk(q_start)
        self.start_pose = T0
        self.p0 = T0[:3, 3].copy()
        self.p1 = np.asarray(p_end, dtype=float).copy()
        delta = self.p1 - self.p0
        self.length = float(np.linalg.norm(delta))
        if self.length < 1e-4:
            raise PlanningError(f"line: {self.length * 1e3:.3f} mm is too short to be a line")
        self.direction = delta / self.length
        self._robot, self._q_start = robot, np.asarray(q_start, dtype=float)
        self._free_length = collision_free_length
        self._tolerance, self._angle_tolerance = tolerance, angle_tolerance
        n = max(int(np.ceil(self.length / spacing)), min_samples)
        s = np.linspace(0.0, self.length, n + 1)
        qs = self._solve(s)
        per_sample = max(int(np.ceil(self.length / n / check_spacing)), 1)
        s_dense = np.linspace(0.0, self.length, per_sample * n + 1)
        self.pieces = self._fit(s, qs, s_dense, 1, max_degree)
        if self.pieces is None and max_pieces > 1:
            s = np.linspace(0.0, self.length, 4 * n + 1)  # pieces need samples of their own
            qs = self._solve(s)
            n_pieces = 2
            while self.pieces is None and n_pieces <= max_pieces:
                self.pieces = self._fit(s, qs, s_dense, n_pieces, max_degree)
                n_pieces *= 2
        if self.pieces is None:
            raise PlanningError(f"line: no polynomial of degree ≤ {max_degree} follows the line "
                                f"within {tolerance * 1e3:.2f} mm and {angle_tolerance} rad, "
                                f"in up to {max_pieces} pieces")
        q_dense, d1, d2, d3 = self._evaluate(s_dense)
        # the path the arm will follow, checked against the cell where it must be clear
        every = max(int(round(collision_spacing / (self.length / (len(s_dense) - 1)))), 1)
        on = np.arange(0, len(s_dense), every)
        if on[-1] != len(s_dense) - 1:
            on = np.append(on, len(s_dense) - 1)
        if collision_free_length is not None:
            on = on[s_dense[on] <= collision_free_length + 1e-9]
        hit = robot.first_collision(q_dense[on]) if on.size else None
        if hit is not None:
            raise PlanningError(f"line: the arm would hit the cell at {s_dense[on[hit]]:.3f} m "
                                f"of {self.length:.3f} m")
        self.degree = max(len(p.coef) - 1 for p in self.pieces)
        self.bound1 = np.abs(d1).max(axis=0)
        self.bound2 = np.abs(d2).max(axis=0)
        self.bound3 = np.abs(d3).max(axis=0)
        self.q_samples = qs
        self.s_samples = s

    # Building the path ---------------------------------------------------------------------------
    def _solve(self, s: np.ndarray) -> np.ndarray:
        """Joint vectors at the arc lengths s, each solved from the one before: Newton steps
        while they converge; a sample they leave unsolved goes to the full IK (clear of the
        obstacles where the path must be, as the fitted path is checked after)."""
        robot, T0 = self._robot, self.start_pose
        targets = []
        for si in s:
            T = T0.copy()
            T[:3, 3] = self.p0 + self.direction * si
            targets.append(T)
        n = len(s) - 1
        qs = [self._q_start]
        while len(qs) <= n:
            qs.extend(robot.track(targets[len(qs):], qs[-1]))
            k = len(qs)
            if k > n:
                break
            check = self._free_length is None or s[k] <= self._free_length + 1e-9
            q = robot.ik(targets[k], qs[-1], check_collision=check)
            if q is None:
                tip = np.round(targets[k][:3, 3], 3)
                raise PlanningError(f"line: no collision-free IK at {s[k]:.3f} m of "
                                    f"{self.length:.3f} m (tip at {tip})")
            qs.append(q)
        qs = np.array(qs)
        joint_step = np.abs(np.diff(qs, axis=0)).max(axis=1)
        jumps = np.flatnonzero(joint_step > BRANCH_JUMP_RAD_PER_M * self.length / n)
        if jumps.size:
            raise PlanningError(f"line: the arm would jump between IK branches at "
                                f"{s[jumps[0] + 1]:.3f} m")
        return qs

    def _follows(self, q: np.ndarray, s: np.ndarray) -> bool:
        """Do the joint vectors q, at the arc lengths s, keep the tip on the line at the start's
        orientation, within the tolerances and the joint limits?"""
        robot = self._robot
        if np.any(q < robot.q_min) or np.any(q > robot.q_max):
            return False
        p_fit, R_fit = robot.fk_many(q)
        err = float(np.linalg.norm(p_fit - (self.p0 + np.outer(s, self.direction)), axis=1).max())
        turn = float(np.abs(R_fit - self.start_pose[:3, :3]).max())
        return err <= self._tolerance and turn <= self._angle_tolerance

    def _fit(self, s: np.ndarray, qs: np.ndarray, s_dense: np.ndarray, n_pieces: int,
             max_degree: int) -> list[_Piece] | None:
        """`n_pieces` polynomials through the samples (s, qs), each of the lowest degree that
        follows the line over its span, checked on s_dense; None when one cannot, or when their
        blend does not."""
        share = self.length / n_pieces
        overlap = 0.25 * share if n_pieces > 1 else 0.0
        pieces = []
        for k in range(n_pieces):
            lo, hi = max(k * share - overlap, 0.0), min((k + 1) * share + overlap, self.length)
            inside = (s >= lo - 1e-12) & (s <= hi + 1e-12)
            check = s_dense[(s_dense >= lo - 1e-12) & (s_dense <= hi + 1e-12)]
            x = 2.0 * (s[inside] - lo) / (hi - lo) - 1.0
            coarse = check[::PRECHECK_STRIDE]
            for degree in range(3, min(max_degree, int(inside.sum()) - 1) + 1):
                piece = _Piece(lo, hi, cheb.chebfit(x, qs[inside], degree))
                if not self._follows(piece.derivatives(coarse, 0)[0], coarse):
                    continue
                if self._follows(piece.derivatives(check, 0)[0], check):
                    pieces.append(piece)
                    break
            else:
                return None
        if n_pieces > 1 and not self._follows(_blend(pieces, self.length, s_dense, 0)[0], s_dense):
            return None
        return pieces

    # The path --------------------------------------------------------------------------------
    def _evaluate(self, s) -> list[np.ndarray]:
        """[q, q', q'', q'''] in s at the arc lengths s (each len(s) × nq)."""
        return _blend(self.pieces, self.length, np.atleast_1d(np.asarray(s, dtype=float)))

    def q(self, s: float) -> np.ndarray:
        return self._evaluate(s)[0][0]

    def derivatives(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        q, d1, d2, d3 = self._evaluate(s)
        return q[0], d1[0], d2[0], d3[0]

    def joint_state(self, s: float, sd: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, q̈) at arc length s moving at ṡ = sd with s̈ = 0: how a joint segment must
        arrive to run on into the line smoothly (or how it leaves the line)."""
        q, d1, d2, _ = self.derivatives(s)
        return q, d1 * sd, d2 * sd * sd

    def point(self, s: float) -> np.ndarray:
        return self.p0 + self.direction * s

    def s_limits(self, joint: JointLimits, cart: CartesianLimits) -> tuple[float, float, float]:
        """(ṡ, s̈, s⃛) maxima that keep every joint within `joint` and the tip within `cart`.

        A higher speed leaves less of the joints' acceleration for s̈ (the q''(s) ṡ² term):
        the speed is lowered by steps of 0.7 until some acceleration and jerk are left, and a
        few steps further, and of these the limits that would cross the line soonest (about
        L/ṡ + ṡ/s̈ + s̈/s⃛) are taken; the first ones may leave almost no acceleration."""
        D1 = np.maximum(self.bound1, 1e-9)
        D2, D3 = self.bound2, self.bound3
        v = min(cart.velocity, float(np.min(joint.velocity / D1)))
        feasible: list[tuple[float, float, float]] = []
        for _ in range(30):
            a = min(cart.acceleration, float(np.min((joint.acceleration - D2 * v * v) / D1)))
            if a > 0:
                j = min(cart.jerk, float(np.min((joint.jerk - D3 * v ** 3 - 3 * D2 * v * a) / D1)))
                if j > 0:
                    feasible.append((v, a, j))
                    if len(feasible) > S_LIMIT_STEPS_BEYOND:
                        break
            v *= 0.7
        if not feasible:
            raise PlanningError("line: the joint limits leave no speed along the line")
        return min(feasible, key=lambda f: self.length / f[0] + f[0] / f[1] + f[1] / f[2])


def pass_speed(limits: tuple[float, float, float], distance: float) -> float:
    """A speed (≤ the velocity limit) that a jerk-limited profile can reach from rest, or shed to
    rest, within `distance`: v²/(2a) + v·a/j ≤ distance, an upper bound of the distance needed."""
    v_max, a, j = limits
    if distance <= 0.0:
        return 0.0
    v = -a * a / j + np.sqrt((a * a / j) ** 2 + 2.0 * a * distance)
    return float(min(v_max, v))


class LineSegment(Segment):
    """A Line travelled from s_from to s_to by a ruckig profile of s."""

    def __init__(self, name: str, line: Line, trajectory: Trajectory):
        self.name = name
        self.line = line
        self.trajectory = trajectory
        self.duration = float(trajectory.duration)

    @classmethod
    def plan(cls, name: str, line: Line, s_from: float, s_to: float,
             limits: tuple[float, float, float], v_from: float = 0.0, v_to: float = 0.0,
             a_from: float = 0.0) -> "LineSegment":
        """Travel s_from → s_to, leaving at ṡ = v_from and arriving at ṡ = v_to (signed). A
        profile that would leave the line (too short to reach or shed the speeds) is a
        PlanningError."""
        inp = InputParameter(1)
        inp.current_position, inp.current_velocity = [s_from], [v_from]
        inp.current_acceleration = [a_from]
        inp.target_position, inp.target_velocity, inp.target_acceleration = [s_to], [v_to], [0.0]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = ([limits[0]], [limits[1]],
                                                                [limits[2]])
        traj = Trajectory(1)
        result = Ruckig(1).calculate(inp, traj)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"{name}: ruckig could not time the line ({result})")
        bound = traj.position_extrema[0]
        if bound.min < -1e-6 or bound.max > line.length + 1e-6:
            raise PlanningError(f"{name}: the speeds asked for would carry the tip off the line")
        return cls(name, line, traj)

    @classmethod
    def stop(cls, name: str, line: Line, s: float, v: float, a: float,
             limits: tuple[float, float, float]) -> "LineSegment":
        """Brake to rest from the state (s, ṡ, s̈) as fast as the limits allow."""
        inp = InputParameter(1)
        inp.control_interface = ControlInterface.Velocity
        inp.current_position, inp.current_velocity, inp.current_acceleration = [s], [v], [a]
        inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = ([max(limits[0], abs(v))],
                                                                [limits[1]], [limits[2]])
        traj = Trajectory(1)
        result = Ruckig(1).calculate(inp, traj)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"{name}: ruckig could not brake ({result})")
        return cls(name, line, traj)

    def s_state(self, t: float) -> tuple[float, float, float]:
        p, v, a = self.trajectory.at_time(min(max(t, 0.0), self.duration))
        return p[0], v[0], a[0]

    def state(self, t: float):
        s, sd, sdd = self.s_state(t)
        s = min(max(s, 0.0), self.line.length)
        q, d1, d2, _ = self.line.derivatives(s)
        return q, d1 * sd, d2 * sd * sd + d1 * sdd

    def tip_target(self, t: float) -> np.ndarray:
        return self.line.point(min(max(self.s_state(t)[0], 0.0), self.line.length))


class HoldSegment(Segment):
    """Standing still at q for a while (waiting for a seal, or for a released object to fall)."""

    def __init__(self, name: str, q: np.ndarray, duration: float):
        self.name = name
        self.q = np.asarray(q, dtype=float).copy()
        self.duration = float(duration)

    def state(self, t: float):
        z = np.zeros_like(self.q)
        return self.q.copy(), z, z.copy()


def peak_sideways_acceleration(robot: Robot, segment: Segment, dt: float = 0.01) -> float:
    """The largest acceleration (m/s²) of the tool tip across the tool's axis along a timed
    segment: what swings a body hanging from the cup. From second differences of the tip's
    positions every `dt` seconds (the segment's own velocities at its ends included)."""
    n = max(int(np.ceil(segment.duration / dt)), 2)
    t = np.linspace(0.0, segment.duration, n + 1)
    h = t[1] - t[0]
    # one step beyond each end, continued at the end's velocity: a segment entered or left at
    # speed accelerates from (or to) that speed, not from rest
    q0, v0, _ = segment.state(0.0)
    q1, v1, _ = segment.state(segment.duration)
    qs = np.concatenate([[q0 - h * v0], segment.positions(t), [q1 + h * v1]])
    p, R = robot.fk_many(qs)
    acc = (p[2:] - 2.0 * p[1:-1] + p[:-2]) / (h * h)
    axis = R[1:-1, :, 2]
    sideways = acc - np.sum(acc * axis, axis=1, keepdims=True) * axis
    return float(np.linalg.norm(sideways, axis=1).max())
