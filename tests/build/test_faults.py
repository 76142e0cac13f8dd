"""A build survives SIGKILL, skips what is fresh, reruns exactly what a change touches, and never uses a damaged artifact."""

import dataclasses
import math
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from aatrack_build.pipeline import Pipeline
from aatrack_core import schema
from aatrack_core.fsutil import sha256_file

ROOT = Path(__file__).resolve().parents[2]


def _outputs(p: Pipeline, stages=None) -> dict[str, str]:
    """Every output file of the finished stages, by path relative to the sequence folder, with its checksum."""
    out = {}
    for s in stages or [s.name for s in p.stages()]:
        stamp = p.read_stamp(s)
        assert stamp is not None, f"{s} did not finish"
        for rel in stamp["outputs"]:
            path = p.layout.dir / rel
            files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
            for f in files:
                out[f.relative_to(p.layout.dir).as_posix()] = sha256_file(f)
    return out


def _copy(tiny_build, root: Path) -> Pipeline:
    shutil.copytree(tiny_build.layout.dir, root / "tiny")
    return Pipeline(tiny_build.manifest, root)


def _sfm_with(tiny_build, root: Path, overrides: dict) -> Pipeline:
    """The copy in ``root`` with these sfm settings on top of tiny's, built up to sfm."""
    m = tiny_build.manifest
    stages = {k: dict(v) for k, v in m.stages.items()}
    stages["sfm"] = {**stages.get("sfm", {}), **overrides}
    p = Pipeline(dataclasses.replace(m, stages=stages), root)
    p.run(until="sfm")
    return p


def _kill_during(root: Path, force: str, ready, timeout: float = 300) -> None:
    """Start `aatrack build tiny --force STAGE` and SIGKILL it once ready(layout_dir) is true."""
    env = {**os.environ, "AATRACK_QUIET": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "aatrack_build.cli", "build", "tiny", "--root", str(root),
                             "--force", force], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    try:
        while not ready(root / "tiny"):
            assert proc.poll() is None, f"the build ended before it could be killed: {proc.stderr.read().decode()[-500:]}"
            assert time.time() - t0 < timeout
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL


def _features_extracted(d: Path) -> bool:
    return any((d / ".cache" / "sfm").glob("features-*.db"))


def _some_depth_baked(d: Path) -> bool:
    m = d / ".work" / "depth" / "maps"
    return m.is_dir() and len(list(m.glob("0*.npz"))) >= 5


@pytest.mark.parametrize("stage,ready", [("sfm", _features_extracted), ("depth", _some_depth_baked)])
def test_sigkill_then_rerun_gives_the_uninterrupted_artifacts(tiny_build, tmp_path, stage, ready):
    reference = _outputs(tiny_build)
    p = _copy(tiny_build, tmp_path)
    shutil.rmtree(p.layout.cache("sfm"), ignore_errors=True)  # extract again: the kill lands in matching or mapping
    _kill_during(tmp_path, stage, ready)
    assert not p.layout.stamp(stage).exists()  # the killed stage does not pass for finished
    if stage == "depth":  # the rerun bakes the rest on the stereo structure fused before the kill
        assert (p.layout.work("depth") / "stereo_structure.npz").exists()
    assert p.state(stage).status == "missing"
    p.run(until="check")
    got = _outputs(p)
    assert got.keys() == reference.keys()
    assert [k for k in got if got[k] != reference[k]] == []


def test_depth_maps_baked_by_other_code_before_a_kill_are_not_resumed(tiny_build, tmp_path, monkeypatch):
    """A kill leaves the depth stage's finished maps for the rerun; if the code changed in between, those maps are
    the old code's and are baked again. (A code change between a kill and its rerun cannot be provoked from
    outside: the old code is stood in for by a code version and a bake that zeroes the depths, and the kill by an
    exception after three maps.)"""
    import aatrack_build.pipeline as pipeline
    from aatrack_build import depth

    p = _copy(tiny_build, tmp_path)
    reference = {f.name: sha256_file(f) for f in sorted(tiny_build.layout.depth.glob("0*.npz"))}
    real_bake, real_version, baked = depth.Baker.bake, pipeline.code_version, []

    def old_bake(self, R, t, image=None):
        if len(baked) == 3:
            raise RuntimeError("killed")
        baked.append(1)
        out = real_bake(self, R, t, image)
        return {**out, "depth": np.zeros_like(out["depth"])}

    monkeypatch.setattr(depth.Baker, "bake", old_bake)
    monkeypatch.setattr(pipeline, "code_version", lambda mod: "the old code")
    with pytest.raises(RuntimeError, match="killed"):
        depth.run(p.config("depth"), p.layout, p.manifest)
    assert len(list((p.layout.work("depth") / "maps").glob("0*.npz"))) == 3
    monkeypatch.setattr(depth.Baker, "bake", real_bake)
    monkeypatch.setattr(pipeline, "code_version", real_version)
    depth.run(p.config("depth"), p.layout, p.manifest)
    got = {f.name: sha256_file(f) for f in sorted(p.layout.depth.glob("0*.npz"))}
    assert got == reference


