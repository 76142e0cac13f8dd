"""OpenCV's CSRT and KCF as `original`-style peers, on the same objects and protocol as `aatrack track`.

Runs in its own environment (.venv-peers, made by `make bench`): opencv-contrib's `cv2` and
opencv-python-headless's `cv2` cannot live in one environment, and the project keeps the headless
build (it needs no contrib module). Usage: .venv-peers/bin/python bench/peers.py SEQ [SEQ ...] (built sequences or single-object folders)
prints one JSON line.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from aatrack_track.evaluate import clip_box, f_max, start_index  # noqa: E402  (numpy only)


def _objects(name: str):
    """(frame reader, image size, [(frames, boxes, occluded), ...]) of a built sequence or a single-object folder."""
    from aatrack_track.sot import SotSequence, layout_of  # noqa: E402  (cv2 and numpy only)

    if layout_of(Path(name)) is not None:
        s = SotSequence(name)
        o = s.object(0)
        return s.image, s.size, [(list(o["frames"]), o["boxes"], o["occluded"])]
    d = ROOT / "build" / name
    tr = pq.read_table(d / "tracks.parquet").to_pydict()
    ft = pq.read_table(d / "frames.parquet").to_pydict()
    images = d / "source" / "images"
    objs = []
    for tid in sorted(set(tr["track_id"])):
        idx = [i for i, t in enumerate(tr["track_id"]) if t == tid]
        objs.append(([tr["frame"][i] for i in idx], np.array([[tr[k][i] for k in ("x", "y", "w", "h")] for i in idx], float),
                     np.array([tr["occluded"][i] for i in idx])))
    return (lambda f: cv2.imread(str(images / ft["image_name"][f]))), (ft["width"][0], ft["height"][0]), objs


def main(seqs: list[str]) -> dict:
    out = {}
    for name in seqs:
        read, size, objs = _objects(name)
        cache: dict[int, np.ndarray] = {}
        for peer, make in (("csrt", cv2.TrackerCSRT_create), ("kcf", cv2.TrackerKCF_create)):
            fms, steps, secs = [], 0, 0.0
            for frames, boxes, occluded in objs:
                if len(frames) < 10:
                    continue
                k0 = start_index({"boxes": boxes, "occluded": occluded}, size)  # where `aatrack track` starts too
                fr, bx, present = frames[k0:], boxes[k0:], ~occluded[k0:]
                for f in fr:
                    if f not in cache:
                        cache[f] = read(f)
                t = make()
                t.init(cache[fr[0]], tuple(int(v) for v in bx[0]))
                pred, conf = [], []
                for f in fr[1:]:
                    t0 = time.perf_counter()
                    ok, b = t.update(cache[f])  # decode excluded: frames are decoded once, above
                    secs += time.perf_counter() - t0
                    steps += 1
                    pred.append(clip_box(b, size) if ok else (0, 0, 0, 0))  # clipped, as `aatrack track` does
                    conf.append(1.0 if ok else 0.0)
                fms.append(f_max(bx[1:], present[1:], np.array(pred, float), np.array(conf)))
            out[f"{Path(name).name}_{peer}"] = {"f_final": round(float(np.mean(fms)), 4),
                                                "std": round(float(np.std(fms)), 4), "objects": len(fms),
                                                "steps_per_s_decode_excluded": round(steps / max(secs, 1e-9), 1)}
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1:])))
