"""Plan from files: what the robot would pick in one RGB-D frame of one's own camera.

    python -m picker.plan --rgb IMG --depth DEPTH --intrinsics K.json [--cam-pose POSE.json]
                          [--bin BIN.json] [--target NAME] [--checkpoint CKPT] --out DIR

The frame goes through the planner as the task loop takes it (`picker.episode`): the segmenter,
the filters, the strategy's relations and decision, and the suction point with its approach;
only the arm's reach is not asked for (the loop's next candidate stands in where the arm cannot
plan one). DIR/decision.json holds the instances (visible and occluded masks as COCO RLE), what
rests on and hides what, the ranked candidates with their suction points in the camera's frame
and the base's, and, for a target, its removal sequence; DIR/decision.png draws the frame as the
trial reports draw their decision frames. `plan_frame` does the same for arrays in memory.

Files: colour as PNG or JPEG; depth as a 16-bit PNG in millimetres (`--depth-scale` for another
unit) or as float .npy/.npz in metres; intrinsics as {"fx", "fy", "cx", "cy"} or {"K": 3×3};
the camera's pose in the base frame as {"cam_pose": 4×4} (without it, the camera looks straight
down from the height of its median depth, its x along the base's x); the bin as {"min": [x, y,
floor z], "max": [x, y, rim z]} in the base frame, or as {"polygon": [[u, v], ...]}, the
corners of its rim in the image (without it, the whole image). Nothing here loads the simulator.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from motion.cups import CUPS, SMALL
from perception.depth import prepare
from picker.cup import push_params, suction_params
from picker.episode import TaskSpec, choose_on, look_at, seen_approach
from picker.look import Look
from picker.strategies import STRATEGIES, Decision, decide
from picker.suction_point import BinGeometry, SuctionPoint
from picker.trials import UsageError, target_spec
from scenes.catalog import by_id
from scenes.cli import Parser
from scenes.files import FolderLocked, folder_lock, write_bytes_atomic, write_text_atomic
from scenes.masks import encode_rle
from scenes.observation import Observation, backproject

PROG = "python -m picker.plan"
DEPTH_RANGE_M = (0.1, 5.0)  # median depths of a bin seen by a camera; outside: a wrong unit
MAX_CANDIDATES = 8  # ranked candidates written, each with its suction point


def task_spec(strategy: str = "support", target_label: int | None = None,
              cups: tuple[str, ...] = CUPS, **rest) -> TaskSpec:
    """The robot's task settings: its strategy, its cup's searches (a steep approach straight
    away when digging out a target, whose alternative is to give it up; clearing a bin, only
    when nothing else can be sealed on) and pushes; `rest`, the loop's other settings."""
    target = target_label is not None
    return TaskSpec(strategy=strategy, target_label=target_label,
                    suction=suction_params(steep=target),
                    steep_suction=None if target else suction_params(steep=True),
                    push=push_params(),
                    inner_suction=suction_params(steep=target, cup=SMALL) if SMALL in cups
                    else None, **rest)


class Unconstrained:
    """An arm that can plan every suction point: the loop's choice, short of the arm's reach."""

    def plan(self, suction, destination, label=None, pile_top_z=None):
        return suction

    def execute(self, plan):
        raise NotImplementedError("a plan from files is not executed")


@dataclass
class FramePlan:
    """What the planner made of a frame: its look (None when nothing was kept), the decision,
    the instance chosen and its suction point (None when nothing can be sealed on)."""

    look: Look | None
    decision: Decision | None
    chosen: int | None
    suction: SuctionPoint | None
    steep_cone: bool = False
    segment_s: float = 0.0
    plan_s: float = 0.0


