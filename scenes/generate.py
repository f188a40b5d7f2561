"""python -m scenes.generate --out DIR --piles N --seed S [--objects K] [--workers W] [--backend ray]

Writes DIR/class_names.txt, DIR/pile_NNNNNN/frame_NNNN.npz (the original format plus depth, K,
cam_pose, pile id and seed) and DIR/annotations.json (COCO with amodal masks, COCOA style: each
annotation's `segmentation` is the whole mask, `visible_mask` and `invisible_mask` its parts, all
RLE), over every pile in DIR, those of earlier runs too. A pile is written into a hidden folder
and renamed into place when complete, so an interrupted run leaves no half pile, and a rerun
skips the piles already there. DIR/dataset.json keeps the seed and the objects drawn from: a
rerun with others is refused, as is a second run while one is writing the folder.
"""
from __future__ import annotations

import argparse
import io
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from scenes.catalog import CLASS_NAMES, DEFAULT_PILE_SIZE, SUCTIONABLE_IDS, resolve
from scenes.cli import Parser
from scenes.cluster import BackendError, check_backend
from scenes.files import FolderLocked, folder_lock, write_bytes_atomic
from scenes.masks import encode_rle, mask_bbox

MAX_OBJECTS = 40

PROG = "python -m scenes.generate"


def pile_dir(out: Path, pile_id: int) -> Path:
    return out / f"pile_{pile_id:06d}"


def written_piles(out: Path) -> list[int]:
    """The ids of the complete piles in the dataset folder `out` (those renamed into place)."""
    return sorted(int(d.name[len("pile_"):]) for d in out.glob("pile_*")
                  if d.is_dir() and d.name[len("pile_"):].isdigit()
                  and (d / "annotations.json").is_file())


def frame_annotations(frame, file_name: str) -> dict:
    """The COCO image record and its annotations (ids local to the pile, renumbered on merge)."""
    h, w = frame.observation.depth.shape
    anns = []
    for inst in frame.instances:
        whole = inst.whole
        y1, x1, y2, x2 = mask_bbox(whole)
        anns.append({
            "category_id": inst.label, "iscrowd": 0,
            "segmentation": encode_rle(whole), "area": int(whole.sum()),
            "bbox": [x1, y1, x2 - x1, y2 - y1],
            "visible_mask": encode_rle(inst.visible), "invisible_mask": encode_rle(inst.occluded),
            "visible_area": int(inst.visible.sum()),
            "occlude_rate": round(inst.occluded_ratio, 6),
            "instance_id": inst.instance_id,
        })
    image = {"file_name": file_name, "height": h, "width": w, "pile_id": frame.pile_id,
             "frame_index": frame.index, "seed": frame.seed}
    return {"image": image, "annotations": anns}


def pile_files(seed: int, pile_id: int, n_objects: int | None,
               object_ids: list[int] | None) -> tuple[dict[str, bytes], dict]:
    """One pile's files (its frames, then its annotations.json), by name, and its summary
    (frames, occluded ratios of its instances): built in memory, for whoever writes them."""
    # Imported here so that argument errors are reported before pybullet loads and prints.
    from scenes.dataset import pile_frames
    from scenes.world import World

    folder = pile_dir(Path("."), pile_id).name
    files, records, ratios = {}, [], []
    with World() as world:
        for frame in pile_frames(world, seed, pile_id, n_objects, object_ids):
            name = f"frame_{frame.index:04d}.npz"
            buf = io.BytesIO()
            np.savez_compressed(buf, **frame.arrays())
            files[name] = buf.getvalue()
            records.append(frame_annotations(frame, f"{folder}/{name}"))
            ratios.append([i.occluded_ratio for i in frame.instances])
    files["annotations.json"] = json.dumps(records).encode()
    return files, {"pile_id": pile_id, "frames": len(records), "occluded_ratios": ratios}


def write_pile(out: Path, pile_id: int, files: dict[str, bytes]) -> None:
    """A pile's files into its folder, which appears only whole (renamed from a hidden one)."""
    final = pile_dir(out, pile_id)
    work = out / f".{final.name}.partial"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    for name, data in files.items():
        write_bytes_atomic(work / name, data)
    os.replace(work, final)


