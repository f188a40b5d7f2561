"""python -m tools.average --out FILE CHECKPOINT CHECKPOINT [...]

One checkpoint whose weights are the mean of those of several checkpoints of the same model: a
"model soup" (Wortsman et al., ICML 2022), such as the last checkpoints of one run, or a model
and the runs fine-tuned from it. The checkpoints must share the model config and the class
names; every float tensor is averaged in float32, and every other tensor must be equal in all of
them. The result is written atomically, with the sources and their sha256 recorded in it, and
loads like any checkpoint (`perception.evaluate --checkpoint FILE`).

Exit status 2 on bad arguments or checkpoints that cannot be averaged."""
from __future__ import annotations

import sys
from pathlib import Path

import torch

from perception.checkpoint import (CheckpointError, load_model, read_checkpoint, save_checkpoint,
                                   sha256_of)
from perception.model import ModelConfig
from scenes.cli import Parser


def average_state_dicts(state_dicts: list[dict], names: list[str]) -> dict:
    """The mean of the float tensors of `state_dicts` (float32), their other tensors taken as
    they are; raises CheckpointError naming the checkpoint (`names`) and tensor that differ in
    keys, shape, or value of a tensor that is not float."""
    first, n = state_dicts[0], len(state_dicts)
    for name, sd in zip(names[1:], state_dicts[1:]):
        if set(sd) != set(first):
            odd = sorted(set(sd) ^ set(first))
            raise CheckpointError(f"{name}: its weights differ from {names[0]}'s "
                                  f"({', '.join(odd[:4])})")
        for key, value in sd.items():
            if value.shape != first[key].shape:
                raise CheckpointError(f"{name}: {key} has shape {tuple(value.shape)}, "
                                      f"{names[0]} {tuple(first[key].shape)}")
            if not value.is_floating_point() and not torch.equal(value, first[key]):
                raise CheckpointError(f"{name}: {key} (not a float tensor) differs from "
                                      f"{names[0]}'s, so it cannot be averaged")
    return {key: (sum(sd[key].float() for sd in state_dicts) / n
                  if value.is_floating_point() else value.clone())
            for key, value in first.items()}


def average_checkpoints(paths: list[Path], out: Path) -> dict:
    """Write the average of the checkpoints `paths` to `out`; returns its record of sources."""
    # the first checkpoint is loaded as a model (which checks it fits); the others are read only
    model, class_names, first = load_model(paths[0])
    blobs = [first] + [read_checkpoint(p) for p in paths[1:]]
    names = [str(p) for p in paths]
    for name, blob in zip(names[1:], blobs[1:]):
        if ModelConfig.from_dict(dict(blob["model_config"])) != model.config:
            raise CheckpointError(f"{name}: its model config differs from {names[0]}'s")
        if list(blob["class_names"]) != class_names:
            raise CheckpointError(f"{name}: its class names differ from {names[0]}'s")
    model.load_state_dict(average_state_dicts([b["model"] for b in blobs], names))
    sources = [{"path": name, "sha256": sha256_of(p)} for name, p in zip(names, paths)]
    save_checkpoint(out, model, class_names, averaged_from=sources)
    return {"out": str(out), "averaged_from": sources}


def main(argv=None) -> int:
    p = Parser(prog="python -m tools.average",
               description="Average the weights of checkpoints of one model.")
    p.add_argument("checkpoints", nargs="+", type=Path, help="two or more checkpoints")
    p.add_argument("--out", required=True, type=Path, help="the averaged checkpoint to write")
    args = p.parse_args(argv)
    if len(args.checkpoints) < 2:
        p.error(f"give two or more checkpoints to average, not {len(args.checkpoints)}")
    if args.out.resolve() in {c.resolve() for c in args.checkpoints}:
        p.error(f"--out {args.out} is one of the checkpoints averaged; write elsewhere")
    try:
        record = average_checkpoints(args.checkpoints, args.out)
    except CheckpointError as e:
        print(f"tools.average: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {record['out']}: the mean of {len(record['averaged_from'])} checkpoints")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
