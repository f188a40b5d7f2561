"""Checkpoints that carry their model config and class names, so they load without flags; and
loading of torchvision-layout ResNet weights."""
from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from perception.model import ModelConfig, OcclusionSegmentationModel
from scenes.files import replaced_atomically

FORMAT = "occlusion-segmentation-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that is missing, truncated or not one of ours; the message is one line
    that names the file."""


def sha256_of(path: Path) -> str:
    """Hex digest of a file's bytes: what a record names when it says which checkpoint it is of."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(path: Path, model: OcclusionSegmentationModel, class_names: list[str],
                    **extra) -> None:
    """Write atomically (a temporary file renamed over the target), so that an interrupted save
    never leaves a half-written checkpoint behind. `extra` (optimizer state, iteration, ...) must
    be made of tensors, numbers, strings, lists and dicts."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": FORMAT, "version": VERSION, "model_config": model.config.to_dict(),
            "class_names": list(class_names), "model": model.state_dict(), **extra}
    with replaced_atomically(path) as tmp:
        torch.save(blob, tmp)


def _damage(path: Path) -> str:
    """What is wrong with a file torch could not load, in a user's words."""
    with open(path, "rb") as f:
        head = f.read(4)
    if not head:
        return "the file is empty"
    if head != b"PK\x03\x04":
        return "not a torch checkpoint: it does not begin as one"
    return "truncated or corrupt"


def read_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - a damaged file fails in many ways inside torch.load
        # torch's own words (a byte value, an errno, a hint cut short) tell a user nothing
        raise CheckpointError(f"{path}: not a readable checkpoint ({_damage(path)}): give a "
                              "checkpoint written by perception.train") from e
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an occlusion segmentation checkpoint "
                              f"(written by perception.train, format {FORMAT!r})")
    if blob.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {blob.get('version')}, "
                              f"this code reads version {VERSION}")
    for key in ("model_config", "class_names", "model"):
        if key not in blob:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    return blob


def load_model(path: Path) -> tuple[OcclusionSegmentationModel, list[str], dict]:
    """(model in eval mode, class names, the whole checkpoint)."""
    blob = read_checkpoint(path)
    try:
        config = ModelConfig.from_dict(blob["model_config"])
        model = OcclusionSegmentationModel(config)
        model.load_state_dict(blob["model"])
    except (TypeError, ValueError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0]
        raise CheckpointError(f"{path}: checkpoint does not fit the model ({first[:160]})") from e
    if len(blob["class_names"]) != config.n_fg_class + 1:
        raise CheckpointError(f"{path}: {len(blob['class_names'])} class names for "
                              f"{config.n_fg_class} classes + background")
    return model.eval(), list(blob["class_names"]), blob


# Model settings a run started from another checkpoint (--init) may change: the input's size
# (no weight depends on it), the mask head's size and fine level (the layers they add keep
# their own initialisation) and a depth channel added to an RGB input (its weights in conv1
# start at zero); every other weight is loaded.
INIT_MAY_CHANGE = ("min_size", "max_size", "mask_size", "mask_fine_stride", "mask_fine_hidden",
                   "rgbd",
                   # how training samples proposals and ROIs: no weight depends on them
                   "rpn_batch", "rpn_pre_nms_train", "rpn_post_nms_train", "roi_batch",
                   "roi_pos_fraction")
STEM = "backbone.conv1.weight"  # the one weight that reads the input's channels


def load_init_weights(model: OcclusionSegmentationModel, blob: dict, path: Path) -> list[str]:
    """Load a checkpoint's weights into `model` to start a run from them. The two model configs
    must agree except in INIT_MAY_CHANGE; weights the checkpoint lacks (the layers such a
    change adds) keep their initialisation, and their names are returned. An RGB checkpoint
    loaded into an RGB-D model gets zero weights on the depth channel, so that the model starts
    as the checkpoint ended. Raises CheckpointError naming the setting or weight that does not
    fit."""
    # settings newer than the checkpoint take their defaults, as when loading it
    theirs = ModelConfig.from_dict(dict(blob["model_config"])).to_dict()
    ours = model.config.to_dict()
    differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
    fixed = [k for k in differ if k not in INIT_MAY_CHANGE]
    if fixed:
        raise CheckpointError(f"{path}: its model config differs from this run's flags in "
                              f"{', '.join(fixed)} (only {', '.join(INIT_MAY_CHANGE)} may change)")
    own = model.state_dict()
    weights = dict(blob["model"])
    if model.config.rgbd and not theirs.get("rgbd") and STEM in weights:
        stem = torch.zeros_like(own[STEM])
        stem[:, :3] = weights[STEM]
        weights[STEM] = stem
    elif theirs.get("rgbd") and not model.config.rgbd:
        raise CheckpointError(f"{path}: an RGB-D checkpoint cannot start an RGB model")
    unexpected = sorted(set(weights) - set(own))
    misfit = sorted(k for k in set(weights) & set(own) if weights[k].shape != own[k].shape)
    if unexpected or misfit:
        what = unexpected or misfit
        raise CheckpointError(f"{path}: weights do not fit this model ({', '.join(what[:4])})")
    model.load_state_dict(weights, strict=False)
    return sorted(set(own) - set(weights))


def load_torchvision_resnet(model: OcclusionSegmentationModel, path: Path) -> None:
    """Initialise the backbone (conv1, bn1, layer1..3) and every res5 (layer4) from a torchvision
    ResNet state_dict of the same depth and width; fc is ignored. Raises ValueError naming the
    keys that are missing or do not fit."""
    path = Path(path)
    if model.config.norm == "gn":
        raise ValueError("torchvision weights carry BatchNorm statistics: build the model with "
                         "norm 'frozen_bn' (or 'bn') to load them, not 'gn'")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - as in read_checkpoint
        raise ValueError(f"{path}: not a readable state_dict ({e})") from e
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: not a state_dict")
    targets = [("", model.backbone, ("conv1.", "bn1.", "layer1.", "layer2.", "layer3."))]
    targets.append(("layer4.", model.roi_heads.res5, None))
    if model.semantic_head is not None:
        targets.append(("layer4.", model.semantic_head.res5, None))
    for prefix, module, keep in targets:
        own = module.state_dict()
        sub = {}
        for key, value in sd.items():
            if key.endswith("num_batches_tracked"):
                continue
            if keep is not None and key.startswith(keep):
                sub[key] = value
            elif keep is None and key.startswith(prefix):
                # layer4.0.conv1.weight -> 0.conv1.weight (res5 is a Sequential of blocks)
                sub[key[len(prefix):]] = value
        missing = sorted(set(own) - set(sub))
        misfit = sorted(k for k in set(own) & set(sub) if own[k].shape != sub[k].shape)
        if missing or misfit:
            what = (f"missing {', '.join(missing[:4])}" if missing else
                    f"shape mismatch at {', '.join(misfit[:4])}")
            raise ValueError(f"{path}: does not fit a ResNet-{model.config.depth} of width "
                             f"{model.config.width} ({what})")
        module.load_state_dict({k: sub[k] for k in own}, strict=True)
