"""Overlay video of a tracker run: ground truth, the tracker's box, particles, clusters (yellow rings sized by weight)
and a score-map inset."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def write_video(seq, res: dict, path: Path, fps: float = 5.0) -> Path:
    W, H = seq.size
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    for k, f in enumerate(res["frames"]):
        img = seq.image(int(f)).copy()
        g = res["gt"][k]
        col = (0, 255, 0) if res["present"][k] else (0, 160, 255)
        cv2.rectangle(img, (int(g[0]), int(g[1])), (int(g[0] + g[2]), int(g[1] + g[3])), col, 1)
        dbg = res.get("debug", [{}] * len(res["frames"]))[k]
        pts = dbg.get("particles")
        if pts is not None:
            for u, v in np.asarray(pts)[::3]:
                cv2.circle(img, (int(u), int(v)), 1, (255, 255, 0), -1)
        cl = dbg.get("clusters") or []
        wmax = max((wt for _, wt in cl), default=1.0)
        for c, wt in cl:
            r = int(4 + 10 * wt / max(wmax, 1e-9))
            cv2.circle(img, (int(c[0]), int(c[1])), r, (0, 255, 255), 1, cv2.LINE_AA)
        b = res["pred"][k]
        cv2.rectangle(img, (int(b[0]), int(b[1])), (int(b[0] + b[2]), int(b[1] + b[3])),
                      (0, 0, 255) if not dbg.get("occluded") else (255, 0, 255), 2)
        sm = dbg.get("score")
        if sm is not None:
            s = np.clip(sm.scores / max(float(sm.scores.max()), 1e-6), 0, 1)
            inset = cv2.applyColorMap((255 * s).astype(np.uint8), cv2.COLORMAP_JET)
            inset = cv2.resize(inset, (128, 128), interpolation=cv2.INTER_NEAREST)
            img[4:132, W - 132:W - 4] = inset
        cv2.putText(img, f"frame {int(f)} conf {res['conf'][k]:.2f}" + (" occluded" if dbg.get("occluded") else ""),
                    (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        vw.write(img)
    vw.release()
    return path