def test_nothing_changed_skips_every_stage(tiny_build, tmp_path):
    p = _copy(tiny_build, tmp_path)
    p.run(until="check")  # first run on the copy: checksums of the moved files are computed once
    env = {**os.environ, "AATRACK_QUIET": "0"}
    r = subprocess.run([sys.executable, "-m", "aatrack_build.cli", "build", "tiny", "--root", str(tmp_path), "--until",
                        "check"], cwd=ROOT, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("fresh, skipped") == len(p.stages())  # its time is measured by make bench (noop_rebuild)


def test_a_change_reruns_exactly_the_stages_downstream(tiny_build, tmp_path):
    _copy(tiny_build, tmp_path)
    m = tiny_build.manifest
    stages = {k: dict(v) for k, v in m.stages.items()}
    for stage, change, rerun in (("depth", {"grid_width": 240}, ["depth", "tracks", "check"]),
                                 ("tracks", {"centre_height_frac": 0.45}, ["tracks", "check"])):
        stages.setdefault(stage, {}).update(change)  # changes accumulate, as in an edited manifest
        p = Pipeline(dataclasses.replace(m, stages={k: dict(v) for k, v in stages.items()}), tmp_path)
        st = {s.stage: s for s in p.status()}
        assert st[stage].status == "stale" and f"config changed: {next(iter(change))}" in st[stage].reason
        res = {s.stage: s.status for s in p.run(until="check")}
        assert [k for k, v in res.items() if v == "built"] == rerun, res


def test_a_mapper_or_camera_change_reuses_features_and_matches(tiny_build, tmp_path):
    _copy(tiny_build, tmp_path)

    def build(sfm: dict) -> dict:
        return json.loads((_sfm_with(tiny_build, tmp_path, sfm).layout.sfm / "timing.json").read_text())

    assert build({"camera_model": "SIMPLE_RADIAL", "global_ba_ratio": 2.0})["reused_from_cache"] == ["extract", "match"]
    # OpenCV's model (fx, fy, cx, cy, k1, k2, p1, p2): the poses' pinhole intrinsics are its first four parameters.
    # Matches are keyed by the pairs: on 40 frames an overlap of 7 pairs what 8 does (1, 2, ..., 32 apart), 4 does not
    lay = _sfm_with(tiny_build, tmp_path, {"camera_model": "OPENCV", "overlap": 7}).layout
    assert json.loads((lay.sfm / "timing.json").read_text())["reused_from_cache"] == ["extract", "match"]
    cam = json.loads((lay.sfm / "report.json").read_text())["camera"]
    poses = schema.read_parquet(lay.sfm / "poses_sfm.parquet", "poses").to_pydict()
    assert cam["model"] == "OPENCV" and len(cam["params"]) == 8
    assert [poses[k][0] for k in ("fx", "fy", "cx", "cy")] == pytest.approx(cam["params"][:4])
    assert build({"overlap": 4})["reused_from_cache"] == ["extract"]
    got = build({"max_features": 1200})
    assert got["reused_from_cache"] == [] and got["timing_s"]["extract_s"] > 0
    # the newest two of each kind are kept
    assert len(list((tmp_path / "tiny" / ".cache" / "sfm").glob("features-*.db"))) == 2


def test_a_damaged_artifact_is_detected_and_rebuilt_never_used(tiny_build, tmp_path):
    p = _copy(tiny_build, tmp_path)
    reference = _outputs(tiny_build)
    f = p.layout.dir / "depth" / "000010.npz"
    data = bytearray(f.read_bytes())
    data[100] ^= 0xFF  # same size: only the checksum can tell
    f.write_bytes(data)
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 1))
    st = {s.stage: s for s in p.status()}
    assert st["depth"].status == "stale" and "does not match its checksum" in st["depth"].reason
    assert st["tracks"].status == "stale"
    res = {s.stage: s.status for s in p.run(until="check")}
    assert res["depth"] == "built" and res["sfm"] == "skipped"
    assert sha256_file(f) == reference["depth/000010.npz"]


