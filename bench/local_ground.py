"""The local ground against the plane alone on built sequences: ``python -m bench.local_ground ROOT:NAME ...``

For each build (a folder and a sequence name) it prints and writes (``bench/out/local_ground.json``) the built
ground's shape error against the true terrain, the scale and the height offset taken out (``quality.ground_shape``:
the height field, the plane alone and the cloud's ground points themselves, RMS and 95th percentile), the scale
error, and the depth maps' ground AbsRel as built and with the scale error divided out. Generated sequences with
relief (``[synth] relief_m``) carry their terrain in ``truth/ground.json``; flat ones (seq0, seq1, the sweep)
compare against the plane z = 0.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from aatrack_build import quality
from aatrack_core.fsutil import atomic_write_text
from aatrack_core.layout import Layout

OUT = Path(__file__).resolve().parent / "out"


def measure(root: Path, name: str) -> dict:
    lay = Layout(root, name)
    rec = quality.reconstruction(lay)
    dep = quality.depth(lay, every=5)
    shape = quality.ground_shape(lay)
    plane = json.loads(lay.ground_plane.read_text())
    e = rec["scale_error_pct"] / 100
    return {"build": f"{root}:{name}", "scale_error_pct": rec["scale_error_pct"],
            "ground_normal_error_deg": rec["ground_normal_error_deg"],
            "ground_abs_rel_pct": dep["ground_median_abs_rel_pct"],
            "ground_abs_rel_scale_removed_pct": quality.depth(lay, every=5, rescale=1 + e)["ground_median_abs_rel_pct"],
            "relief_m": plane.get("ground_relief_m"), **shape}


def main(args: list[str]) -> None:
    rows = []
    for a in args:
        root, _, name = a.rpartition(":")
        r = measure(Path(root), name)
        rows.append(r)
        print(f"{r['build']}: scale {r['scale_error_pct']:+.2f} %, normal {r['ground_normal_error_deg']:.2f} deg, "
              f"ground AbsRel {r['ground_abs_rel_pct']:.2f} % ({r['ground_abs_rel_scale_removed_pct']:.2f} % without "
              f"the scale error); ground shape error (scale and offset out, RMS / p95): local "
              f"{r['local_shape_rms_m']:.3f} / {r['local_shape_p95_m']:.3f} m, plane alone {r['plane_shape_rms_m']:.3f}"
              f" / {r['plane_shape_p95_m']:.3f} m, the points {r['points_shape_rms_m']:.3f} / "
              f"{r['points_shape_p95_m']:.3f} m ({r['ground_points']} ground points, offset "
              f"{r['points_offset_m']:+.3f} m); relief fitted {np.round(r['relief_m'], 2).tolist()}")
    OUT.mkdir(exist_ok=True)
    atomic_write_text(OUT / "local_ground.json", json.dumps(rows, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