def plan_frame(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
               segmenter, spec: TaskSpec, bin_geometry: BinGeometry) -> FramePlan:
    """The planner on one frame (depth in metres, `cam_pose` the camera's pose in the base
    frame): the loop's look and decision, and its first candidate that can be sealed on."""
    obs = Observation(rgb=rgb, depth=prepare(np.asarray(depth, np.float32)),
                      K=np.asarray(K, float), cam_pose=np.asarray(cam_pose, float))
    t0 = time.perf_counter()
    detected = segmenter.segment(obs)
    t1 = time.perf_counter()
    look = look_at(obs, detected, spec, bin_geometry)
    if look is None:
        return FramePlan(None, None, None, None, segment_s=t1 - t0)
    decision = decide(spec.strategy, look.instances, look.graph, spec.target_label,
                      look.quality, look.raised)
    choice, steep = choose_on(look, decision, Unconstrained())
    picked = choice.plan is not None
    return FramePlan(look, choice.decision or decision, choice.index if picked else None,
                     choice.suction if picked else None, steep, t1 - t0,
                     time.perf_counter() - t1)


# -- reading a frame ------------------------------------------------------------------------------

def read_rgb(path: Path) -> np.ndarray:
    if not path.is_file():
        raise UsageError(f"{path}: no such colour image file")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise UsageError(f"{path}: not an image (a PNG or JPEG colour image)")
    return np.ascontiguousarray(image[..., ::-1])


def read_depth(path: Path, scale: float | None = None) -> tuple[np.ndarray, float]:
    """The depth image in metres, and the metres per unit of the file it was read with: a PNG
    holds millimetres (16-bit), .npy and .npz metres, unless `scale` says otherwise."""
    suffix = path.suffix.lower()
    if not path.is_file():
        raise UsageError(f"{path}: no such depth file")
    if suffix == ".png":
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            raise UsageError(f"{path}: a depth PNG is one 16-bit channel")
        default = 0.001
    elif suffix in (".npy", ".npz"):
        try:
            raw = np.load(path, allow_pickle=False)
            if suffix == ".npz":
                names = raw.files
                raw = raw["depth"] if "depth" in names else (raw[names[0]] if len(names) == 1
                                                              else None)
        except (ValueError, OSError, EOFError) as err:
            raise UsageError(f"{path}: not a numpy depth file ({err})") from None
        if raw is None:
            raise UsageError(f"{path}: an .npz of several arrays needs one named 'depth'")
        default = 1.0
    else:
        raise UsageError(f"{path}: depth must be a 16-bit .png (mm) or a .npy/.npz (m)")
    if raw.ndim != 2:
        raise UsageError(f"{path}: depth must be one H×W channel, got shape {raw.shape}")
    unit = default if scale is None else scale
    depth = raw.astype(np.float32) * np.float32(unit)
    depth[~np.isfinite(depth) | (depth <= 0)] = 0.0  # no reading
    seen = depth[depth > 0]
    if seen.size == 0:
        raise UsageError(f"{path}: no pixel has a depth reading")
    median = float(np.median(seen))
    lo, hi = DEPTH_RANGE_M
    if not lo <= median <= hi:
        raise UsageError(f"{path}: median depth {median:.4g} m, read at {unit:g} m per unit, is "
                         f"not a bin seen by a camera ({lo:g} to {hi:g} m): give --depth-scale, "
                         f"the metres per unit of the file (0.001 for millimetres)")
    return depth, unit


def _json(path: Path, what: str):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{path}: no such {what} file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise UsageError(f"{path}: not JSON ({err})") from None


def read_intrinsics(path: Path) -> np.ndarray:
    data = _json(path, "intrinsics")
    try:
        if isinstance(data, dict) and "K" in data:
            K = np.asarray(data["K"], float)
        else:
            K = np.array([[data["fx"], 0.0, data["cx"]], [0.0, data["fy"], data["cy"]],
                          [0.0, 0.0, 1.0]], float)
    except (KeyError, TypeError, ValueError):
        K = None
    if K is None or K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise UsageError(f"{path}: intrinsics need fx, fy, cx and cy (pixels, fx and fy > 0), "
                         f"or K, a 3×3 matrix")
    return K