def test_a_refined_focal_length_is_bounded_by_what_states_the_prior(tiny_build, tmp_path):
    """tiny's camera has a 79.6 degree field of view. A prior of 70 degrees (a focal length 20 % too long) that
    the manifest states is the lens's word: a refinement that moves it by more than 5 % is rejected and the model
    mapped again with it fixed. The same prior as the default (nothing states the lens) is refined freely, and the
    estimate lands near the truth (measured: 0.55 % off; the test allows 2 %)."""
    _copy(tiny_build, tmp_path)
    truth = 240 / math.tan(math.radians(79.6 / 2))

    def sfm(extra: dict) -> dict:
        return json.loads((_sfm_with(tiny_build, tmp_path, extra).layout.sfm / "report.json").read_text())

    stated = sfm({"hfov_deg": 70.0})
    assert stated["focal_prior_source"] == "manifest" and stated["focal_refinement_rejected_pct"] is not None
    assert stated["camera"]["params"][0] == pytest.approx(stated["focal_prior_px"])
    default = sfm({"default_hfov_deg": 70.0})
    assert default["focal_prior_source"] == "default" and default["focal_refinement_rejected_pct"] is None
    assert abs(default["camera"]["params"][0] / truth - 1) < 0.02
    assert stated["focal_sigma_pct"] is None  # fixed at the prior: nothing estimated
    assert 0 < default["focal_sigma_pct"] < 1.0, default["focal_sigma_pct"]


def test_a_default_prior_s_refinement_is_bounded_by_a_field_of_view_range():
    """With no stated lens the refined focal length is kept within ``default_hfov_range_deg`` (45-110 degrees):
    UAV123 truck4's 1137 px at 1280 px wide (58.7 degrees) is a lens, its bent model's 306 px (129 degrees) is not.
    A stated prior keeps its 5 %."""
    from aatrack_build.sfm import Config, focal_bounds

    lo, hi, words = focal_bounds(Config(), 1280, 768.15, "default")
    assert lo < 1137.0 < hi and not lo < 306.0 < hi and "45-110 degrees" in words
    assert lo == pytest.approx(640 / math.tan(math.radians(55))) and hi == pytest.approx(640 / math.tan(math.radians(22.5)))
    assert focal_bounds(Config(), 1280, 1000.0, "manifest")[:2] == pytest.approx((950.0, 1050.0))


def test_a_bent_model_is_mapped_again_from_the_widest_pairs(tiny_build, tmp_path):
    """A model further from a level horizon than ``max_horizon_tilt_deg`` is mapped again from the verified pairs
    farthest apart (``colmap.wide_pairs``: an essential or fundamental matrix, not a homography, and the inliers the
    mapper asks of an initial pair). At 0 degrees every model counts as bent, so each pair is tried: the mapper must
    start from the pair the stage names, and the model it keeps must still hold every frame near level (measured:
    tiny's widest pairs are 16 frames apart, starting at frames 18 and 9; the model kept lies 0.05 degrees from
    level, its cameras 0.072 % of the path from the truth's after a similarity, against the check's 0.5 %)."""
    import re

    import pycolmap

    from aatrack_build import colmap

    _copy(tiny_build, tmp_path)
    lay = _sfm_with(tiny_build, tmp_path, {"max_horizon_tilt_deg": 0.0, "reinit_pairs": 2}).layout
    rep = json.loads((lay.sfm / "report.json").read_text())
    names = schema.read_parquet(lay.frames, "frames").to_pydict()["image_name"]
    db = next((lay.dir / ".cache" / "sfm").glob("matches-*.db"))
    pairs = colmap.wide_pairs(db, names, 2)
    gaps = {names.index(b) - names.index(a) for a, b in pairs}
    print(f"wide pairs {pairs}, initial pair {rep['initial_pair']}, tilt {rep['horizon_tilt_rms_deg']:.3f}")
    assert len(pairs) == 2 and len(gaps) == 1 and gaps.pop() >= 16, pairs
    assert abs(names.index(pairs[0][0]) - names.index(pairs[1][0])) >= 8  # spread over the sequence
    assert rep["initial_pair"] in [list(q) for q in pairs]
    assert rep["registered"] == 40 and rep["horizon_tilt_rms_deg"] < 1.0, rep
    # and it is right, against the generator's truth: the camera centres after a similarity, under the check's bar
    from aatrack_build.quality import align

    truth = np.array(schema.read_parquet(lay.truth / "poses.parquet", "truth_poses").to_pydict()["centre"])
    got = np.array(schema.read_parquet(lay.poses_sfm, "poses").to_pydict()["centre"])
    s, R, t = align(got, truth, True)
    err = 100 * np.sqrt(np.mean(np.sum((s * got @ R.T + t - truth) ** 2, 1))) / np.sum(
        np.linalg.norm(np.diff(truth, axis=0), axis=1))
    print(f"camera error {err:.4f} % of the path")
    assert err < 0.5
    with pycolmap.Database.open(str(db)) as d:
        ids = {im.name: im.image_id for im in d.read_all_images()}
    log = "".join(f.read_text(errors="replace") for f in (lay.sfm / "log").glob("*INFO*"))
    started = re.findall(r"Registering initial image pair #(\d+) and #(\d+)", log)
    assert (str(ids[rep["initial_pair"][0]]), str(ids[rep["initial_pair"][1]])) in started, started


