"""python -m scenes.benchmark [--piles N] [--workers W] [--json]

Dataset throughput (annotated 640×480 frames per second) and how heavily the piles occlude, on
freshly generated piles in a temporary folder. Floors: 3 frames/s with 2 workers; a mean occluded
ratio >= 0.2 with >= 20% of objects at least half hidden (first frame of each pile)."""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

from scenes.cli import Parser
from scenes.generate import parse_args, run


def main(argv=None) -> int:
    parser = Parser(prog="python -m scenes.benchmark", description=__doc__.split("\n")[0])
    parser.add_argument("--piles", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        summary = run(parse_args(["--out", str(Path(tmp) / "ds"), "--piles", str(args.piles),
                                  "--seed", str(args.seed), "--workers", str(args.workers)]))
    first, every = summary["first_frame_occlusion"], summary["all_frames_occlusion"]
    result = {
        "piles": args.piles, "workers": args.workers, "seed": args.seed,
        "frames": summary["frames_written_now"], "seconds": summary["seconds"],
        "frames_per_s": summary["frames_per_s"],
        "mean_occluded_ratio": round(first["mean_occluded_ratio"], 4),
        "fraction_half_hidden": round(first["fraction_half_hidden"], 4),
        "occluded_ratio_histogram": first["histogram"],
        "all_frames_mean_occluded_ratio": round(every["mean_occluded_ratio"], 4),
        "all_frames_fraction_half_hidden": round(every["fraction_half_hidden"], 4),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['frames']} frames of {args.piles} piles in {result['seconds']} s with "
              f"{args.workers} workers: {result['frames_per_s']} frames/s (floor 3)")
        print(f"first frames: mean occluded ratio {result['mean_occluded_ratio']} (floor 0.2), "
              f"{100 * result['fraction_half_hidden']:.1f}% of objects at least half hidden "
              f"(floor 20%)")
        print(f"all frames: mean occluded ratio {result['all_frames_mean_occluded_ratio']}, "
              f"{100 * result['all_frames_fraction_half_hidden']:.1f}% at least half hidden")
        counts = first["histogram"]["counts"]
        print("occluded ratio histogram (0.1 bins):", " ".join(str(c) for c in counts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
