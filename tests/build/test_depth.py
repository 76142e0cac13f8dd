"""Depth maps of the tiny sequence against its true depth (limits: the issue's; tiny measured 0.32 % ground AbsRel,
90 % of structure pixels marked nearer, 1.8 % of pure-ground pixels marked structure)."""

import numpy as np

from aatrack_build import depth, quality
from aatrack_core import schema
from aatrack_core.depth import DepthMaps, ground_depth


def test_depth_against_truth(tiny_build):
    d = quality.depth(tiny_build.layout)
    assert d["frames_evaluated"] == 40 and d["structure_pixels"] > 1000
    assert d["ground_median_abs_rel_pct"] <= 2.0
    assert d["structure_marked_nearer_pct"] >= 80.0
    assert d["ground_marked_structure_pct"] <= 3.0


def test_depth_for_every_registered_frame_and_exact_ground(tiny_build):
    lay = tiny_build.layout
    idx = schema.read_parquet(lay.depth_index, "depth_index").to_pydict()
    poses = schema.read_parquet(lay.poses, "poses").to_pydict()
    assert idx["frame"] == poses["frame"] and idx["has_depth"] == poses["registered"]
    dm = DepthMaps(lay.depth)
    f = dm.frames()[len(dm.frames()) // 2]
    g = dm.grid(f)
    H, W = g["depth"].shape
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [W * g["stride"], H * g["stride"]], (500, 2))
    z = dm.at(f, uv)
    s = g["stride"]
    cells = g["structure"][(uv[:, 1] // s).astype(int), (uv[:, 0] // s).astype(int)]
    assert (~cells).sum() > 100
    # ground pixels: exactly the ground's depth (the local ground on the plane, float32), not the grid's
    assert dm.ground.z.shape != (1, 1)  # the build's height field is what the reader uses
    np.testing.assert_allclose(z[~cells], ground_depth(g["K"], g["R"], g["t"], uv[~cells], dm.ground), rtol=1e-6)
    # and the ground's depth agrees with the ground-frame pose: the ray hits the ground
    R, t, K = g["R"], g["t"], g["K"]
    C = -R.T @ t
    ray = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))])
    X = C + (z[:, None] * ray) @ R
    np.testing.assert_allclose(dm.ground.above(X[~cells]), 0.0, atol=1e-3)
    # structure is nearer than the ground behind it
    if cells.any():
        assert np.all(z[cells] < ground_depth(K, R, t, uv[cells], dm.ground) + 1e-3)
    # outside the image: unknown
    assert np.isnan(dm.at(f, np.array([[-5.0, 10.0], [W * s + 3.0, 10.0]]))).all()
    # the structure's depth alone (occlusion tests): the same where structure is seen, +inf on the ground
    zs = dm.structure_at(f, uv)
    np.testing.assert_array_equal(zs[cells], z[cells])
    assert np.isposinf(zs[~cells & np.isfinite(z)]).all()
    assert np.isnan(dm.structure_at(f, np.array([[-5.0, 10.0]]))).all()


