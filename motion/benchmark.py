"""python -m motion.benchmark [--json]: speed and quality figures of motion/, against its floors.

    ik_success_rate, ik_mean_ms, ik_p99_ms   random reachable tool poses (forward kinematics of
        uniform random configurations inside the joint limits), each solved from the home
        configuration; success = within 1 mm and 1° and inside the limits (checked here, by FK);
        ik_cpu_mean_ms, ik_cpu_p99_ms: the same in CPU time of the solving thread
    ik_free_yaw_success_rate                 top-down poses over the source bin's floor, 2 cm inside
        its walls, any yaw, with the cell's collision checks on
    ruckig_mean_us, ruckig_p99_us            7-DoF state-to-state trajectories from random states
    line_success_rate, line_pieced           tilted descent lines into the source bin (5-40° from
        vertical, any azimuth, from a pre-pick 3 cm over the rim that IK reaches from home):
        the share whose joint path is fitted, and how many of those needed several pieces
    tracking_max_mm                          the tool tip against its planned path, over full
        pick-and-place motions (and the way home) in pybullet
    pick_moving_over_bound_through, ..._rest_to_rest   those motions' moving time (less the
        seal's and the release's dwell) over the lower bounds of motion.bounds through the
        same configurations at the Panda's limits: passing them, and stopping at each

Exit status 1 when a floor is missed. Timed loops run with the garbage collector off, as timeit
does; the load average is recorded with the figures, since other processes slow them down.
"""
from __future__ import annotations

import gc
import json
import math
import os
import sys
import time

import numpy as np

from scenes.cli import Parser

FLOORS = {  # figure: (comparison, bound)
    "ik_success_rate": (">=", 0.997),
    "ik_mean_ms": ("<=", 0.5),
    "ruckig_mean_us": ("<=", 20.0),
    "tracking_max_mm": ("<=", 2.0),
}


def rotation_angle_deg(R: np.ndarray) -> float:
    sin = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return math.degrees(math.atan2(sin, (np.trace(R) - 1) / 2))


def bench_ik(n: int, seed: int) -> dict:
    from motion.robot import Robot

    robot = Robot()
    rng = np.random.default_rng(seed)
    qs = robot.q_min + (robot.q_max - robot.q_min) * rng.random((n, robot.nq))
    targets = [robot.fk(q) for q in qs]
    times, cpu, ok = np.empty(n), np.empty(n), 0
    gc.disable()
    try:
        for i, T in enumerate(targets):
            c0 = time.thread_time()
            t0 = time.perf_counter()
            q = robot.ik(T)  # from home, never from the sampled configuration
            times[i] = time.perf_counter() - t0
            cpu[i] = time.thread_time() - c0
            if q is not None and robot.within_limits(q):
                F = robot.fk(q)
                ok += (np.linalg.norm(F[:3, 3] - T[:3, 3]) <= 1e-3
                       and rotation_angle_deg(F[:3, :3].T @ T[:3, :3]) <= 1.0)
    finally:
        gc.enable()
    # CPU time beside wall time: on a shared machine the wall-clock tail is mostly the
    # scheduler's time slices given to other processes
    return {"ik_success_rate": ok / n, "ik_mean_ms": float(times.mean() * 1e3),
            "ik_p99_ms": float(np.percentile(times, 99) * 1e3),
            "ik_cpu_mean_ms": float(cpu.mean() * 1e3),
            "ik_cpu_p99_ms": float(np.percentile(cpu, 99) * 1e3), "ik_poses": n}


def bench_free_yaw(n: int, seed: int) -> dict:
    import pybullet as pb

    from motion.collision import obstacles_from_pybullet
    from motion.robot import Robot
    from scenes.cell import Cell, CellLayout

    layout = CellLayout()
    client = pb.connect(pb.DIRECT)
    try:
        cell = Cell.build(client, layout)
        robot = Robot(layout.arm_base_pose, obstacles_from_pybullet(client, cell.static_ids))
    finally:
        pb.disconnect(client)
    box = layout.source_bin
    lo, hi = box.inner_bounds(margin=0.02)
    rng = np.random.default_rng(seed)
    ok, times = 0, np.empty(n)
    for i in range(n):
        x, y = rng.uniform(lo, hi)
        z = rng.uniform(box.floor_z + 0.005, box.rim_z)
        yaw = rng.uniform(-math.pi, math.pi)
        T = np.eye(4)
        c, s = math.cos(yaw), math.sin(yaw)
        T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = (x, y, z)
        t0 = time.perf_counter()
        q = robot.ik(T, free_yaw=True)
        times[i] = time.perf_counter() - t0
        if q is not None and robot.within_limits(q) and not robot.in_collision(q):
            F = robot.fk(q)
            axis_deg = math.degrees(math.acos(np.clip(F[:3, 2] @ T[:3, 2], -1.0, 1.0)))
            ok += np.linalg.norm(F[:3, 3] - T[:3, 3]) <= 1e-3 and axis_deg <= 1.0
    return {"ik_free_yaw_success_rate": ok / n, "ik_free_yaw_mean_ms": float(times.mean() * 1e3),
            "ik_free_yaw_poses": n}