def test_the_focal_length_s_sigma_from_a_subset_of_frames_matches_all_of_them(tiny_build):
    """``colmap.focal_sigma`` measures a long model on evenly spaced frames (the others' observations taken out)
    and scales by the square root of the frame ratio; on tiny's 40 frames, 10 and 20 of them give the figure of all
    40 to within 30 % (measured: 0.342 and 0.342 against 0.338 px). Held fixed, the other frames' observations would
    add information and shrink it (on seq0 eightfold): the subset must not keep them."""
    from aatrack_build import colmap

    rec = colmap.read_model(tiny_build.layout.sfm / "model")
    full = colmap.focal_sigma(rec, False, max_images=1000)
    part = {m: colmap.focal_sigma(rec, False, max_images=m) for m in (10, 20)}
    print(f"focal sigma: all {full:.4f} px, {part}")
    assert full > 0 and rec.num_reg_images() == 40
    for m, v in part.items():
        assert abs(v / full - 1) < 0.3, (m, v, full)


def test_pose_priors_put_the_model_in_the_flight_log_s_metres(tiny_build, tmp_path):
    """With ``pose_priors`` the mapper adjusts against the GPS and altitude, so its model lies in their east,
    north, altitude metres: the camera centres land within the log's noise (tiny's GPS errs by about 1 m) of the
    positions it was given (measured: 0.33 m RMS; the test allows 2 m). Without priors the model's units are arbitrary and a rigid fit cannot match them."""
    from aatrack_build.sfm import _prior_positions
    from aatrack_core import schema

    _copy(tiny_build, tmp_path)
    p = _sfm_with(tiny_build, tmp_path, {"pose_priors": True})
    assert json.loads((p.layout.sfm / "report.json").read_text())["pose_priors"] == 40
    frames = schema.read_parquet(p.layout.frames, "frames").to_pydict()
    prior = _prior_positions(frames)
    poses = schema.read_parquet(p.layout.poses_sfm, "poses").to_pydict()
    C = np.array(poses["centre"])
    P = np.array([prior[n] for n in poses["image_name"]])
    rms = float(np.sqrt(np.mean(np.sum((C - P) ** 2, 1))))
    assert rms < 2.0, rms
    C0 = np.array(schema.read_parquet(tiny_build.layout.poses_sfm, "poses").to_pydict()["centre"])
    assert float(np.sqrt(np.mean(np.sum((C0 - P) ** 2, 1)))) > 5 * rms


def test_the_default_keyframe_step_follows_the_frame_count():
    """``keyframe_step = 0`` takes the largest power of two that leaves ``min_keyframes`` keyframes and that the
    matcher pairs; a step the manifest sets is kept as it is (and checked by the stage)."""
    from aatrack_build.sfm import Config, keyframe_step_for

    c = Config()
    assert c.keyframe_step == 0 and c.min_keyframes == 150
    ns = (3, 40, 200, 298, 299, 512, 596, 597, 887, 5000)
    assert [keyframe_step_for(c, n) for n in ns] == [1, 1, 1, 1, 2, 2, 2, 4, 4, 32]
    assert keyframe_step_for(Config(quadratic_overlap=False), 5000) == 8  # the next 8 frames are matched
    assert keyframe_step_for(Config(overlap=3), 5000) == 4  # pairs lie 1, 2 and 4 frames apart
    assert keyframe_step_for(Config(min_keyframes=10), 40) == 4
    assert keyframe_step_for(Config(keyframe_step=1), 887) == 1
    assert keyframe_step_for(Config(keyframe_step=-2), 887) == -2