def build_pile(out: Path, seed: int, pile_id: int, n_objects: int | None,
               object_ids: list[int] | None) -> dict:
    """Writes one pile; returns its summary (frames, occluded ratios of its instances)."""
    files, summary = pile_files(seed, pile_id, n_objects, object_ids)
    write_pile(out, pile_id, files)
    return summary


def _build_pile_star(args) -> dict:
    return build_pile(*args)


def merge_annotations(out: Path, pile_ids: list[int]) -> dict:
    """One COCO file over the piles, with globally unique image and annotation ids."""
    images, annotations = [], []
    for pile_id in pile_ids:
        for rec in json.loads((pile_dir(out, pile_id) / "annotations.json").read_text()):
            image = dict(rec["image"], id=len(images) + 1)
            images.append(image)
            for ann in rec["annotations"]:
                annotations.append(dict(ann, id=len(annotations) + 1, image_id=image["id"]))
    categories = [{"id": i, "name": n} for i, n in enumerate(CLASS_NAMES) if i > 0]
    return {"info": {"description": "ARC2017 objects in simulated piles, amodal masks"},
            "images": images, "annotations": annotations, "categories": categories}


def occlusion_summary(ratios: list[float]) -> dict:
    r = np.asarray(ratios, float)
    hist, edges = np.histogram(r, bins=10, range=(0.0, 1.0))
    return {"instances": int(r.size), "mean_occluded_ratio": float(r.mean()) if r.size else 0.0,
            "fraction_half_hidden": float((r >= 0.5).mean()) if r.size else 0.0,
            "histogram": {"edges": edges.round(2).tolist(), "counts": hist.tolist()}}


def parse_args(argv=None) -> argparse.Namespace:
    parser = Parser(prog=PROG, description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=Path, help="dataset folder")
    parser.add_argument("--piles", required=True, type=int, help="number of piles (>= 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the whole dataset")
    parser.add_argument("--objects", type=int, default=None,
                        help="objects per pile (default: random, 10 to 16)")
    parser.add_argument("--suctionable-only", action="store_true",
                        help="draw objects from the 23 a suction cup can hold")
    parser.add_argument("--only", default=None, metavar="NAMES",
                        help="comma-separated object names or ids to draw piles from")
    parser.add_argument("--workers", type=int, default=1, help="parallel processes")
    parser.add_argument("--backend", default="local",
                        help="local (this machine's processes, the default) or ray")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: a Ray cluster's address, or auto (default: a "
                             "Ray of --workers CPUs started here)")
    parser.add_argument("--first-pile", type=int, default=0,
                        help="id of the first pile (to grow a dataset with new piles)")
    args = parser.parse_args(argv)
    args.object_ids = list(SUCTIONABLE_IDS) if args.suctionable_only else None
    if args.only is not None:
        try:
            only = sorted({resolve(n).id for n in args.only.split(",") if n.strip()})
        except ValueError as e:
            parser.error(str(e))
        if not only:
            parser.error("--only names no object")
        args.object_ids = [i for i in only if args.object_ids is None or i in args.object_ids]
    pool = len(args.object_ids) if args.object_ids is not None else MAX_OBJECTS
    if args.piles < 1:
        parser.error(f"--piles must be at least 1, got {args.piles}")
    if args.objects is not None and not 1 <= args.objects <= pool:
        parser.error(f"--objects must be in 1..{pool} (the objects to draw from), "
                     f"got {args.objects}")
    if args.objects is None and pool < DEFAULT_PILE_SIZE[1]:
        parser.error(f"only {pool} objects to draw from: give --objects 1..{pool}")
    if args.workers < 1:
        parser.error(f"--workers must be at least 1, got {args.workers}")
    if args.seed < 0 or args.first_pile < 0:
        parser.error("--seed and --first-pile must be non-negative")
    try:
        check_backend(args.backend, args.address)
    except BackendError as e:
        parser.error(str(e))
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        probe = args.out / ".write_probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        parser.error(f"--out {args.out} is not a writable folder ({e.strerror})")
    return args


SETTINGS_FILE = "dataset.json"  # what the piles of a dataset folder were drawn with


def settings_of(args: argparse.Namespace) -> dict:
    """The settings every pile of one dataset shares (the pile ids may grow)."""
    return {"seed": args.seed, "objects": args.objects, "object_ids": args.object_ids}