def bench_ruckig(n: int, seed: int) -> dict:
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    from motion.robot import Robot

    robot = Robot()
    rng = np.random.default_rng(seed)
    otg, inp, traj = Ruckig(7), InputParameter(7), Trajectory(7)
    inp.max_velocity = robot.v_max.tolist()
    inp.max_acceleration = robot.a_max.tolist()
    inp.max_jerk = robot.j_max.tolist()
    span = robot.q_max - robot.q_min
    times, failures = np.empty(n), 0
    gc.disable()
    try:
        for i in range(n):
            inp.current_position = (robot.q_min + span * rng.random(7)).tolist()
            inp.current_velocity = (robot.v_max * rng.uniform(-0.5, 0.5, 7)).tolist()
            inp.current_acceleration = (robot.a_max * rng.uniform(-0.5, 0.5, 7)).tolist()
            inp.target_position = (robot.q_min + span * rng.random(7)).tolist()
            inp.target_velocity = (robot.v_max * rng.uniform(-0.5, 0.5, 7)).tolist()
            inp.target_acceleration = [0.0] * 7
            t0 = time.perf_counter()
            result = otg.calculate(inp, traj)
            times[i] = time.perf_counter() - t0
            failures += result not in (Result.Working, Result.Finished)
    finally:
        gc.enable()
    return {"ruckig_mean_us": float(times.mean() * 1e6),
            "ruckig_p99_us": float(np.percentile(times, 99) * 1e6), "ruckig_segments": n,
            "ruckig_failures": failures}


def bench_lines(n: int, seed: int) -> dict:
    from motion.planner import _pose
    from motion.robot import Robot
    from motion.trajectory import Line, PlanningError
    from scenes.cell import CellLayout

    robot = Robot()
    box = CellLayout().source_bin
    lo, hi = box.inner_bounds(margin=0.05)
    rng = np.random.default_rng(seed)
    fitted = pieced = tried = 0
    times, reasons = [], {}
    while tried < n:
        p = np.array([*rng.uniform(lo, hi), rng.uniform(box.floor_z + 0.02, box.floor_z + 0.11)])
        tilt, azimuth = math.radians(rng.uniform(5.0, 40.0)), rng.uniform(0.0, 2.0 * math.pi)
        a = np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth),
                      -math.cos(tilt)])
        p_pre = p - max(0.06, (box.rim_z + 0.03 - p[2]) / -a[2]) * a
        q_pre = robot.ik(_pose(p_pre, a), robot.home, free_yaw=True)
        if q_pre is None:
            continue  # a pre-pick out of reach is the IK's figure, not the line's
        tried += 1
        t0 = time.perf_counter()
        try:
            line = Line(robot, q_pre, p + 0.01 * a)
        except PlanningError as err:
            reason = str(err).split(" at ")[0].split(" within")[0]
            reasons[reason] = reasons.get(reason, 0) + 1
            continue
        times.append(time.perf_counter() - t0)
        fitted += 1
        pieced += len(line.pieces) > 1
    return {"line_success_rate": fitted / n, "line_pieced": pieced, "lines": n,
            "line_mean_ms": float(np.mean(times) * 1e3) if times else float("nan"),
            "line_failures": reasons}


