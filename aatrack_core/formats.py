"""Readers of the field's box files: single-object boxes (OTB / UAV123 / GOT-10k / VOT) and multi-object detection
text (MOTChallenge ``det.txt`` / ``gt.txt``, VisDrone-MOT). Every bad line raises one ``InputError`` naming the file,
the line and the field."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .errors import InputError
from .vehicles import CATEGORIES

MOT_CLASSES = {1: "Human", 2: "Human", 3: "Car", 4: "Bicycle", 5: "Motorbike", 7: "Human"}
"""MOTChallenge ``gt.txt`` class -> AU-AIR category (pedestrian, person on vehicle, car, bicycle, motorbike, static
person); its other classes (non-motorised vehicle, distractor, occluders, reflection) are not objects to track."""
VISDRONE_CLASSES = {1: "Human", 2: "Human", 3: "Bicycle", 4: "Car", 5: "Van", 6: "Truck", 7: "Motorbike",
                    8: "Motorbike", 9: "Bus", 10: "Motorbike"}
"""VisDrone class -> AU-AIR category (pedestrian, people, bicycle, car, van, truck, tricycle, awning-tricycle, bus,
motor); 0 (ignored region) and 11 (others) are left out."""
DETECTION_FORMATS = ("mot", "visdrone")


def read_sot_boxes(path: Path) -> np.ndarray:
    """One x, y, w, h box a line (commas, tabs or spaces); NaN boxes and VOT's one-number lines are empty."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "box file not found")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        parts = [t for t in re.split(r"[,\s]+", line.strip()) if t]
        if len(parts) == 1:
            parts = ["nan"] * 4  # a VOT special region (0: no target)
        if len(parts) != 4:
            raise InputError(path, f"expected 4 numbers x, y, w, h, got {len(parts)}", record=n, field="box")
        try:
            rows.append([float(t) for t in parts])
        except ValueError:
            raise InputError(path, f"not a number: {line.strip()!r}", record=n, field="box") from None
    if not rows:
        raise InputError(path, "no boxes")
    return np.array(rows, float)


def read_detection_text(path: Path, fmt: str, default_class: str = "Car") -> dict[str, np.ndarray]:
    """MOTChallenge or VisDrone-MOT text -> columns ``frame`` (1-based, as the file counts), ``hint_id`` (-1 where
    the file gives none), ``x, y, w, h, score``, ``class_id`` (AU-AIR category index) and ``line``.

    MOT ``det.txt`` (class column -1) boxes take ``default_class``; ``gt.txt`` rows with the consider flag 0 and
    classes that are not objects to track are left out, as are VisDrone's ignored regions and 'others'."""
    path = Path(path)
    if fmt not in DETECTION_FORMATS:
        raise InputError(path, f"unknown detection format {fmt!r} (known: {', '.join(DETECTION_FORMATS)})",
                         field="detections_format")
    if not path.exists():
        raise InputError(path, "detection file not found")
    if default_class not in CATEGORIES:
        raise InputError(path, f"default class {default_class!r} is not one of {CATEGORIES}", field="detection_class")
    out: dict[str, list] = {k: [] for k in ("frame", "hint_id", "x", "y", "w", "h", "score", "class_id", "line")}
    names = ("frame", "id", "x", "y", "w", "h", "score/consider", "class", "col9", "col10")
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = [t for t in re.split(r"[,\s]+", line.strip()) if t]
        if len(parts) < 6:
            raise InputError(path, f"expected at least 6 comma-separated numbers (frame, id, x, y, w, h, ...), "
                                   f"got {len(parts)}", record=f"line {n}", field="frame")
        vals = []
        for k, t in enumerate(parts):
            try:
                vals.append(float(t))
            except ValueError:
                raise InputError(path, f"not a number: {t!r}", record=f"line {n}",
                                 field=names[k] if k < len(names) else f"col{k + 1}") from None
        frame, tid, x, y, w, h = vals[:6]
        if frame < 1 or frame != int(frame):
            raise InputError(path, f"frame must be a whole number >= 1, got {parts[0]}", record=f"line {n}", field="frame")
        if not (w > 0 and h > 0):
            raise InputError(path, f"box width and height must be > 0, got {w:g} x {h:g}", record=f"line {n}", field="w")
        extra = vals[6:] + [-1.0] * (10 - len(vals))
        if fmt == "visdrone":
            score, cls = extra[0], int(extra[1])
            name = VISDRONE_CLASSES.get(cls)
            if name is None:
                continue
        else:
            score, cls = extra[0], int(extra[1])
            if cls < 0:  # det.txt: no class
                name = default_class
            else:  # gt.txt: the 7th column is the consider flag
                if score == 0:
                    continue
                name = MOT_CLASSES.get(cls)
                if name is None:
                    continue
        for k, v in (("frame", int(frame)), ("hint_id", int(tid) if tid >= 0 else -1), ("x", x), ("y", y),
                     ("w", w), ("h", h), ("score", score), ("class_id", CATEGORIES.index(name)), ("line", n)):
            out[k].append(v)
    return {k: np.asarray(v) for k, v in out.items()}
