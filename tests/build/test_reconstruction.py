"""sfm and cloud on the tiny generated sequence, through the real pycolmap and Open3D, measured against its truth.

Limits are the issue's acceptance figures (tiny measured: 100 % registered, Sim(3) error 0.08 % of the path,
metric error 0.06-0.09 % of altitude, scale error -0.25 %, ground normal 0.09-0.54 deg over repeated builds).
"""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from aatrack_build import colmap, quality, sfm
from aatrack_build.pipeline import Pipeline
from aatrack_core import schema
from aatrack_core.errors import StageError


def test_model_opens_in_colmap_and_poses_have_a_row_per_frame(tiny_build):
    lay = tiny_build.layout
    rec = colmap.read_model(lay.sfm / "model")
    poses = schema.read_parquet(lay.poses_sfm, "poses").to_pydict()
    frames = schema.read_parquet(lay.frames, "frames").to_pydict()
    assert poses["frame"] == frames["frame"] and poses["image_name"] == frames["image_name"]
    assert rec.num_reg_images() == sum(poses["registered"])
    names = {im.name for im in rec.images.values() if im.has_pose}
    assert names == {n for n, r in zip(poses["image_name"], poses["registered"]) if r}
    report = json.loads((lay.sfm / "report.json").read_text())
    timing = json.loads((lay.sfm / "timing.json").read_text())
    assert set(timing["s_per_frame"]) == {"extract", "match", "map"} and all(v > 0 for v in timing["s_per_frame"].values())
    assert report["registered"] == rec.num_reg_images() and report["unregistered_frames"] == [
        i for i, r in enumerate(poses["registered"]) if not r]
    assert any(p.name.startswith("colmap.INFO") for p in (lay.sfm / "log").iterdir())
    # the observation counts are the model's
    for im in rec.images.values():
        i = poses["image_name"].index(im.name)
        assert poses["observations"][i] == im.num_points3D


def test_reconstruction_against_truth(tiny_build):
    e = quality.reconstruction(tiny_build.layout)
    assert e["registered_fraction"] >= 0.98
    assert e["camera_error_sim3_pct_of_path"] <= 0.5
    assert e["camera_error_metric_pct_of_altitude"] <= 2.0
    assert abs(e["scale_error_pct"]) <= 2.0
    assert e["ground_normal_error_deg"] <= 1.0


def test_cloud_keeps_every_point_with_its_reason(tiny_build):
    lay = tiny_build.layout
    rec = colmap.read_model(lay.sfm / "model")
    pts = schema.read_parquet(lay.points, "points").to_pydict()
    assert len(pts["status"]) == rec.num_points3D()
    st = np.array(pts["status"])
    assert {"kept", "statistical"} <= set(st) <= {"kept", "vehicle", "near_camera", "statistical", "below_ground"}
    plane = schema.read_json(lay.ground_plane, "ground_plane")
    xyz = np.array(pts["xyz"])
    kept = xyz[st == "kept"]
    # ground frame: the plane is z = 0; nothing kept lies clearly below it
    assert np.quantile(kept[:, 2], 0.01) > -3 * plane["inlier_rms_m"] - 0.05
    # no kept point is near a camera
    poses = schema.read_parquet(lay.poses, "poses").to_pydict()
    C = np.array(poses["centre"])[np.array(poses["registered"])]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(C).query(kept)
    assert d.min() > 0.25 * np.median(C[:, 2]) * 0.99
    assert lay.points_ply.exists() and lay.points_ply.stat().st_size > 1000


@pytest.fixture
def tiny_copy(tiny_build, tmp_path):
    """A throw-away copy of the built tiny sequence (for changes and damage)."""
    shutil.copytree(tiny_build.layout.dir, tmp_path / "tiny", symlinks=True)
    return lambda stages=None: Pipeline(
        dataclasses.replace(tiny_build.manifest, stages={**tiny_build.manifest.stages, **(stages or {})}), tmp_path)


def test_a_bad_plane_stops_the_stage_with_its_numbers(tiny_copy):
    for local, said in ((True, r"the ground fits badly: \d+\.\d % of \d+ points lie on it"),
                        (False, r"ground plane fits badly: \d+\.\d % of \d+ points are inliers")):
        p = tiny_copy({"cloud": {"min_inlier_ratio": 0.999, "local_ground": local}})
        with pytest.raises(StageError, match=said):
            p.run(until="cloud")
        assert not p.layout.stamp("cloud").exists()


