"""What the perception command lines share."""
from __future__ import annotations

import argparse
from pathlib import Path

import torch


def apply_threads(parser: argparse.ArgumentParser, threads: int | None) -> None:
    """Sets torch's CPU threads from --threads (None leaves torch's default); a count below 1 is
    a usage error (exit 2)."""
    if threads is None:
        return
    if threads < 1:
        parser.error("--threads must be >= 1")
    torch.set_num_threads(threads)


def add_dataset_args(parser: argparse.ArgumentParser) -> None:
    """--data DIR (our npz piles), or --coco FILE.json with --images DIR (`perception.coco`):
    the dataset a command reads."""
    parser.add_argument("--data", type=Path, help="dataset directory (npz piles)")
    parser.add_argument("--coco", type=Path, help="or a COCO-amodal annotations file "
                        "(perception.coco), instead of --data")
    parser.add_argument("--images", type=Path, help="the folder of --coco's images (default: "
                        "the file's folder)")


def check_dataset_args(parser: argparse.ArgumentParser, args) -> None:
    """A usage error (exit 2) unless one of --data and --coco is given, --coco a .json file,
    and --images only with it."""
    if (args.data is None) == (args.coco is None):
        parser.error("give the dataset as --data DIR or as --coco FILE.json, one of the two")
    if args.images is not None and args.coco is None:
        parser.error("--images goes with --coco")
    if args.coco is not None and args.coco.suffix.lower() != ".json":
        parser.error(f"--coco takes a COCO annotations file (.json), got {args.coco}")