def read_pose(path: Path) -> np.ndarray:
    data = _json(path, "camera pose")
    try:
        T = np.asarray(data["cam_pose"] if isinstance(data, dict) else data, float)
    except (KeyError, TypeError, ValueError):
        T = None
    if (T is None or T.shape != (4, 4) or not np.isfinite(T).all()
            or not np.allclose(T[3], [0, 0, 0, 1])
            or not np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-3)):
        raise UsageError(f"{path}: the camera's pose is {{\"cam_pose\": 4×4}}, the base frame "
                         f"from the camera's: a rotation and a translation, last row 0 0 0 1")
    return T


def looking_down(depth: np.ndarray) -> np.ndarray:
    """A camera looking straight down from the height of its median depth, its x along the
    base's x: the base frame's z up, its floor where the camera sees the middle of its range."""
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = float(np.median(depth[depth > 0]))
    return T


def read_bin(path: Path, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray) -> BinGeometry:
    """The bin of a JSON file: {"min": [x, y, floor z], "max": [x, y, rim z]} in the base frame,
    or {"polygon": [[u, v], ...]}, the corners of its rim in the image (`bin_from_polygon`)."""
    data = _json(path, "bin")
    if isinstance(data, dict) and "polygon" in data:
        try:
            polygon = np.asarray(data["polygon"], float)
        except (TypeError, ValueError):
            polygon = np.zeros((0,))
        h, w = depth.shape
        if (polygon.ndim != 2 or polygon.shape[0] < 3 or polygon.shape[1] != 2
                or not np.all((polygon >= 0) & (polygon <= [w - 1, h - 1]))):
            raise UsageError(f"{path}: the bin's polygon is 3 or more [u, v] pixels of the "
                             f"{w}×{h} image, the corners of its rim")
        geo = bin_from_polygon(polygon, depth, K, cam_pose)
        if geo is None:
            raise UsageError(f"{path}: the depth image has no reading at the polygon's corners")
        return geo
    try:
        lo, hi = np.asarray(data["min"], float), np.asarray(data["max"], float)
    except (KeyError, TypeError, ValueError):
        lo = hi = None
    if lo is None or lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise UsageError(f"{path}: the bin is {{\"min\": [x, y, floor z], \"max\": [x, y, rim z]}} "
                         f"in the base frame (m), max above min, or {{\"polygon\": [[u, v], "
                         f"...]}}, its rim's corners in the image")
    return BinGeometry((lo[0], lo[1]), (hi[0], hi[1]), lo[2], hi[2])


CORNER_WINDOW_PX = 2  # a polygon corner's depth: the median reading within this many pixels
FLOOR_PERCENTILE = 2  # the floor: this percentile of the heights seen inside the polygon


def bin_from_polygon(polygon: np.ndarray, depth: np.ndarray, K: np.ndarray,
                     cam_pose: np.ndarray) -> BinGeometry | None:
    """The bin whose rim's inner corners lie at `polygon` ([u, v] pixels) in the image: its walls
    along the box in the base frame of the corners seen there, its rim at their median height,
    its floor the lowest of what is seen inside the polygon (FLOOR_PERCENTILE of its heights);
    None when a corner has no depth reading around it. The walls are taken as upright: a bin
    whose walls lean outward is taken as wide as its rim, and one whose walls do not run along
    the base's axes as its bounding box."""
    h, w = depth.shape
    corners = []
    for u, v in np.round(polygon).astype(int):
        r = CORNER_WINDOW_PX
        patch = depth[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1]
        seen = patch[np.isfinite(patch) & (patch > 0)]
        if not seen.size:
            return None
        z = np.zeros((h, w), bool)
        z[v, u] = True
        corners.append(backproject(np.where(z, float(np.median(seen)), 0.0), K, cam_pose, z)[0])
    corners = np.array(corners)
    inside = np.zeros((h, w), np.uint8)
    cv2.fillPoly(inside, [np.round(polygon).astype(np.int32)], 1)
    inside = inside.astype(bool) & np.isfinite(depth) & (depth > 0)
    floor = float(np.percentile(backproject(depth, K, cam_pose, inside)[:, 2], FLOOR_PERCENTILE))
    lo, hi = corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)
    return BinGeometry((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])), floor,
                       float(np.median(corners[:, 2])))


