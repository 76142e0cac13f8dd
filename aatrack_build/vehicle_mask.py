"""Where the detector saw vehicles: dilated detection boxes per frame, as SfM masks and as a test on image points.

Vehicles leave the static reconstruction because a detector saw them, whether they move or are parked: the
boxes mask feature extraction (COLMAP reads one mask image per frame, black = no features), and a 3D point
that is still inside boxes in most of its observations is dropped by the cloud stage as ``vehicle``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from aatrack_core import schema


@dataclass(frozen=True)
class Margin:
    """How far a detection box is grown before it masks: one margin for the SfM masks, the cloud's vehicle test
    and the depth stage's stereo, so the three agree on what a vehicle covers."""

    frac: float = 0.1
    """Each box grows by this fraction of its width / height on every side: box edges of hand-drawn and detected
    boxes are off by a few percent of the object's size (the generator's jitter is 3 % per edge, one sigma)."""
    px: float = 4.0
    """... and by this many pixels: a SIFT keypoint's descriptor reaches a few pixels beyond it, so a keypoint
    just outside the box still describes the vehicle's edge."""


def boxes_by_frame(detections: Path, n_frames: int, margin: Margin, width: int, height: int) -> list[np.ndarray]:
    """Per frame, the dilated detection boxes as (k, 4) x0, y0, x1, y1 in pixels, clipped to the image."""
    d = schema.read_parquet(detections, "detections", columns=["frame", "x", "y", "w", "h"]).to_pydict()
    f = np.asarray(d["frame"], int)
    x, y, w, h = (np.asarray(d[k], float) for k in ("x", "y", "w", "h"))
    dx, dy = margin.frac * w + margin.px, margin.frac * h + margin.px
    B = np.column_stack([np.clip(x - dx, 0, width), np.clip(y - dy, 0, height),
                         np.clip(x + w + dx, 0, width), np.clip(y + h + dy, 0, height)])
    order = np.argsort(f, kind="stable")
    f, B = f[order], B[order]
    cuts = np.searchsorted(f, np.arange(n_frames + 1))
    return [B[cuts[i]:cuts[i + 1]] for i in range(n_frames)]


def boxes_digest(detections: Path) -> str:
    """A checksum of what the masks are made of (each box's frame and pixels), not of the file's other columns."""
    import hashlib

    d = schema.read_parquet(detections, "detections", columns=["frame", "x", "y", "w", "h"]).to_pydict()
    h = hashlib.sha256()
    for k in ("frame", "x", "y", "w", "h"):
        h.update(np.asarray(d[k], np.float64).tobytes())
    return h.hexdigest()


def write_masks(folder: Path, names: list[str], boxes: list[np.ndarray], width: int, height: int) -> float:
    """One PNG per frame, named as COLMAP looks for it (``<image name>.png``): white where features may be
    extracted, black inside the boxes. Returns the mean fraction of masked pixels."""
    folder.mkdir(parents=True, exist_ok=True)
    masked = 0.0
    for name, B in zip(names, boxes):
        m = np.full((height, width), 255, np.uint8)
        for x0, y0, x1, y1 in B:
            m[int(np.floor(y0)):int(np.ceil(y1)), int(np.floor(x0)):int(np.ceil(x1))] = 0
        masked += float((m == 0).mean())
        path = folder / f"{name}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), m):
            raise OSError(f"{path}: could not write the mask")
    return masked / max(len(names), 1)


def inside(boxes: list[np.ndarray], frame: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """For observations (frame index, pixel xy): True where the pixel lies inside one of that frame's boxes."""
    out = np.zeros(len(frame), bool)
    order = np.argsort(frame, kind="stable")
    fs = frame[order]
    cuts = np.searchsorted(fs, np.arange(len(boxes) + 1))
    for i, B in enumerate(boxes):
        a, b = cuts[i], cuts[i + 1]
        if a == b or not len(B):
            continue
        p = xy[order[a:b]]
        hit = ((p[:, None, 0] >= B[None, :, 0]) & (p[:, None, 0] < B[None, :, 2])
               & (p[:, None, 1] >= B[None, :, 1]) & (p[:, None, 1] < B[None, :, 3])).any(1)
        out[order[a:b]] = hit
    return out


def share_inside(row: np.ndarray, hit: np.ndarray, n_points: int) -> np.ndarray:
    """Per point, the share of its observations (``row``: the point of each one) that lie inside a box."""
    n_obs = np.bincount(row, minlength=n_points)
    n_hit = np.bincount(row, weights=hit, minlength=n_points)
    return n_hit / np.maximum(n_obs, 1)