def test_the_match_plan_of_every_frame_is_pycolmap_s_sequential_pairs(tiny_build, tmp_path):
    """Without keyframes the stage matches the pairs pycolmap's sequential matcher makes (here on tiny's features,
    quadratic and plain overlap); with keyframes, each pair of those that has a keyframe in it, and each other frame
    with the keyframes on either side, and no pair of two other frames."""
    from aatrack_build import colmap
    from aatrack_build.sfm import Config, match_plan

    fdb = next(tiny_build.layout.cache("sfm").glob("features-*.db"))
    names = colmap.image_names_in_db(fdb)
    for overlap, quadratic in ((4, True), (3, False)):
        db = tmp_path / f"{overlap}-{quadratic}.db"
        shutil.copyfile(fdb, db)
        colmap.match_sequential(db, overlap, 1, quadratic)
        assert colmap.matched_pairs(db) == match_plan(Config(overlap=overlap, quadratic_overlap=quadratic), names, 1)
    every, keyed = match_plan(Config(), names, 1), match_plan(Config(), names, 4)
    key = set(names[::4])
    assert {p for p in every if key & set(p)} <= keyed and all(key & set(p) for p in keyed)
    for i, n in enumerate(names):
        if n not in key:
            neighbours = {names[i - i % 4]} | ({names[i - i % 4 + 4]} if i - i % 4 + 4 < len(names) else set())
            assert neighbours <= {m for p in keyed if n in p for m in p}
    assert len(keyed) < len(every) / 2


def test_keyframes_map_a_quarter_and_register_the_rest_by_absolute_pose(tiny_build, tmp_path):
    """With ``keyframe_step = 4`` the model holds every fourth frame; the other frames are registered to it by
    their absolute poses, in the poses only, the last three through the keyframe before them. The poses' error
    against the truth after a Sim(3) fit: measured 0.054 % of the path with keyframes against 0.063 % mapping every
    frame; the test allows the generality bar's 0.5 %. A step that is not a power of
    two with quadratic matching is refused."""
    from aatrack_build import quality
    from aatrack_build.colmap import read_model
    from aatrack_core.errors import StageError

    _copy(tiny_build, tmp_path)
    lay = _sfm_with(tiny_build, tmp_path, {"keyframe_step": 4}).layout
    report = json.loads((lay.sfm / "report.json").read_text())
    poses = schema.read_parquet(lay.poses_sfm, "poses").to_pydict()
    rec = read_model(lay.sfm / "model")
    in_model = {im.name for im in rec.images.values() if im.has_pose}
    assert report["keyframes"] == 10 and report["registered"] == 40 and report["registered_by_absolute_pose"] == 30
    assert in_model == set(poses["image_name"][::4]) and all(poses["registered"])
    for n, o, e in zip(poses["image_name"], poses["observations"], poses["reproj_error"]):
        if n not in in_model:
            assert o >= 30 and e < 2.0
    assert {"map", "register"} <= set(json.loads((lay.sfm / "timing.json").read_text())["s_per_frame"])
    truth = np.array(schema.read_parquet(lay.truth / "poses.parquet", "truth_poses").to_pydict()["centre"])
    S = np.array(poses["centre"])
    s, R, t = quality.align(S, truth, True)
    path = float(np.sum(np.linalg.norm(np.diff(truth, axis=0), axis=1)))
    err = 100 * float(np.sqrt(np.mean(np.sum((s * S @ R.T + t - truth) ** 2, 1)))) / path
    print(f"keyframes: camera error {err:.3f} % of the path")
    assert err <= 0.5
    with pytest.raises(StageError, match="power of two"):
        _sfm_with(tiny_build, tmp_path, {"keyframe_step": 3})
    with pytest.raises(StageError, match="at least 1, or 0"):
        _sfm_with(tiny_build, tmp_path, {"keyframe_step": -1})