def test_too_few_registered_frames_is_explicit(tiny_copy):
    """Provoked by asking for more than there is; the sfm rerun is the real one (about 30 s on tiny)."""
    p = tiny_copy({"sfm": {"min_registered_fraction": 1.01}})
    with pytest.raises(StageError) as e:
        p.run(until="sfm")
    msg = str(e.value)
    assert "sfm registered 40/40 frames (100.0 % < 101 %)" in msg and "Try overlap" in msg and "COLMAP log" in msg


def test_frames_registered_to_the_keyframes_are_adjusted_with_the_model(tiny_copy):
    """tiny with every second frame mapped, the other 20 extracted from the image scaled to 320 px wide
    (``register_max_image_size``), registered by absolute pose and then adjusted with the model
    (``final_ba_iterations``): their keypoints are in the frame's pixels and none in a vehicle's box; every frame
    is in the written model with observations of its own, and the poses hold the reconstruction bars against the
    truth."""
    from aatrack_build import vehicle_mask

    p = tiny_copy({"sfm": {"keyframe_step": 2, "final_ba_iterations": 1, "final_ba_max_observations": 80,
                           "register_max_image_size": 320}})
    p.run(until="cloud")
    report = json.loads((p.layout.sfm / "report.json").read_text())
    timing = json.loads((p.layout.sfm / "timing.json").read_text())["timing_s"]
    assert report["keyframes"] == 20 and report["registered_by_absolute_pose"] >= 18 and "final_ba_s" in timing
    assert report["frames_extracted_scaled"] == 20 and report["scaled_max_image_size"] == 320
    fr = schema.read_parquet(p.layout.frames, "frames").to_pydict()
    W, H, index = fr["width"][0], fr["height"][0], {n: i for i, n in enumerate(fr["image_name"])}
    db = max(p.layout.cache("sfm").glob("matches-*.db"), key=lambda d: d.stat().st_mtime)  # this run's
    with colmap.pycolmap.Database.open(str(db)) as d:
        kp = {index[im.name]: d.read_keypoints(im.image_id)[:, :2] for im in d.read_all_images()}
    boxes = vehicle_mask.boxes_by_frame(p.layout.detections, len(kp), vehicle_mask.Margin(0.0, 0.0), W, H)
    for f, xy in kp.items():
        assert xy[:, 0].max() > 0.9 * W and xy[:, 1].max() > 0.9 * H, f  # scaled back to the frame's pixels
        assert not vehicle_mask.inside(boxes, np.full(len(xy), f), xy).any(), f
    assert np.median([len(kp[f]) for f in kp if f % 2]) < 0.8 * np.median([len(kp[f]) for f in kp if f % 2 == 0])
    rec = colmap.read_model(p.layout.sfm / "model")
    assert rec.num_reg_images() == 40 and min(im.num_points3D for im in rec.images.values()) >= 30
    keys = set(sfm.keyframes(sorted(im.name for im in rec.images.values()), 2))
    added = [im.num_points3D for im in rec.images.values() if im.name not in keys]
    assert len(added) >= 18 and max(added) <= 80  # at most the cap each, spread over the image
    e = quality.reconstruction(p.layout)
    assert e["registered_fraction"] >= 0.98 and e["camera_error_sim3_pct_of_path"] <= 0.5
    assert abs(e["scale_error_pct"]) <= 2.0 and e["ground_normal_error_deg"] <= 1.0