def bench_tracking(n_picks: int, seed: int) -> dict:
    """Boxes of random size and mass at random places in the source bin, each picked and placed
    in the destination bin, then the way home."""
    import pybullet as pb

    from motion.bounds import rest_to_rest_s, through_s
    from motion.executor import Arm
    from scenes.cell import Cell, CellLayout

    layout = CellLayout()
    rng = np.random.default_rng(seed)
    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=client)
        pb.setTimeStep(1.0 / 240.0, physicsClientId=client)
        Cell.build(client, layout)
        arm = Arm(client, layout)
        box = layout.source_bin
        dest = layout.destination_bin
        lo, hi = box.inner_bounds(margin=0.07)
        worst, motion, plan_s, wall, placed, picks = 0.0, [], [], 0.0, 0, 0
        moving = through = rest = 0.0
        for _ in range(n_picks):
            half = rng.uniform([0.02, 0.02, 0.01], [0.06, 0.05, 0.04])
            mass = float(rng.uniform(0.05, 1.4))
            xy = rng.uniform(lo, hi)
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half.tolist(),
                                          physicsClientId=client)
            body = pb.createMultiBody(mass, col, basePosition=[*xy, box.floor_z + half[2]],
                                      baseOrientation=pb.getQuaternionFromEuler(
                                          [0, 0, float(rng.uniform(-math.pi, math.pi))]),
                                      physicsClientId=client)
            for _ in range(60):
                pb.stepSimulation(physicsClientId=client)
            top = pb.getAABB(body, physicsClientId=client)[1][2]
            t0 = time.perf_counter()
            plan = arm.plan_pick([*xy, top], [*dest.center_xy, dest.rim_z + 0.10])
            plan_s.append(time.perf_counter() - t0)
            if plan is None:
                pb.removeBody(body, physicsClientId=client)
                continue
            picks += 1
            t0 = time.perf_counter()
            record = arm.execute(plan)
            home = arm.go_home()
            wall += time.perf_counter() - t0
            worst = max(worst, record.tracking_max_mm, home.tracking_max_mm)
            motion.append(record.motion_time_s + home.duration_s)
            waypoints = [plan.q_start, *record.waypoints, arm.q.copy()]
            moving += home.duration_s + sum(st.duration_s for st in record.stages
                                            if st.name not in ("seal", "release"))
            through += through_s(waypoints, arm.robot)
            rest += rest_to_rest_s(waypoints, arm.robot)
            p = pb.getBasePositionAndOrientation(body, physicsClientId=client)[0]
            placed += bool(dest.contains_xy(np.asarray(p[:2])))
            pb.removeBody(body, physicsClientId=client)
    finally:
        pb.disconnect(client)
    return {"tracking_max_mm": worst, "picks_planned": picks, "picks_tried": n_picks,
            "picks_placed": placed, "pick_motion_mean_s": float(np.mean(motion)),
            "plan_mean_ms": float(np.mean(plan_s) * 1e3),
            "pick_wall_mean_s": wall / max(picks, 1),
            "pick_moving_over_bound_through": moving / through if through else None,
            "pick_moving_over_bound_rest_to_rest": moving / rest if rest else None}


def check_floors(figures: dict) -> dict:
    out = {}
    for name, (op, bound) in FLOORS.items():
        value = figures[name]
        out[name] = bool(value >= bound if op == ">=" else value <= bound)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m motion.benchmark", description=__doc__.split(
                    "\n")[0])
    parser.add_argument("--json", action="store_true", help="write one JSON object to stdout")
    parser.add_argument("--seed", type=int, default=0, help="seed of every random draw")
    parser.add_argument("--ik-poses", type=int, default=10_000)
    parser.add_argument("--free-yaw-poses", type=int, default=2_000)
    parser.add_argument("--ruckig-segments", type=int, default=10_000)
    parser.add_argument("--lines", type=int, default=300)
    parser.add_argument("--picks", type=int, default=8)
    args = parser.parse_args(argv)
    for name in ("ik_poses", "free_yaw_poses", "ruckig_segments", "lines", "picks"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    figures: dict = {"seed": args.seed, "load_average_1min": os.getloadavg()[0]}
    stages = [(bench_ik, args.ik_poses), (bench_free_yaw, args.free_yaw_poses),
              (bench_ruckig, args.ruckig_segments), (bench_lines, args.lines),
              (bench_tracking, args.picks)]
    for bench, n in stages:
        figures.update(bench(n, args.seed))
        if not args.json:
            print(f"{bench.__name__} done", file=sys.stderr)
    figures["floors_met"] = check_floors(figures)
    if args.json:
        json.dump(figures, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for key, value in figures.items():
            if key == "floors_met":
                continue
            floor = FLOORS.get(key)
            mark = ""
            if floor:
                verdict = "ok" if figures["floors_met"][key] else "MISSED"
                mark = f"   floor {floor[0]} {floor[1]}: {verdict}"
            print(f"{key:28s} {value:.4g}{mark}" if isinstance(value, float)
                  else f"{key:28s} {value}{mark}")
    return 0 if all(figures["floors_met"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