@pytest.mark.parametrize("scaled", [0, 320])
def test_keyframes_that_do_not_hold_map_every_frame_after_matching_the_missing_pairs(tiny_build, tmp_path, scaled):
    """Where too few frames register to the keyframes (here a bar of 101 %, which none can meet), the stage matches
    the pairs of two non-keyframes as well, on a copy of the keyframes' matches, and maps every frame. Where the
    non-keyframes were extracted from the scaled-down image (``register_max_image_size``), every frame is
    extracted at full size again first, and all its pairs are matched on those features."""
    from aatrack_build import colmap
    from aatrack_build.sfm import Config, match_plan

    _copy(tiny_build, tmp_path)
    p = _sfm_with(tiny_build, tmp_path, {"keyframe_step": 4, "keyframes_min_registered": 1.01,
                                         "register_max_image_size": scaled})
    report = json.loads((p.layout.sfm / "report.json").read_text())
    names = schema.read_parquet(p.layout.frames, "frames").to_pydict()["image_name"]
    plan = match_plan(Config(), names, 4) | match_plan(Config(), names, 1)
    assert report["keyframes"] == 40 and report["registered_by_absolute_pose"] == 0 and report["registered"] == 40
    assert report["matched_pairs"] == len(plan) and report["frames_extracted_scaled"] == 0
    cache = p.layout.cache("sfm")
    held = [colmap.matched_pairs(db) for db in cache.glob("matches-*.db")]
    assert plan in held and match_plan(Config(), names, 4) in held
    counts = [colmap.feature_counts(db) for db in cache.glob("features-*.db")]
    if scaled:  # the keyframes' features the same in both, the others fewer from the scaled-down image
        (small, full) = sorted(counts, key=lambda c: sum(c.values()))
        assert all(small[n] == full[n] for n in names[::4])
        assert sum(small[n] for n in names[1::4]) < 0.8 * sum(full[n] for n in names[1::4])


def test_a_frame_with_too_few_features_is_extracted_again_from_the_image_doubled(tiny_build, tmp_path):
    """A copy of a frame at a third of its contrast (faint texture, as grass and bare earth seen from low up) finds
    fewer features than the sfm stage's floor (measured: 88 against the frame's 405); extracted again from the
    octave below, it finds more (226), and the frame extracted once keeps its own."""
    import cv2

    from aatrack_build import colmap, sfm

    names = schema.read_parquet(tiny_build.layout.frames, "frames").to_pydict()["image_name"]
    img = cv2.imread(str(tiny_build.layout.images / names[0]))
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "sharp.png"), img)
    cv2.imwrite(str(tmp_path / "img" / "faint.png"), (0.3 * img + 0.7 * img.mean()).astype(np.uint8))
    h, w = img.shape[:2]
    params = [0.8 * w, w / 2, h / 2]
    db, both = tmp_path / "f.db", ["sharp.png", "faint.png"]
    with colmap.log_to(tmp_path / "log"):
        colmap.import_images(db, tmp_path / "img", both, "SIMPLE_PINHOLE", params)
        colmap.extract(db, tmp_path / "img", both, "SIMPLE_PINHOLE", params, 1600, 2, 0)
        before = colmap.feature_counts(db)
        colmap.extract_again(db, tmp_path / "img", ["faint.png"], "SIMPLE_PINHOLE", params, 1600, 2, -1)
        after = colmap.feature_counts(db)
    print(f"features before {before}, after {after}")
    assert before["faint.png"] < sfm.Config().min_frame_features < before["sharp.png"], before
    assert after["faint.png"] > 1.3 * before["faint.png"] and after["sharp.png"] == before["sharp.png"], after


def test_where_the_model_leaves_frames_out_the_sparse_frames_are_extracted_again_and_mapped(tiny_build, tmp_path):
    """With the registered bar above every frame and the floor above every frame's features, the stage extracts all
    of tiny's frames again from the image doubled (a second features database in the cache) and maps them; it keeps
    the first model, which the second does not beat (both register all 40)."""
    _copy(tiny_build, tmp_path)
    lay = _sfm_with(tiny_build, tmp_path, {"keyframes_min_registered": 1.01, "min_frame_features": 10 ** 6}).layout
    rep = json.loads((lay.sfm / "report.json").read_text())
    fdbs = sorted((lay.dir / ".cache" / "sfm").glob("features-*.db"))
    print(f"registered {rep['registered']}, low-texture frames {rep['low_texture_frames']}, features dbs {fdbs}")
    assert len(fdbs) == 2 and rep["registered"] == 40 and rep["low_texture_frames"] == 0
    from aatrack_build import colmap

    a, b = (sum(colmap.feature_counts(p).values()) for p in fdbs)
    assert a != b, (a, b)  # the second holds the doubled images' features