def whole_view(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray) -> BinGeometry:
    """A bin without walls around all the camera sees: its floor the lowest point seen."""
    pts = backproject(depth, K, cam_pose, depth > 0)
    lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
    floor = float(pts[:, 2].min())
    return BinGeometry((lo[0], lo[1]), (hi[0], hi[1]), floor, floor)


# -- writing the plan -----------------------------------------------------------------------------

def _round(v, digits: int = 5) -> list:
    return np.round(np.asarray(v, float), digits).tolist()


def _suction(sp: SuctionPoint, cam_pose: np.ndarray) -> dict:
    R, t = cam_pose[:3, :3], cam_pose[:3, 3]
    return {"pixel": [int(x) for x in sp.pixel], "cup": sp.cup, "quality": round(sp.quality, 4),
            "base": {"position": _round(sp.position), "normal": _round(sp.normal),
                     "approach": _round(sp.approach)},
            "camera": {"position": _round(R.T @ (sp.position - t)),
                       "normal": _round(R.T @ sp.normal), "approach": _round(R.T @ sp.approach)}}


def decision_record(plan: FramePlan, spec: TaskSpec) -> dict:
    """decision.json's content: the instances, their relations, the ranked candidates with
    their suction points, the choice, and the target's removal sequence."""
    look = plan.look
    out: dict = {"strategy": spec.strategy,
                 "task": "random" if spec.target_label is None else "target",
                 "target": None if spec.target_label is None else by_id(spec.target_label).name,
                 "seconds": {"segment": round(plan.segment_s, 4), "plan": round(plan.plan_s, 4)}}
    if look is None:
        return {**out, "instances": [], "decision": None, "chosen": None}
    g, cam_pose = look.graph, look.obs.cam_pose
    out["instances"] = [{"index": i, "name": inst.name, "label": int(inst.label),
                         "score": round(float(inst.score), 4),
                         "occluded_ratio": round(float(g.occluded_ratio(i)), 4),
                         "rests_on" if spec.strategy == "support" else "lies_on": g.occludees(i),
                         "visible": encode_rle(inst.visible), "occluded": encode_rle(inst.occluded)}
                        for i, inst in enumerate(look.instances)]
    d = plan.decision
    ranked = []
    for i in d.ranked():
        if len(ranked) == MAX_CANDIDATES:
            break
        sp = look.suction_of(i)
        sealable = sp is not None and sp.quality > 0
        ranked.append({"index": i, "name": look.instances[i].name,
                       "suction": _suction(sp, cam_pose) if sealable else None})
    out["decision"] = {"reason": d.reason, "destination": d.destination, "candidates": ranked}
    out["chosen"] = None if plan.chosen is None else {
        "index": plan.chosen, "name": look.instances[plan.chosen].name,
        "wider_cone": plan.steep_cone, "suction": _suction(plan.suction, cam_pose)}
    if d.target is not None:
        out["removal_sequence"] = g.removal_sequence(d.target)
    return out


def write_plan(plan: FramePlan, spec: TaskSpec, rgb: np.ndarray, out: Path, frame: dict) -> dict:
    """decision.json and decision.png in `out`, each written whole or not at all."""
    from picker.report import draw_frame, pack_frame

    record = {"frame": frame, **decision_record(plan, spec)}
    write_text_atomic(out / "decision.json", json.dumps(record, indent=1))
    if plan.look is not None:
        chosen = plan.look.instances[plan.chosen].name if plan.chosen is not None else "nothing"
        packed = pack_frame(rgb, plan.look.instances, plan.look.graph, plan.chosen,
                            f"{plan.decision.reason}: {chosen}",
                            seen_approach(plan.suction, plan.look.obs))
        draw_frame(packed, out / "decision.png")
    else:
        write_bytes_atomic(out / "decision.png", cv2.imencode(".png", rgb[..., ::-1])[1].tobytes())
    return record


