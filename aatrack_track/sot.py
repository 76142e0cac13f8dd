"""A public single-object sequence as the tracker sees it: GOT-10k, LaSOT, OTB / UAV123 or VOT folders.

No 3D context: the ``original`` and ``2d`` variants run on it (``aatrack track FOLDER``), so the appearance models
can be compared on the field's sequences. The layouts, by the files that name them:

- OTB / UAV123: ``groundtruth_rect.txt`` and the frames in ``img/`` (or beside it);
- LaSOT: ``groundtruth.txt``, ``full_occlusion.txt`` and ``out_of_view.txt``, the frames in ``img/``;
- GOT-10k: ``groundtruth.txt`` with the frames beside it, ``absence.label`` where given;
- VOT: a ``sequence`` file, ``groundtruth.txt``, the frames in ``color/``.

A box of NaN (or a VOT ``0`` line), an absence or full-occlusion flag or an out-of-view flag is an empty G_t.
"""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

from aatrack_core.errors import AatrackError, InputError
from aatrack_core.formats import read_sot_boxes as _read_boxes

IMAGE_EXT = (".jpg", ".jpeg", ".png", ".bmp")


def layout_of(path: Path) -> str | None:
    """The single-object layout of a folder ('otb', 'lasot', 'got10k', 'vot'), None when it is none of them."""
    p = Path(path)
    if not p.is_dir():
        return None
    if (p / "groundtruth_rect.txt").exists():
        return "otb"
    if (p / "groundtruth.txt").exists():
        if (p / "sequence").exists() or (p / "color").is_dir():
            return "vot"
        if (p / "full_occlusion.txt").exists() or (p / "img").is_dir():
            return "lasot"
        return "got10k"
    return None


def _read_flags(path: Path, n: int) -> np.ndarray:
    """0/1 flags, one a line or comma-separated on one line (LaSOT); absent file: all 0."""
    if not path.exists():
        return np.zeros(n, bool)
    vals = [t for t in re.split(r"[,\s]+", path.read_text().strip()) if t]
    if len(vals) != n or any(v not in ("0", "1", "0.0", "1.0") for v in vals):
        raise InputError(path, f"expected {n} flags of 0 or 1 (one per box), got {len(vals)}", field="flag")
    return np.array([float(v) > 0 for v in vals])


class SotSequence:
    """Frames and one object's boxes; the same interface as a built sequence for the variants without 3D."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        kind = layout_of(self.path)
        if kind is None:
            raise AatrackError(f"{self.path}: not a single-object sequence (no groundtruth_rect.txt or "
                               "groundtruth.txt)")
        self.kind = kind
        self.manifest = SimpleNamespace(name=self.path.name, source=SimpleNamespace(kind=kind, tracks=None))
        self.ground_truth = f"annotation ({kind})"
        gt_file = self.path / ("groundtruth_rect.txt" if kind == "otb" else "groundtruth.txt")
        boxes = _read_boxes(gt_file)
        img_dir = {"otb": self.path / "img", "lasot": self.path / "img", "vot": self.path / "color"}.get(kind, self.path)
        if kind == "otb" and not img_dir.is_dir():
            img_dir = self.path
        self.images = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_EXT) if img_dir.is_dir() else []
        if len(self.images) < len(boxes):
            raise InputError(gt_file, f"{len(boxes)} boxes but {len(self.images)} frames in {img_dir}",
                             field="frames")
        self.images = self.images[: len(boxes)]
        n = len(boxes)
        absent = ~np.all(np.isfinite(boxes), axis=1) | (boxes[:, 2] <= 0) | (boxes[:, 3] <= 0)
        for flag in {"lasot": ("full_occlusion.txt", "out_of_view.txt"), "got10k": ("absence.label",)}.get(kind, ()):
            absent |= _read_flags(self.path / flag, n)
        if absent.all():
            raise InputError(gt_file, "no frame has a box to start the tracker from", field="box")
        first = cv2.imread(str(self.images[0]))
        if first is None:
            raise AatrackError(f"{self.images[0]}: cannot read frame 0")
        self.size = (first.shape[1], first.shape[0])
        self._obj = {"frames": np.arange(n), "boxes": np.where(absent[:, None], 0.0, boxes), "occluded": absent,
                     "class_id": 0}
        self._cache = {0: first}

    def image(self, f: int) -> np.ndarray:
        im = self._cache.get(f)
        if im is None:
            im = cv2.imread(str(self.images[f]))
            if im is None:
                raise AatrackError(f"{self.images[f]}: cannot read frame {f}")
            self._cache = {f: im}  # a sequence is read in order: one frame kept
        return im

    def objects(self) -> list[int]:
        return [0]

    def object(self, tid: int) -> dict:
        if tid != 0:
            raise AatrackError(f"{self.path}: a single-object sequence has object 0 only, not {tid}")
        return self._obj