def _cap(centre, n, seed=0):
    """n points on the upper half of a 1.5 m sphere (what SfM sees of a canopy from above)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])
    return np.asarray(centre) + 1.5 * d / np.linalg.norm(d, axis=1, keepdims=True)


def _reach(V, centre):
    return float(np.linalg.norm(V - np.asarray(centre), axis=1).max())


def test_hulls_shrink_by_grow_m():
    cfg = depth.Config()
    for n, z in ((30, 6.0), (300, 6.0), (30, 2.6)):  # every piece: its outermost (noisiest) points pulled in
        c = (0.0, 0.0, z)
        P = _cap(c, n)
        P = P[P[:, 2] > cfg.min_height_m]
        V, F, k = depth.structure_mesh(P, cfg)
        assert k == 1 and len(F)
        used = P[P[:, 2] >= np.percentile(P[:, 2], 100 * cfg.hull_low_cut)]  # the lowest points (a trunk) left out
        assert V[:, 2].min() >= used[:, 2].min() - 1e-3
        reach, pts = _reach(V, used.mean(0)), _reach(used, used.mean(0))
        assert abs(reach - (pts + cfg.grow_m)) < 0.05, (n, z, reach, pts)


def _canopy_scene(seed=0):
    """A textured canopy (dark green disc) over a grey road with a red car half under its edge, 160 x 120 px."""
    rng = np.random.default_rng(seed)
    img = np.full((120, 160, 3), (128, 128, 128), np.uint8) + rng.integers(-12, 12, (120, 160, 3)).astype(np.uint8)
    img[70:90, 88:120] = (40, 40, 200)  # the car (BGR red), its left part under the canopy
    v, u = np.mgrid[0:120, 0:160]
    canopy = (u - 60) ** 2 + (v - 60) ** 2 < 36 ** 2
    leaves = np.stack([rng.integers(20, 60, (120, 160)), rng.integers(90, 150, (120, 160)),
                       rng.integers(20, 60, (120, 160))], -1).astype(np.uint8)
    img[canopy] = leaves[canopy]
    return img, canopy


def test_edge_refinement_moves_a_structure_edge_onto_the_image():
    """A canopy's silhouette built a few pixels too small on one side and too large on the other snaps to the
    canopy's outline; cells beyond the band keep their label; the car's pixels stay clear; reruns are identical."""
    img, canopy = _canopy_scene()
    v, u = np.mgrid[0:120, 0:160]
    built = (u - 57) ** 2 + (v - 60) ** 2 < 33 ** 2  # 6 px short on the right (over the car), 0 px on the left
    built |= (u < 28) & (abs(v - 60) < 8)  # and a ragged stub sticking out on the left, 4 px past the outline
    z = np.where(built, 20.0, 50.0).astype(np.float32)
    band = 4
    s, d = depth.refine_structure(img, built, z, band, 3)
    wrong_before, wrong_after = (built != canopy).sum(), (s != canopy).sum()
    assert wrong_after < 0.4 * wrong_before, (wrong_before, wrong_after)
    # the car's pixels outside the canopy stay background; new structure cells take the structure's depth
    car = np.zeros_like(canopy)
    car[70:90, 88:120] = True
    assert not (s & car & ~canopy).any()
    assert np.all(d[s & ~built] == 20.0)
    # only the band may change
    import cv2
    k = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    far = (cv2.erode(built.astype(np.uint8), k) > 0) | ~(cv2.dilate(built.astype(np.uint8), k) > 0)
    assert np.array_equal(s[far], built[far])
    s2, d2 = depth.refine_structure(img, built, z, band, 3)
    assert np.array_equal(s, s2) and np.array_equal(d, d2)


def test_two_baking_processes_give_the_same_maps_as_one(tiny_build, tmp_path):
    """``workers = 2`` bakes tiny's 40 frames in two spawned processes, each with its own ray scene: every map is
    the same bytes as the one-process build's, and the stage publishes them as before; its stamp's CPU seconds
    count the two processes' work."""
    import dataclasses
    import json
    import os
    import shutil

    from aatrack_build.pipeline import Pipeline
    from aatrack_core.fsutil import sha256_file

    shutil.copytree(tiny_build.layout.dir, tmp_path / "tiny")
    m = tiny_build.manifest
    stages = {k: dict(v) for k, v in m.stages.items()}
    stages["depth"] = {**stages.get("depth", {}), "workers": 2}
    p = Pipeline(dataclasses.replace(m, stages=stages), tmp_path)
    before = os.times()
    res = {s.stage: s.status for s in p.run(until="depth")}
    after = os.times()
    assert res["depth"] == "built" and res["sfm"] == "skipped"
    children = after.children_user + after.children_system - before.children_user - before.children_system
    assert children > 0 and json.loads(p.layout.stamp("depth").read_text())["cpu_seconds"] >= children - 0.01
    one = sorted(tiny_build.layout.depth.glob("*.npz"))
    two = sorted(p.layout.depth.glob("*.npz"))
    assert [f.name for f in one] == [f.name for f in two] and len(one) == 40
    assert [sha256_file(f) for f in one] == [sha256_file(f) for f in two]