# -- the command line -----------------------------------------------------------------------------

def parse_args(argv=None):
    p = Parser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--rgb", type=Path, required=True, help="colour image (PNG, JPEG)")
    p.add_argument("--depth", type=Path, required=True,
                   help="depth: 16-bit PNG (mm) or .npy/.npz (m)")
    p.add_argument("--depth-scale", type=float, help="metres per unit of the depth file "
                   "(default 0.001 for a PNG, 1 for .npy/.npz)")
    p.add_argument("--intrinsics", type=Path, required=True, help="JSON: fx, fy, cx, cy or K")
    p.add_argument("--cam-pose", type=Path, help="JSON: cam_pose, the base frame from the "
                   "camera's (default: looking straight down)")
    p.add_argument("--bin", type=Path, help="JSON: min, max of the bin in the base frame, "
                   "or polygon, its rim's corners in the image (default: the whole image)")
    p.add_argument("--target", help="a catalog object to dig out (default: random picking)")
    p.add_argument("--strategy", default="support", help=f"one of {', '.join(STRATEGIES)}")
    p.add_argument("--checkpoint", help="the segmenter's model (default: the shipped one)")
    p.add_argument("--out", type=Path, required=True, help="folder for decision.json and .png")
    return p.parse_args(argv)


def _load(args) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray, BinGeometry]:
    if args.depth_scale is not None and not args.depth_scale > 0:
        raise UsageError(f"--depth-scale must be positive, got {args.depth_scale}")
    if args.strategy not in STRATEGIES:
        raise UsageError(f"unknown strategy {args.strategy!r}; valid: {', '.join(STRATEGIES)}")
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out} is not a folder")
    rgb = read_rgb(args.rgb)
    depth, unit = read_depth(args.depth, args.depth_scale)
    if depth.shape != rgb.shape[:2]:
        raise UsageError(f"{args.depth}: depth is {depth.shape[0]}×{depth.shape[1]}, the colour "
                         f"image {rgb.shape[0]}×{rgb.shape[1]}: they must be the same frame")
    K = read_intrinsics(args.intrinsics)
    cam_pose = read_pose(args.cam_pose) if args.cam_pose else looking_down(depth)
    geo = read_bin(args.bin, depth, K, cam_pose) if args.bin else whole_view(depth, K, cam_pose)
    return rgb, depth, unit, K, cam_pose, geo


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        rgb, depth, unit, K, cam_pose, geo = _load(args)
        target = target_spec(args.target) if args.target else None
        if target is not None and not target.suctionable:
            print(f"{PROG}: warning: the catalog has {target.name} as not suctionable: what lies "
                  f"on it is planned, it itself is never sealed on", file=sys.stderr)
        from perception.checkpoint import CheckpointError
        from perception.segmenter import LearnedSegmenter
        from perception.shipped import ROBOT_COMPLETES
        try:
            segmenter = LearnedSegmenter(args.checkpoint, complete=ROBOT_COMPLETES)
        except CheckpointError as err:
            raise UsageError(str(err)) from None
        spec = task_spec(args.strategy, target.id if target else None)
        plan = plan_frame(rgb, depth, K, cam_pose, segmenter, spec, geo)
        args.out.mkdir(parents=True, exist_ok=True)
        frame = {"rgb": str(args.rgb), "depth": str(args.depth), "depth_scale": unit,
                 "shape": list(depth.shape), "K": _round(K), "cam_pose": _round(cam_pose),
                 "cam_pose_given": args.cam_pose is not None}
        with folder_lock(args.out):
            record = write_plan(plan, spec, rgb, args.out, frame)
    except (UsageError, FolderLocked) as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    chosen = record["chosen"]
    print(f"{len(record['instances'])} instances; "
          + (f"pick {chosen['name']} ({record['decision']['reason']})" if chosen
             else "nothing to pick") + f"; {args.out / 'decision.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
