"""The frames a trial run observed, saved as a dataset to train the segmenter on (beyond the
paper, whose authors annotated their frames by removing objects one by one by hand).

`FrameRecorder` is an episode's observer: every look the loop acts on, with the simulator's
exact masks of it, becomes a frame of the episode's pile, in the layout `scenes.generate`
writes (DIR/pile_NNNNNN/frame_NNNN.npz and the pile's annotations.json), the pile folder renamed
into place whole when the episode ends. `finish_dataset` then writes DIR/class_names.txt, one
COCO file over the piles (DIR/annotations.json), and the same frames as a COCO-amodal set of
images (DIR/coco, `perception.coco`): ready for `perception.train --init` fine-tuning.
"""
from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path

import numpy as np

from scenes.files import write_bytes_atomic, write_text_atomic

COCO_DIR = "coco"


class FrameRecorder:
    """Writes the frames of one episode (`picker.episode.Observer`) as pile `pile_id`."""

    def __init__(self, out: Path, pile_id: int, seed: int):
        from scenes.generate import pile_dir
        self.out, self.pile_id, self.seed = Path(out), pile_id, seed
        self.final = pile_dir(self.out, pile_id)
        self.work = self.out / f".{self.final.name}.partial"
        shutil.rmtree(self.work, ignore_errors=True)
        self.work.mkdir(parents=True)
        self.records: list[dict] = []

    def planned(self, attempt: int, look, chosen, suction, reason: str) -> None:
        from scenes.dataset import Frame
        from scenes.generate import frame_annotations
        seen = [t for t in look.obs.truth if t.visible.any()]
        if not seen:
            return
        frame = Frame(self.pile_id, self.seed, len(self.records), look.obs, seen)
        name = f"frame_{frame.index:04d}.npz"
        buf = io.BytesIO()
        np.savez_compressed(buf, **frame.arrays())
        write_bytes_atomic(self.work / name, buf.getvalue())
        self.records.append(frame_annotations(frame, f"{self.final.name}/{name}"))

    def attempted(self, record: dict) -> None:
        pass

    def close(self) -> None:
        """The pile folder, whole, in place of any earlier one (a resumed run's)."""
        write_text_atomic(self.work / "annotations.json", json.dumps(self.records))
        if self.final.exists():
            shutil.rmtree(self.final)
        os.replace(self.work, self.final)


def finish_dataset(out: Path) -> dict:
    """The dataset's class names, its COCO file over the piles written so far, and the COCO-amodal
    set of its images; the numbers of piles and frames."""
    from perception.coco import export
    from scenes.generate import merge_annotations, write_class_names, written_piles
    out = Path(out)
    write_class_names(out)
    piles = written_piles(out)
    merged = merge_annotations(out, piles)
    merged["info"] = {"description": "frames observed by the robot's trial runs, exact masks"}
    write_text_atomic(out / "annotations.json", json.dumps(merged))
    if merged["images"]:
        (out / COCO_DIR).mkdir(exist_ok=True)
        export(out, out / COCO_DIR)
    return {"piles": len(piles), "frames": len(merged["images"])}
