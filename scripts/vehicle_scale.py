"""The vehicle-size scale of built generated sequences against their truth: the cloud stage's estimator
(``aatrack_build.scale``) run on each build's SfM poses, detections and ground plane.

    python scripts/vehicle_scale.py build/seq0 build/seq1 ...

The true scale is the altitude scale corrected by its error against the truth (``quality.json``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from aatrack_build import scale  # noqa: E402
from aatrack_core import schema  # noqa: E402
from aatrack_core.geometry import intrinsics_matrix, qvec_to_rotmat  # noqa: E402
from aatrack_core.ground import Ground  # noqa: E402


def error_pct(d: Path) -> tuple[float, dict]:
    gp = json.loads((d / "ground_plane.json").read_text())
    err = json.loads((d / "quality.json").read_text())["truth"]["reconstruction"]["scale_error_pct"]
    s_true = gp["scale"] / (1 + err / 100)
    ps = schema.read_parquet(d / "sfm/poses_sfm.parquet", "poses").to_pydict()
    det = schema.read_parquet(d / "detections.parquet", "detections",
                              columns=["frame", "class_id", "x", "y", "w", "h"]).to_pydict()
    fr = schema.read_parquet(d / "frames.parquet", "frames").to_pydict()
    R, t, s = np.array(gp["R"]), np.array(gp["t"]), gp["scale"]
    cams = []  # cameras in the ground frame divided by the scale: z = 0 is the ground, model units
    for r, q, tt, fx, fy, cx, cy in zip(ps["registered"], ps["qvec"], ps["tvec"], ps["fx"], ps["fy"], ps["cx"], ps["cy"]):
        Ri = qvec_to_rotmat(q) @ R.T if r else None
        cams.append((intrinsics_matrix(fx, fy, cx, cy), Ri, np.asarray(tt) - Ri @ t / s) if r else None)
    g = Ground.from_json(gp.get("ground_surface"))  # the local ground, in model units like the cameras
    g = Ground(g.x0 / s, g.y0 / s, g.cell / s, g.z / s)
    sm = scale.summary(scale.fit_boxes(cams, det, fr["width"][0], fr["height"][0], 1 / s, ground=g))
    return 100 * (sm["scale"] / s_true - 1), {**sm, "altitude_error_pct": err}


def main(dirs: list[str]) -> None:
    errs = []
    for d in map(Path, dirs):
        e, sm = error_pct(d)
        errs.append(e)
        print(f"{d.name:12s} boxes {sm['boxes']:5d}  error {e:+6.2f} %  quartiles ±{sm['iqr_pct']:.1f} %  "
              f"(altitude scale {sm['altitude_error_pct']:+.2f} %)")
    a = np.abs(errs)
    print(f"median {np.median(errs):+.2f} %, worst {errs[int(np.argmax(a))]:+.2f} %, within 5 %: {(a <= 5).sum()} "
          f"of {len(a)}")


if __name__ == "__main__":
    main(sys.argv[1:])
