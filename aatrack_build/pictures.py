"""Pictures of built artifacts, written next to them (checks may read truth/, stages may not)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from aatrack_core import manifest as mf
from aatrack_core.depth import DepthMaps
from aatrack_core.layout import Layout


def _colour(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    d = np.clip((np.nan_to_num(depth, nan=hi) - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~np.isfinite(depth) | (depth <= 0)] = 0
    return img


def depth_preview(layout: Layout, m: mf.Manifest, out: Path, n: int = 3) -> Path:
    """Rows of: frame | baked depth (colour-mapped, near = red) | true depth (generated sequences)."""
    dm = DepthMaps(layout.depth)
    frames = [f for f, ok in zip(dm.rows["frame"], dm.rows["has_depth"]) if ok]
    picks = [frames[int(k)] for k in np.linspace(0, len(frames) - 1, n)]
    _, images = mf.input_paths(m, layout)
    import pyarrow.parquet as pq

    names = pq.read_table(layout.frames, columns=["image_name"]).column(0).to_pylist()
    rows = []
    for f in picks:
        img = cv2.imread(str(images / names[f]))
        H, W = img.shape[:2]
        v, u = np.mgrid[0:H:2, 0:W:2]
        ours = dm.at(f, np.column_stack([u.ravel() + 1.0, v.ravel() + 1.0])).reshape(v.shape)
        lo, hi = np.nanpercentile(ours, 1), np.nanpercentile(ours, 99)
        tiles = [cv2.resize(img, (W // 2, H // 2)), _colour(ours, lo, hi)]
        tp = layout.truth / "depth" / f"{f:06d}.npz"
        if tp.exists():
            with np.load(tp) as z:
                t = z["depth"].astype(np.float32)
            tiles.append(cv2.resize(_colour(t, lo, hi), (W // 2, H // 2), interpolation=cv2.INTER_NEAREST))
        for k, label in enumerate(["frame %d" % f, "baked depth", "true depth"][: len(tiles)]):
            cv2.putText(tiles[k], label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2, cv2.LINE_AA)
        rows.append(np.hstack(tiles))
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out


def tracks_preview(layout: Layout, m: mf.Manifest, out: Path, n: int = 4) -> Path:
    """Frames with track ids and occlusion flags (green visible, orange occluded, dashed interpolated)."""
    import pyarrow.parquet as pq

    tr = pq.read_table(layout.tracks).to_pydict()
    names = pq.read_table(layout.frames, columns=["image_name"]).column(0).to_pylist()
    _, images = mf.input_paths(m, layout)
    busy = {}
    for f in tr["frame"]:
        busy[f] = busy.get(f, 0) + 1
    order = sorted(busy, key=lambda f: -busy[f])
    picks = sorted(order[: max(1, len(order) // 4)][:: max(1, len(order) // 4 // n)][:n]) or order[:n]
    tiles = []
    for f in picks:
        img = cv2.imread(str(images / names[f]))
        for t, ff, x, y, w, h, occ, src in zip(tr["track_id"], tr["frame"], tr["x"], tr["y"], tr["w"], tr["h"],
                                              tr["occluded"], tr["source"]):
            if ff != f:
                continue
            col = (0, 165, 255) if occ else (0, 220, 0)
            cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), col, 1 if src == "interpolated" else 2)
            cv2.putText(img, f"{t}{' occ' if occ else ''}", (int(x), max(int(y) - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                        0.45, col, 1, cv2.LINE_AA)
        tiles.append(img)
    while len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.vstack([np.hstack(tiles[k:k + 2]) for k in range(0, len(tiles), 2)])
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid, [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out
