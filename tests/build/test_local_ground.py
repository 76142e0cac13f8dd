"""A generated sequence on relief, built through the real pipeline: the local ground follows the terrain.

Figures measured on this build (``python -m bench.local_ground``): the height field's shape error 0.109 m RMS at
the cloud's ground points, the plane alone 0.271 m there; ground AbsRel with the scale error divided out 0.28 %
(0.91 % when the same build keeps the plane alone); ground normal 0.30 degrees (1.53 with the plane alone)."""

import json

import trimesh

from aatrack_build import quality
from aatrack_build.pipeline import Pipeline
from aatrack_core import manifest as mf

MANIFEST = """
name = "relief_tiny"
description = "tiny on a metre of relief"

[source]
kind = "synth"

[synth]
wander_m = 2.0
seed = 7
frames = 24
width = 480
height = 270
traffic_rate_per_s = 0.5
parked = 4
orbit_arc_deg = 30.0
orbit_radius_m = 14.0
drift_m = 4.0
relief_m = 1.0
relief_wavelength_m = 60.0

[stages.sfm]
first_octave = -1
threads = 1

[stages.depth]
stereo = false        # the ground is what is measured here: no stereo structure, no edge refinement
refine_edges = false
"""


def test_relief_is_followed_by_the_local_ground(tmp_path):
    man = tmp_path / "relief_tiny.toml"
    man.write_text(MANIFEST)
    p = Pipeline(mf.load(str(man)), tmp_path / "build")
    p.run(until="depth")
    lay = p.layout
    assert (lay.truth / "ground.json").exists()
    assert trimesh.load(str(lay.truth / "scene.ply"), process=False).vertices[:, 2].min() < -0.5  # the relief in it
    plane = json.loads(lay.ground_plane.read_text())
    assert plane["ground_relief_m"][1] - plane["ground_relief_m"][0] > 0.8  # the field has the relief's size
    shape = quality.ground_shape(lay)
    assert shape["local_shape_rms_m"] < 0.15 and shape["plane_shape_rms_m"] > 2 * shape["local_shape_rms_m"], shape
    rec = quality.reconstruction(lay)
    assert rec["ground_normal_error_deg"] < 1.0, rec
    dep = quality.depth(lay, every=4, rescale=1 + rec["scale_error_pct"] / 100)
    assert dep["ground_median_abs_rel_pct"] < 0.6, dep