def check_settings(out: Path, settings: dict) -> str | None:
    """Why the dataset in `out` cannot take piles drawn with `settings` (None: it can); a
    dataset without a settings file (none yet, or an older one) takes any."""
    path = out / SETTINGS_FILE
    if not path.exists():
        return None
    try:
        before = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        return f"{path} cannot be read ({err})"
    diff = [f"{k} {before.get(k)!r}, not {v!r}" for k, v in settings.items() if before.get(k) != v]
    if diff:
        return (f"{out} holds piles drawn with other settings ({'; '.join(diff)}): use the same "
                "ones to grow it, or choose another --out")
    return None


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        with folder_lock(args.out):
            problem = check_settings(args.out, settings_of(args))
            if problem:
                print(f"{PROG}: error: {problem}", file=sys.stderr)
                return 2
            write_bytes_atomic(args.out / SETTINGS_FILE, json.dumps(settings_of(args)).encode())
            print(json.dumps(run(args)))
    except FolderLocked as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    return 0


def _ray_piles(args: argparse.Namespace, todo: list[int], object_ids) -> Iterator[dict]:
    """The piles `todo` built as Ray tasks (`scenes.cluster`) and written here, by the driver,
    as each comes back; the summary of each. A pile whose task failed is not written: a run
    with the same settings builds it again."""
    from scenes.cluster import as_completed, ray_session
    with ray_session(args.workers, args.address) as ray:
        calls = {p: (args.seed, p, args.objects, object_ids) for p in todo}
        for pile_id, result, error in as_completed(ray, pile_files, calls):
            if error is not None:
                print(f"{PROG}: pile {pile_id} failed on Ray ({type(error).__name__}); the "
                      f"same command builds it again", file=sys.stderr)
                continue
            files, summary = result
            write_pile(args.out, pile_id, files)
            yield summary


def write_class_names(out: Path) -> None:
    """DIR/class_names.txt: line i names class id i, line 0 the background."""
    write_bytes_atomic(Path(out) / "class_names.txt", ("\n".join(CLASS_NAMES) + "\n").encode())


def run(args: argparse.Namespace) -> dict:
    """Builds the missing piles and the merged annotations; returns the run's summary."""
    out: Path = args.out
    object_ids = args.object_ids
    write_class_names(out)
    pile_ids = list(range(args.first_pile, args.first_pile + args.piles))
    todo = [p for p in pile_ids if not pile_dir(out, p).is_dir()]
    jobs = [(out, args.seed, p, args.objects, object_ids) for p in todo]
    start = time.perf_counter()
    frames, first_ratios, all_ratios = 0, [], []
    bar = tqdm(total=len(todo), unit="pile", desc="piles", disable=None)
    bar.update(0)
    if len(pile_ids) > len(todo):
        print(f"resuming: {len(pile_ids) - len(todo)} of {len(pile_ids)} piles already written",
              file=sys.stderr)
    pool = None
    if args.backend == "ray":
        results = _ray_piles(args, todo, object_ids)
    elif args.workers == 1:
        results = map(_build_pile_star, jobs)
    else:
        pool = mp.get_context("spawn").Pool(args.workers)
        results = pool.imap_unordered(_build_pile_star, jobs)
    for res in results:
        frames += res["frames"]
        first_ratios += res["occluded_ratios"][0] if res["occluded_ratios"] else []
        all_ratios += [r for frame in res["occluded_ratios"] for r in frame]
        bar.update(1)
        bar.set_postfix(frames=frames)
    bar.close()
    if pool is not None:
        pool.close()
        pool.join()
    elapsed = time.perf_counter() - start
    # over every pile in the folder, not this run's alone: a run with --first-pile grows it
    coco = merge_annotations(out, written_piles(out))
    write_bytes_atomic(out / "annotations.json", json.dumps(coco).encode())
    summary = {"seed": args.seed, "piles": pile_ids, "frames_written_now": frames,
               "seconds": round(elapsed, 2),
               "frames_per_s": round(frames / elapsed, 3) if frames else None,
               "first_frame_occlusion": occlusion_summary(first_ratios) if frames else None,
               "all_frames_occlusion": occlusion_summary(all_ratios) if frames else None,
               "images": len(coco["images"]), "annotations": len(coco["annotations"])}
    return summary


if __name__ == "__main__":
    raise SystemExit(main())