def test_models_the_mapper_broke_apart_are_joined_on_their_shared_frames(tiny_copy, tmp_path):
    """The mapper's break (a survey's turn in the sweep) provoked by mapping tiny's frames in two parts that share 6
    frames: parts sharing fewer frames than asked stay apart; joined and mapped on with the GPS as pose priors
    (``sfm._joined``, as the stage does), every frame is in one model within the camera bar against the truth."""
    from aatrack_core import manifest as mf

    p = tiny_copy()
    fr = schema.read_parquet(p.layout.frames, "frames").to_pydict()
    names = fr["image_name"]
    db = tmp_path / "matches.db"
    shutil.copy(max(p.layout.cache("sfm").glob("matches-*.db"), key=lambda d: d.stat().st_mtime), db)
    image_dir = mf.input_paths(p.manifest, p.layout)[1]
    cfg = p.config("sfm")
    parts = {}
    for k, part in enumerate((names[:24], names[18:])):
        found = colmap.incremental_map(db, image_dir, tmp_path / f"part{k}", sfm.map_options(cfg, False, tuple(part)))
        parts[k] = colmap.largest(found)[0]
    assert [r.num_reg_images() for r in parts.values()] == [24, 22]
    assert [r.num_reg_images() for r in colmap.join_overlapping(parts, 7).values()] == [24, 22]
    out = sfm._joined(cfg, db, image_dir, tmp_path / "maps", sfm.map_options(cfg, False), len(names), parts,
                      sfm._prior_positions(fr))
    assert len(out) == 1 and out[0].num_reg_images() == 40
    centres = {n: v["centre"] for n, v in colmap.poses(out[0]).items()}
    truth = np.array(schema.read_parquet(p.layout.truth / "poses.parquet", "truth_poses").to_pydict()["centre"])
    S = np.array([centres[n] for n in names])
    s, R, t = quality.align(S, truth, True)
    path = np.linalg.norm(np.diff(truth, axis=0), axis=1).sum()
    assert 100 * np.sqrt(np.mean(np.sum((s * S @ R.T + t - truth) ** 2, 1))) / path <= 0.5
    with colmap.pycolmap.Database.open(str(db)) as d:  # the priors were for the join: the database holds none
        assert d.num_pose_priors() == 0


def test_the_observations_a_registered_frame_adds_are_spread_over_the_image():
    """Half the points crowd one corner: the subset takes every cell's first point before any cell's second, so
    the corner gets no more than its share."""
    rng = np.random.default_rng(0)
    xy = np.r_[rng.uniform([0, 0], [960, 540], (500, 2)), rng.uniform([0, 0], [60, 60], (500, 2))]
    keep = colmap.spread_subset(xy, 300, 960, 540)
    assert len(keep) == 300 and len(set(keep.tolist())) == 300 and (np.diff(keep) > 0).all()
    cell = (xy[keep, 1] * 9 // 540).astype(int) * 16 + (xy[keep, 0] * 16 // 960).astype(int)  # a 16 x 9 grid
    counts = np.bincount(cell, minlength=144)
    occupied = np.bincount((xy[:, 1] * 9 // 540).astype(int) * 16 + (xy[:, 0] * 16 // 960).astype(int), minlength=144)
    assert counts.max() - counts[occupied >= counts.max()].min() <= 1  # cells with points to give are level
    assert (xy[keep, 0] < 60).mean() < 0.1  # the corner's 500 of 1000 points give under a tenth
    assert colmap.spread_subset(xy[:200], 300, 960, 540).tolist() == list(range(200))


def test_no_feature_is_extracted_inside_a_detection_box(tiny_build):
    """The boxes mask SIFT: vehicles, moving or parked, give no keypoints, so no matches and no points."""
    from aatrack_build import vehicle_mask

    lay = tiny_build.layout
    rec = colmap.read_model(lay.sfm / "model")
    fr = schema.read_parquet(lay.frames, "frames").to_pydict()
    boxes = vehicle_mask.boxes_by_frame(lay.detections, len(fr["frame"]), vehicle_mask.Margin(0.0, 0.0),
                                        fr["width"][0], fr["height"][0])
    index = {n: i for i, n in enumerate(fr["image_name"])}
    frame, xy = [], []
    for im in rec.images.values():
        for p in im.points2D:
            frame.append(index[im.name])
            xy.append(p.xy)
    assert sum(len(b) for b in boxes) > 50 and len(xy) > 10000
    assert not vehicle_mask.inside(boxes, np.array(frame), np.array(xy)).any()


def test_a_point_seen_in_boxes_in_most_of_its_observations_is_a_vehicle():
    from aatrack_build import vehicle_mask

    boxes = [np.array([[10.0, 10.0, 20.0, 20.0]]), np.zeros((0, 4)), np.array([[0.0, 0.0, 5.0, 5.0]])]
    frame = np.array([0, 0, 1, 2, 2])
    xy = np.array([[15.0, 15.0], [25.0, 15.0], [15.0, 15.0], [4.9, 4.9], [5.0, 1.0]])
    hit = vehicle_mask.inside(boxes, frame, xy)
    assert hit.tolist() == [True, False, False, True, False]
    # points 0..2 observed by those rows: point 0 inside in one of two, point 1 in one of three, point 2 unseen
    share = vehicle_mask.share_inside(np.array([0, 1, 0, 1, 1]), hit, 3)
    assert share.tolist() == [0.5, 1 / 3, 0.0]
